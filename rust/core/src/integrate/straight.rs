//! The env step near a rim when every robot's velocity is held (mode `replace`: eq. (1) with
//! u_i = v_i). The robots move on straight segments, so each safe-annulus crossing (the switch
//! of eq. (8)) is a root of a quadratic in t, known before anything is integrated; gamma
//! (eq. (6)) and the control effort are polynomials in t. Only zeta (eq. (10), forced by eq. (8)
//! along the known path) needs a quadrature: RK4 on zeta's own equation, on the substep grid
//! cut at the crossings. No crossing is searched for, none can be missed (a segment meets a
//! circle at most twice), and the work is bounded: no event budget, no fallback.

use super::{Observer, Stepper, WorldState};
use crate::error::Result;
use crate::model::avoidance::{alpha_active, zeta_rate};
use crate::model::dynamics::{AgentInput, Layout};
use crate::model::group::centroid;
use crate::scenario::{Obstacle, Scenario};
use crate::{Real, Vec2};

/// Rounding band of s = ||p - c|| - R - R_safe, relative to the coordinates' size: within it the
/// side of a rim is read from the direction of motion, so that a crossing located at a step's
/// end is not logged again, as a zero-length exit and re-entry, at the next step's start.
const SIDE_BAND: Real = 1e-14;

/// Eq. (8)'s switch along the segment p0 + t v, t in [0, h], of a robot whose switch for
/// obstacle `o` is `on` at t = 0: the times at which it toggles, in order (at most 3: at once,
/// where `on` disagrees with the position, then an entry and an exit). The annulus is the disc
/// ||p - c|| <= R + R_safe, so the robot is inside between the roots of
/// |p0 - c + t v|^2 = (R + R_safe)^2.
pub(crate) fn toggles(p0: Vec2, v: Vec2, o: &Obstacle, r_safe: Real, on: bool, h: Real) -> ([Real; 3], usize) {
    let mut out = ([0.0; 3], 0);
    let mut push = |t: Real| {
        out.0[out.1] = t;
        out.1 += 1;
    };
    let d = p0 - o.center;
    let rho = o.radius + r_safe;
    let dist = d.norm();
    let s0 = dist - rho;
    let band = SIDE_BAND * (1.0 + dist + rho + o.center.norm());
    let (a, b) = (v.norm_squared(), d.dot(&v));
    // The roots (entry, exit), if the line meets the circle: the product c / a from s0 without
    // cancellation, the larger-magnitude root first (no subtraction of near-equal terms).
    let c = s0 * (dist + rho);
    let disc = b * b - a * c;
    let roots = if a > 0.0 && disc > 0.0 {
        let q = -(b + b.signum() * disc.sqrt());
        let (r1, r2) = (q / a, c / q);
        Some((r1.min(r2), r1.max(r2)))
    } else {
        None
    };
    let mut inside = if s0 < -band {
        true
    } else if s0 > band {
        false
    } else if b != 0.0 {
        b < 0.0
    } else {
        on
    };
    // In the band with no exit ahead (a tangent, or at rest on the rim moving out): outside.
    if inside && s0 >= -band && !roots.is_some_and(|(_, hi)| hi > 0.0) {
        inside = false;
    }
    if inside != on {
        push(0.0);
    }
    if let Some((lo, hi)) = roots {
        if inside {
            if hi > 0.0 && hi <= h {
                push(hi);
            }
        } else if lo > 0.0 && lo <= h {
            push(lo);
            if hi <= h {
                push(hi);
            }
        }
    }
    out
}

/// Eq. (8) along the segments: c_alpha times the sum of the active annuli's alpha at each robot's
/// position p0_i + t v_i, into `f` (zero for a robot with none on).
fn forcing(sc: &Scenario, p0: &[Vec2], v: &[AgentInput], active: &[bool], t: Real, f: &mut [Vec2]) {
    let m = sc.num_obstacles();
    for (i, fi) in f.iter_mut().enumerate() {
        let on_i = &active[i * m..(i + 1) * m];
        *fi = Vec2::zeros();
        if !on_i.contains(&true) {
            continue;
        }
        let p = p0[i] + t * velocity(v[i]);
        for (o, _) in sc.obstacles.iter().zip(on_i).filter(|(_, &on)| on) {
            *fi += alpha_active(p, o);
        }
        *fi *= sc.gains.c_alpha;
    }
}

/// The first n points of a work vector.
fn v2(x: &mut [Real], n: usize) -> &mut [Vec2] {
    bytemuck::cast_slice_mut(&mut x[..2 * n])
}

