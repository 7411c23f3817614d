//! Each agent's observation, written block by block at the offsets of the spec
//! ([`crate::env::spec::obs_blocks`]): the spec is the only description of the layout.

use crate::env::Env;
use crate::model::avoidance::nearest_boundary_point_at;
use crate::model::dynamics::Layout;
use crate::scenario::Obstacle;
use crate::{Real, Vec2};

use super::spec::{BlockKind, NEIGHBOUR_LEN, OBSTACLE_LEN, OBS_BOUND};

/// f64 values into an observation's f32 entries, clipped to the observation bounds.
#[inline]
fn put<const K: usize>(dst: &mut [f32; K], vs: [Real; K]) {
    for (d, v) in dst.iter_mut().zip(vs) {
        *d = (v as f32).clamp(-OBS_BOUND, OBS_BOUND);
    }
}

/// A block's slots of K values each, as fixed-size arrays.
#[inline]
fn slots<const K: usize>(block: &mut [f32]) -> impl Iterator<Item = &mut [f32; K]> {
    block.chunks_exact_mut(K).map(|c| c.try_into().expect("chunks of K values"))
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

/// An obstacle as the sensor ranks it: (boundary distance, index, distance to its centre).
type Sensed = (Real, usize, Real);
/// Scratch of the obstacle sensor.
pub(super) type Near = Vec<Sensed>;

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
                    put(row.try_into().expect("2 values"), [zeta[i].x, zeta[i].y]);
                }
            }
            BlockKind::UGroup => {
                let mut g = [0.0; 2];
                put(&mut g, [ug.x, ug.y]);
                for (row, _) in rows {
                    row.copy_from_slice(&g);
                }
            }
            BlockKind::Neighbours => {
                for (row, i) in rows {
                    let (pi, oi) = (p[i], sc.offsets[i]);
                    let mut neighbours = sc.graph.neighbours(i);
                    // A neighbour or zeros per slot in one loop (not a memset call, as above).
                    for s in slots::<NEIGHBOUR_LEN>(row) {
                        match neighbours.next() {
                            Some((j, _)) => {
                                let (r, d) = (p[j] - pi, sc.offsets[j] - oi);
                                put(s, [r.x, r.y, d.x, d.y, zeta[j].x, zeta[j].y, 1.0]);
                            }
                            None => *s = [0.0; NEIGHBOUR_LEN],
                        }
                    }
                }
            }
            BlockKind::Obstacles => {
                let sensing = env.opts.sensing_radius;
                near.resize(sc.num_obstacles(), (0.0, 0, 0.0));
                for (row, i) in rows {
                    let found = sensed(p[i], &sc.obstacles, sensing, near);
                    // Each slot an obstacle or zeros in one loop: a loop of zeros alone is
                    // turned into a call to memset for a few values (measured: one per row).
                    for (j, s) in slots::<OBSTACLE_LEN>(row).enumerate() {
                        match found.get(j) {
                            Some(&(_, k, dist)) => {
                                let v = nearest_boundary_point_at(p[i], &sc.obstacles[k], dist) - p[i];
                                put(s, [v.x, v.y, 1.0]);
                            }
                            None => *s = [0.0; OBSTACLE_LEN],
                        }
                    }
                }
            }
            BlockKind::Positions => {
                for (row, _) in rows {
                    debug_assert_eq!(row.len(), 2 * p.len(), "block {:?}", b.kind);
                    slots(row).zip(p).for_each(|(s, q)| put(s, [q.x, q.y]));
                }
            }
            BlockKind::ObstacleGeometry => {
                for (row, _) in rows {
                    debug_assert_eq!(row.len(), 3 * sc.num_obstacles(), "block {:?}", b.kind);
                    slots(row).zip(&sc.obstacles).for_each(|(s, ob)| put(s, [ob.center.x, ob.center.y, ob.radius]));
                }
            }
        }
    }
}

/// The obstacles within `sensing` of p_i, nearest first (ties by index), at the front of `near`
/// (scratch of the obstacle count's length).
#[inline]
fn sensed<'n>(p_i: Vec2, obstacles: &[Obstacle], sensing: Real, near: &'n mut [Sensed]) -> &'n mut [Sensed] {
    // Each obstacle is written to the next free entry, which only one in range keeps: no
    // branch on the distance (a mispredicted one waited for the square root).
    let mut kept = 0;
    for (k, ob) in obstacles.iter().enumerate() {
        // boundary_distance's arithmetic, keeping the centre distance for
        // nearest_boundary_point_at (one square root per obstacle).
        let dist = (p_i - ob.center).norm();
        let d = dist - ob.radius;
        near[kept] = (d, k, dist);
        kept += usize::from(d <= sensing);
    }
    let near = &mut near[..kept];
    // A total order, so the one result. Two in range is the common case near the paper's
    // obstacles: one comparison, not a call to the sort.
    let order = |a: &Sensed, b: &Sensed| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1));
    match near {
        [] | [_] => {}
        [a, b] => {
            if order(a, b).is_gt() {
                std::mem::swap(a, b);
            }
        }
        _ => near.sort_unstable_by(order),
    }
    near
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The sensor against its definition: filter by range, then sort by (distance, index).
    #[test]
    fn the_sensor_keeps_those_in_range_nearest_first() {
        let mut x: u64 = 7;
        let mut draw = |lo: Real, hi: Real| {
            x = x.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            lo + (hi - lo) * ((x >> 11) as Real / (1u64 << 53) as Real)
        };
        for m in 0..6 {
            for case in 0..200 {
                // Some obstacles repeated, so that ties by distance occur and the index decides.
                let mut obstacles: Vec<Obstacle> = (0..m)
                    .map(|_| Obstacle { center: Vec2::new(draw(-4.0, 4.0), draw(-4.0, 4.0)), radius: draw(0.2, 1.0) })
                    .collect();
                if m > 1 && case % 3 == 0 {
                    obstacles[m - 1] = obstacles[0];
                }
                let p = Vec2::new(draw(-3.0, 3.0), draw(-3.0, 3.0));
                let sensing = draw(0.0, 4.0);
                let mut want: Vec<Sensed> = obstacles
                    .iter()
                    .enumerate()
                    .map(|(k, o)| ((p - o.center).norm() - o.radius, k, (p - o.center).norm()))
                    .filter(|e| e.0 <= sensing)
                    .collect();
                want.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
                // Scratch longer than the obstacles, holding stale entries that would be in
                // range: only the first m entries are the sensor's.
                let mut near = vec![(-1.0, 99, 0.0); m + 2];
                let got = sensed(p, &obstacles, sensing, &mut near);
                assert_eq!(got.len(), want.len(), "m {m} case {case}");
                for (g, w) in got.iter().zip(&want) {
                    assert_eq!(
                        (g.0.to_bits(), g.1, g.2.to_bits()),
                        (w.0.to_bits(), w.1, w.2.to_bits()),
                        "m {m} case {case}"
                    );
                }
            }
        }
    }
}
