//! Each agent's observation, written block by block at the offsets of the spec
//! ([`crate::env::spec::obs_blocks`]): the spec is the only description of the layout.

use crate::env::Env;
use crate::model::avoidance::{boundary_distance, nearest_boundary_point};
use crate::model::dynamics::Layout;
use crate::model::group::{centroid, u_group};
use crate::Real;

use super::spec::{BlockKind, OBS_BOUND};

/// Writes values into a block's range, clipped to the observation bounds.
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
    /// Zero padding up to the end of the block.
    fn pad(&mut self) {
        while self.w < self.o.len() {
            self.put(0.0);
        }
    }
}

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
    for (c, &i) in spec.controlled.iter().enumerate() {
        let row = &mut obs[c * dim..(c + 1) * dim];
        for b in &spec.obs_blocks {
            let mut o = Put { o: &mut row[b.range()], w: 0 };
            match b.kind {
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
                    o.pad();
                }
                BlockKind::Obstacles => {
                    near.clear();
                    for (k, ob) in sc.obstacles.iter().enumerate() {
                        let d = boundary_distance(p[i], ob);
                        if d <= env.opts.sensing_radius {
                            near.push((d, k));
                        }
                    }
                    near.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
                    for &(_, k) in near.iter().take(b.slots) {
                        let v = nearest_boundary_point(p[i], &sc.obstacles[k]) - p[i];
                        o.put(v.x);
                        o.put(v.y);
                        o.put(1.0);
                    }
                    o.pad();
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
            debug_assert_eq!(o.w, b.len(), "block {}", b.name);
        }
    }
}