#[inline]
fn velocity(u: AgentInput) -> Vec2 {
    match u {
        AgentInput::Replace(v) => v,
        // `moves_straight` admits no other mode.
        _ => Vec2::zeros(),
    }
}

impl Stepper<'_> {
    /// Whether every robot's velocity is held over this env step (`AgentInput::Replace` for
    /// all, none sliding), so that [`Stepper::straight_step`] serves.
    pub(crate) fn moves_straight(&self) -> bool {
        self.mem.n_sliding == 0
            && self.inputs.len() == self.set.layout.n
            && self.inputs.iter().all(|u| matches!(u, AgentInput::Replace(_)))
    }

    /// The env step [t0, t1] on the robots' segments (module docs): the crossings' times from
    /// the quadratics, the state at each substep end and crossing in closed form but for zeta,
    /// which RK4 integrates piece by piece; every point and crossing reported as the located
    /// integrators report them.
    pub(crate) fn straight_step<O: Observer>(
        &mut self,
        state: &mut WorldState,
        t0: Real,
        t1: Real,
        obs: &mut O,
    ) -> Result<()> {
        let (sc, set, inputs) = (self.sc, self.set, self.inputs);
        let (l, m, h) = (set.layout, set.m, set.dt);
        {
            let s = &mut *self.s;
            s.y0.copy_from_slice(&state.y);
            s.toggles.clear();
            for (i, (&p0, &u)) in l.p(&state.y).iter().zip(inputs).enumerate() {
                let v = velocity(u);
                let reach = v.norm() * h;
                for (k, o) in sc.obstacles.iter().enumerate() {
                    let pair = i * m + k;
                    let on = state.active[pair];
                    // Out of reach on the side its switch says: nothing to do (no square root).
                    let d2 = (p0 - o.center).norm_squared();
                    let rho = o.radius + sc.r_safe;
                    let slack = 1e-9 * (1.0 + rho + o.center.norm() + p0.norm());
                    let (far, deep) = (rho + reach + slack, rho - reach - slack);
                    if (!on && d2 > far * far) || (on && deep > 0.0 && d2 < deep * deep) {
                        continue;
                    }
                    let (ts, nt) = toggles(p0, v, o, sc.r_safe, on, h);
                    s.toggles.extend(ts[..nt].iter().map(|&t| (t, pair)));
                }
            }
            // Time order; a pair's own toggles are in time order already and keep it.
            s.toggles.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        }
        let substeps = set.substeps;
        let hs = h / substeps as Real;
        let (mut a, mut next) = (0.0, 0);
        for j in 1..=substeps {
            let bj = if j == substeps { h } else { j as Real * hs };
            loop {
                let Some(&(te, _)) = self.s.toggles.get(next).filter(|e| e.0 <= bj) else {
                    self.straight_piece(state, a, bj);
                    a = bj;
                    let t = if j == substeps { t1 } else { t0 + bj };
                    Self::check_finite(&state.y, t)?;
                    obs.point(t, &state.y, &state.active);
                    break;
                };
                if te > a {
                    self.straight_piece(state, a, te);
                    a = te;
                }
                let t = if te >= h { t1 } else { t0 + te };
                Self::check_finite(&state.y, t)?;
                while let Some(&(_, pair)) = self.s.toggles.get(next).filter(|e| e.0 == te) {
                    self.toggle(state, pair, t, obs);
                    let i = pair / m;
                    if !self.mem.crossed_in_step[i] {
                        self.mem.crossed_in_step[i] = true;
                        self.crossing_robots += 1;
                    }
                    next += 1;
                }
                obs.point(t, &state.y, &state.active);
                if te >= bj {
                    break;
                }
            }
        }
        self.stats.straight_steps += 1;
        self.mem.f0_valid = false;
        Ok(())
    }

    /// [a, b] (times from the env step's start, whose state is `Scratch::y0`) with the switches
    /// held: p, gamma and the effort at b in closed form, zeta by one RK4 step of eq. (10) forced
    /// by eq. (8) at the positions on the segments.
    fn straight_piece(&mut self, state: &mut WorldState, a: Real, b: Real) {
        let (sc, inputs) = (self.sc, self.inputs);
        let l: Layout = self.set.layout;
        let n = l.n;
        let s = &mut *self.s;
        let y0 = &s.y0;
        let p0 = l.p(y0);
        let g = &sc.gains;
        // Eq. (1): p_i(b) = p_i(0) + b v_i. Eq. (6): dgamma/dt = goal - centroid(t), the centroid
        // moving at the mean velocity. Effort: its rate sum |v_i|^2 is constant.
        let (mut vbar, mut effort_rate) = (Vec2::zeros(), 0.0);
        for (i, &u) in inputs.iter().enumerate() {
            let v = velocity(u);
            let p = p0[i] + b * v;
            state.y[2 * i] = p.x;
            state.y[2 * i + 1] = p.y;
            vbar += v;
            effort_rate += v.norm_squared();
        }
        vbar /= n as Real;
        let rate0 = sc.goal - centroid(p0);
        let gamma = l.gamma_of(y0) + b * rate0 - (0.5 * b * b) * vbar;
        state.y[l.gamma()] = gamma.x;
        state.y[l.gamma() + 1] = gamma.y;
        state.y[l.effort()] = y0[l.effort()] + b * effort_rate;
        // Eq. (10) by RK4 over tau = b - a: the forcing at a, the midpoint and b.
        let tau = b - a;
        let [k1, k2, k3, k4, fa, fm, fb] = &mut s.k;
        let (fa, fm, fb) = (v2(fa, n), v2(fm, n), v2(fb, n));
        forcing(sc, p0, inputs, &state.active, a, fa);
        forcing(sc, p0, inputs, &state.active, 0.5 * (a + b), fm);
        forcing(sc, p0, inputs, &state.active, b, fb);
        let (k1, k2, k3, k4) = (v2(k1, n), v2(k2, n), v2(k3, n), v2(k4, n));
        let zt: &mut [Vec2] = bytemuck::cast_slice_mut(&mut s.ytmp[..2 * n]);
        let z: &mut [Vec2] = bytemuck::cast_slice_mut(&mut state.y[l.zeta()..l.gamma()]);
        let rate = |z: &[Vec2], f: &[Vec2], k: &mut [Vec2]| {
            for i in 0..n {
                k[i] = zeta_rate(i, z, &sc.graph, f[i], g.c_zeta);
            }
        };
        rate(z, fa, k1);
        for i in 0..n {
            zt[i] = z[i] + (0.5 * tau) * k1[i];
        }
        rate(zt, fm, k2);
        for i in 0..n {
            zt[i] = z[i] + (0.5 * tau) * k2[i];
        }
        rate(zt, fm, k3);
        for i in 0..n {
            zt[i] = z[i] + tau * k3[i];
        }
        rate(zt, fb, k4);
        for i in 0..n {
            z[i] += (tau / 6.0) * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
        }
        self.mem.just_toggled = None;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn disc(cx: Real, cy: Real, r: Real) -> Obstacle {
        Obstacle { center: Vec2::new(cx, cy), radius: r }
    }

    #[test]
    fn a_segment_through_an_annulus_toggles_at_its_entry_and_exit() {
        // The annulus of radius 1 + 0.5 around (0, 0); a robot from (-3, 0) at 10 m/s along x
        // enters at x = -1.5 (t = 0.15) and leaves at x = 1.5 (t = 0.45).
        let o = disc(0.0, 0.0, 1.0);
        let (p0, v) = (Vec2::new(-3.0, 0.0), Vec2::new(10.0, 0.0));
        let (t, n) = toggles(p0, v, &o, 0.5, false, 1.0);
        assert_eq!(n, 2);
        assert!((t[0] - 0.15).abs() < 1e-15 && (t[1] - 0.45).abs() < 1e-15, "{t:?}");
        // Only the entry within a shorter step, nothing within a step that ends before it.
        assert_eq!(toggles(p0, v, &o, 0.5, false, 0.3).1, 1);
        assert_eq!(toggles(p0, v, &o, 0.5, false, 0.1).1, 0);
        // Moving away, or passing by at 1.6 from the centre: no toggle.
        assert_eq!(toggles(p0, -v, &o, 0.5, false, 1.0).1, 0);
        assert_eq!(toggles(Vec2::new(-3.0, 1.6), v, &o, 0.5, false, 1.0).1, 0);
        // A switch that disagrees with the position toggles at once.
        let (t, n) = toggles(Vec2::new(-1.0, 0.0), v, &o, 0.5, false, 1.0);
        assert_eq!(n, 2);
        assert!(t[0] == 0.0 && (t[1] - 0.25).abs() < 1e-15, "{t:?}");
        assert_eq!(toggles(Vec2::new(-3.0, 0.0), Vec2::zeros(), &o, 0.5, true, 1.0), ([0.0; 3], 1));
    }

    #[test]
    fn a_robot_on_the_rim_keeps_its_switch_by_its_direction_of_motion() {
        // On the rim to rounding, just entered (moving in, switch on) or just left (moving out,
        // switch off): no toggle at once, and the exit across the annulus or nothing ahead.
        let o = disc(2.0, -1.0, 1.0);
        let p0 = o.center + Vec2::new(-1.5, 0.0) * (1.0 + 1e-16);
        let v = Vec2::new(1.0, 0.0);
        let (t, n) = toggles(p0, v, &o, 0.5, true, 5.0);
        assert_eq!(n, 1);
        assert!((t[0] - 3.0).abs() < 1e-12, "{t:?}");
        assert_eq!(toggles(p0, -v, &o, 0.5, false, 5.0).1, 0);
        // A tangent graze on the rim itself: outside.
        assert_eq!(toggles(o.center + Vec2::new(0.0, 1.5), v, &o, 0.5, false, 5.0).1, 0);
    }
}

