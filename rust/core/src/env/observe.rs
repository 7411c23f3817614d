//! Each agent's observation, written block by block at the offsets of the spec
//! ([`crate::env::spec::obs_blocks`]): the spec is the only description of the layout.

use crate::env::Env;
use crate::model::avoidance::nearest_boundary_point_at;
use crate::model::dynamics::Layout;
use crate::{Real, Vec2};

use super::spec::{BlockKind, OBS_BOUND};

/// Writes values one after another into an agent's row, clipped to the observation bounds.
struct Put<'a> {
    o: &'a mut [f32],
    w: usize,
}

impl Put<'_> {
    /// K values (one index check for all of them).
    #[inline]
    fn put<const K: usize>(&mut self, vs: [Real; K]) {
        let dst: &mut [f32; K] = (&mut self.o[self.w..self.w + K]).try_into().expect("K values");
        for (d, v) in dst.iter_mut().zip(vs) {
            *d = (v as f32).clamp(-OBS_BOUND, OBS_BOUND);
        }
        self.w += K;
    }
    /// Zero padding to the block's end.
    #[inline]
    fn pad(&mut self) {
        self.o[self.w..].fill(0.0);
        self.w = self.o.len();
    }
}

/// One block of every agent's row, with the agent: rows split off one after another (no
/// division for a chunk count, as `chunks_exact_mut` takes).
struct Rows<'a, 'b> {
    obs: &'a mut [f32],
    dim: usize,
    block: std::ops::Range<usize>,
    agents: std::slice::Iter<'b, usize>,
}

impl<'a> Iterator for Rows<'a, '_> {
    type Item = (&'a mut [f32], usize);
    #[inline]
    fn next(&mut self) -> Option<Self::Item> {
        let &i = self.agents.next()?;
        let (row, rest) = std::mem::take(&mut self.obs).split_at_mut(self.dim);
        self.obs = rest;
        Some((&mut row[self.block.clone()], i))
    }
}

/// Scratch of the obstacle sensor: (boundary distance, obstacle, distance to its centre).
pub(super) type Near = Vec<(Real, usize, Real)>;

/// Writes the (k, obs_dim) observations of `env` into `obs`; `ug` is eq. (6) at its state (the
/// outputs have it already). `near` is scratch for the obstacle sensor (no allocation once it
/// has the obstacle count's length).
#[inline(never)]
pub(super) fn write_obs(env: &Env, ug: Vec2, obs: &mut [f32], near: &mut Near) {
    let sc = &env.sc;
    let spec = &env.spec;
    let l = Layout { n: sc.num_agents() };
    let y = &env.state.y;
    let p = l.p(y);
    let zeta = l.zetas(y);
    let dim = spec.obs_dim();
    if dim == 0 {
        return;
    }
    // Block by block, each over all agents' rows: one dispatch per block, not per block and
    // agent, and short loop bodies. Not inlined into `finish_outputs`: the two together kept
    // too much live (spills); 5% faster so (interleaved best-of-10 batchprof runs).
    // The blocks are contiguous: each ends where the next begins (no sum over a slot's
    // values per block and step).
    let ends = spec.obs_blocks.iter().skip(1).map(|b| b.offset).chain([dim]);
    for (b, end) in spec.obs_blocks.iter().zip(ends) {
        debug_assert_eq!(b.range(), b.offset..end);
        let rows = Rows { obs: &mut *obs, dim, block: b.offset..end, agents: spec.controlled.iter() };
        match b.kind {
            BlockKind::Zeta => {
                for (row, i) in rows {
                    Put { o: row, w: 0 }.put([zeta[i].x, zeta[i].y]);
                }
            }
            BlockKind::UGroup => {
                for (row, _) in rows {
                    Put { o: row, w: 0 }.put([ug.x, ug.y]);
                }
            }
            BlockKind::Neighbours => {
                for (row, i) in rows {
                    let mut o = Put { o: row, w: 0 };
                    for (j, _) in sc.graph.neighbours(i) {
                        let r = p[j] - p[i];
                        let d = sc.offsets[j] - sc.offsets[i];
                        o.put([r.x, r.y, d.x, d.y, zeta[j].x, zeta[j].y, 1.0]);
                    }
                    o.pad();
                }
            }
            BlockKind::Obstacles => {
                let sensing = env.opts.sensing_radius;
                near.resize(sc.num_obstacles(), (0.0, 0, 0.0));
                for (row, i) in rows {
                    let mut o = Put { o: row, w: 0 };
                    // Each obstacle is written to the next free entry, which only one in range
                    // keeps: no branch on the distance (a mispredicted one waited for the
                    // square root).
                    let mut kept = 0;
                    for (k, ob) in sc.obstacles.iter().enumerate() {
                        // boundary_distance's arithmetic, keeping the centre distance for
                        // nearest_boundary_point_at (one square root per obstacle).
                        let dist = (p[i] - ob.center).norm();
                        let d = dist - ob.radius;
                        near[kept] = (d, k, dist);
                        kept += usize::from(d <= sensing);
                    }
                    let near = &mut near[..kept];
                    if near.len() > 1 {
                        near.sort_unstable_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
                    }
                    for &(_, k, dist) in near.iter().take(b.slots) {
                        let v = nearest_boundary_point_at(p[i], &sc.obstacles[k], dist) - p[i];
                        o.put([v.x, v.y, 1.0]);
                    }
                    o.pad();
                }
            }
            BlockKind::Positions => {
                for (row, _) in rows {
                    let mut o = Put { o: row, w: 0 };
                    for q in p {
                        o.put([q.x, q.y]);
                    }
                    debug_assert_eq!(o.w, o.o.len(), "block {:?}", b.kind);
                }
            }
            BlockKind::ObstacleGeometry => {
                for (row, _) in rows {
                    let mut o = Put { o: row, w: 0 };
                    for ob in &sc.obstacles {
                        o.put([ob.center.x, ob.center.y, ob.radius]);
                    }
                    debug_assert_eq!(o.w, o.o.len(), "block {:?}", b.kind);
                }
            }
        }
    }
}
