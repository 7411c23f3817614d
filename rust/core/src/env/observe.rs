//! Each agent's observation, written block by block at the offsets of the spec
//! ([`crate::env::spec::obs_blocks`]): the spec is the only description of the layout.

use crate::env::Env;
use crate::model::avoidance::{boundary_distance, nearest_boundary_point};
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
    #[inline]
    fn put(&mut self, v: Real) {
        self.o[self.w] = (v as f32).clamp(-OBS_BOUND, OBS_BOUND);
        self.w += 1;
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

/// Writes the (k, obs_dim) observations of `env` into `obs`. `near` is scratch for the
/// obstacle sensor (no allocation once it has the obstacle count's capacity).
pub(super) fn write_obs(env: &Env, obs: &mut [f32], near: &mut Vec<(Real, usize)>) {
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
                BlockKind::Zeta => {
                    o.put(zeta[i].x);
                    o.put(zeta[i].y);
                }
                BlockKind::UGroup => {
                    o.put(ug.x);
                    o.put(ug.y);
                }
                BlockKind::Neighbours => {
                    for (j, _) in sc.graph.neighbours(i) {
                        let r = p[j] - p[i];
                        let d = sc.offsets[j] - sc.offsets[i];
                        for v in [r.x, r.y, d.x, d.y, zeta[j].x, zeta[j].y, 1.0] {
                            o.put(v);
                        }
                    }
                    o.pad(end);
                }
                BlockKind::Obstacles => {
                    near.clear();
                    for (k, ob) in sc.obstacles.iter().enumerate() {
                        let d = boundary_distance(p[i], ob);
                        if d <= env.opts.sensing_radius {
                            near.push((d, k));
                        }
                    }
                    if near.len() > 1 {
                        near.sort_unstable_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
                    }
                    for &(_, k) in near.iter().take(slots) {
                        let v = nearest_boundary_point(p[i], &sc.obstacles[k]) - p[i];
                        o.put(v.x);
                        o.put(v.y);
                        o.put(1.0);
                    }
                    o.pad(end);
                }
                BlockKind::Positions => {
                    for q in p {
                        o.put(q.x);
                        o.put(q.y);
                    }
                }
                BlockKind::ObstacleGeometry => {
                    for ob in &sc.obstacles {
                        o.put(ob.center.x);
                        o.put(ob.center.y);
                        o.put(ob.radius);
                    }
                }
            }
            debug_assert_eq!(o.w, end, "block {kind:?}");
        }
    }
}