#[cfg(test)]
mod against_dopri5 {
    use crate::integrate::{Crossing, Integrator, Observer, WorldState};
    use crate::model::dynamics::AgentInput;
    use crate::scenario::{builtin, Method, Scenario};
    use crate::{Real, Vec2};

    #[derive(Default)]
    struct Log(Vec<Crossing>);
    impl Observer for Log {
        fn point(&mut self, _: Real, _: &[Real], _: &[bool]) {}
        fn crossing(&mut self, c: Crossing) {
            self.0.push(c);
        }
    }

    fn with(sc: &Scenario, f: impl FnOnce(&mut crate::scenario::SimSpec)) -> Scenario {
        let mut spec = sc.spec().clone();
        f(&mut spec.sim);
        Scenario::new(spec).unwrap()
    }

    /// Replace-mode inputs that send each robot back and forth through the annulus of obstacle
    /// i mod m, clear of the obstacle itself: towards a point 2.5 m on one side of it, then on
    /// the other (every 0.6 s), at 6 m/s, turned by a pseudo-random angle each step.
    fn run(sc: &Scenario, steps: u64) -> (WorldState, Vec<Crossing>, crate::integrate::Stats) {
        let mut integ = Integrator::new(sc);
        let mut state = WorldState::initial(sc);
        let mut log = Log::default();
        let (n, m) = (sc.num_agents(), sc.num_obstacles());
        for k in 0..steps {
            let p = crate::model::dynamics::Layout { n }.p(&state.y).to_vec();
            let inputs: Vec<AgentInput> = (0..n)
                .map(|i| {
                    let side = if (k / 60) % 2 == 0 { 1.0 } else { -1.0 };
                    let o = &sc.obstacles[i % m];
                    let target = o.center + Vec2::new(side * 2.5, o.radius + 0.3 * sc.r_safe);
                    let d = (target - p[i]).normalize();
                    let th = 0.1 * (((k * 7919 + i as u64 * 104729) % 1000) as Real / 1000.0 - 0.5);
                    let (c, s) = (th.cos(), th.sin());
                    AgentInput::Replace(6.0 * Vec2::new(c * d.x - s * d.y, s * d.x + c * d.y))
                })
                .collect();
            // New inputs: the cached derivative is stale (as `Env::step` does).
            integ.invalidate();
            integ.advance(sc, &mut state, &inputs, &mut log).unwrap();
        }
        (state, log.0, integ.stats)
    }

