//! Each agent's observation, written block by block at the offsets of the spec
//! ([`crate::env::spec::obs_blocks`]): the spec is the only description of the layout.

use crate::env::Env;
use crate::model::avoidance::nearest_boundary_point_at;
use crate::model::dynamics::Layout;
use crate::model::group::{centroid, u_group};
use crate::Real;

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
    /// Zero padding up to `end` (a block's end).
    #[inline]
    fn pad(&mut self, end: usize) {
        self.o[self.w..end].fill(0.0);
        self.w = end;
    }
}

/// Most blocks an observation has (one per [`BlockKind`]).
const MAX_BLOCKS: usize = 6;

/// Scratch of the obstacle sensor: (boundary distance, obstacle, distance to its centre).
pub(super) type Near = Vec<(Real, usize, Real)>;

/// Writes the (k, obs_dim) observations of `env` into `obs`. `near` is scratch for the
/// obstacle sensor (no allocation once it has the obstacle count's capacity).
pub(super) fn write_obs(env: &Env, obs: &mut [f32], near: &mut Near) {
    let sc = &env.sc;
    let spec = &env.spec;
    let l = Layout { n: sc.num_agents() };
    let y = &env.state.y;
    let p = l.p(y);
    let zeta = l.zetas(y);
    let g = &sc.gains;
    let ug = u_group(centroid(p), l.gamma_of(y), sc.goal, g.c_p, g.c_i);
    let dim = spec.obs_dim();
    // The blocks' (kind, end, slots) once per call, not per agent (the spec builds them in
    // order and back to back, so one cursor walks a row).
    debug_assert!(spec.obs_blocks.len() <= MAX_BLOCKS);
    let mut blocks = [(BlockKind::Zeta, 0, 0); MAX_BLOCKS];
    for (slot, b) in blocks.iter_mut().zip(&spec.obs_blocks) {
        *slot = (b.kind, b.offset + b.len(), b.slots);
    }
    let blocks = &blocks[..spec.obs_blocks.len()];
    for (c, &i) in spec.controlled.iter().enumerate() {
        let mut o = Put { o: &mut obs[c * dim..(c + 1) * dim], w: 0 };
        for &(kind, end, slots) in blocks {
            match kind {
                BlockKind::Zeta => o.put([zeta[i].x, zeta[i].y]),
                BlockKind::UGroup => o.put([ug.x, ug.y]),
                BlockKind::Neighbours => {
                    for (j, _) in sc.graph.neighbours(i) {
                        let r = p[j] - p[i];
                        let d = sc.offsets[j] - sc.offsets[i];
                        o.put([r.x, r.y, d.x, d.y, zeta[j].x, zeta[j].y, 1.0]);
                    }
                    o.pad(end);
                }
                BlockKind::Obstacles => {
                    near.clear();
                    for (k, ob) in sc.obstacles.iter().enumerate() {
                        // boundary_distance's arithmetic, keeping the centre distance for
                        // nearest_boundary_point_at (one square root per obstacle).
                        let dist = (p[i] - ob.center).norm();
                        let d = dist - ob.radius;
                        if d <= env.opts.sensing_radius {
                            near.push((d, k, dist));
                        }
                    }
                    if near.len() > 1 {
                        near.sort_unstable_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
                    }
                    for &(_, k, dist) in near.iter().take(slots) {
                        let v = nearest_boundary_point_at(p[i], &sc.obstacles[k], dist) - p[i];
                        o.put([v.x, v.y, 1.0]);
                    }
                    o.pad(end);
                }
                BlockKind::Positions => {
                    for q in p {
                        o.put([q.x, q.y]);
                    }
                }
                BlockKind::ObstacleGeometry => {
                    for ob in &sc.obstacles {
                        o.put([ob.center.x, ob.center.y, ob.radius]);
                    }
                }
            }
            debug_assert_eq!(o.w, end, "block {kind:?}");
        }
    }
}