    #[test]
    fn the_straight_step_matches_a_converged_dopri5_on_paths_through_the_annuli() {
        let base = builtin::load("paper_fig1_v0").unwrap();
        let (ours, ours_x, st) = run(&base, 400);
        let refsc = with(&base, |s| {
            s.integrator = Method::Dopri5;
            s.rtol = 1e-12;
            s.atol = 1e-12;
            s.exact_free_space = false;
            s.max_events = 1000;
        });
        let (reference, ref_x, _) = run(&refsc, 400);
        assert!(st.straight_steps > 20 && ours_x.len() > 20, "{st:?}, {} crossings", ours_x.len());
        assert_eq!(ours_x.len(), ref_x.len());
        for (a, b) in ours_x.iter().zip(&ref_x) {
            assert!(a.agent == b.agent && a.obstacle == b.obstacle && a.entering == b.entering, "{a:?} vs {b:?}");
            // The reference locates to 1e-12 s (`events::EVENT_TIME_TOL`).
            assert!((a.time - b.time).abs() < 1e-11, "{a:?} vs {b:?}");
        }
        let err = ours.y.iter().zip(&reference.y).map(|(a, b)| (a - b).abs() / (1.0 + b.abs())).fold(0.0, Real::max);
        // Positions to rounding; zeta within RK4's error at 8 substeps (5e-10 here).
        assert!(err < 1e-8, "worst relative error {err:e}");
        assert_eq!(ours.active, reference.active);
    }
}
