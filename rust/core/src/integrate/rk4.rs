//! Classic RK4 at a fixed substep dt / substeps, with crossings located; and RK4 with the switch
//! evaluated at every stage, the bounded-work fallback of both methods.

use super::{Observer, Stepper, WorldState};
use crate::error::Result;
use crate::model::dynamics::{active_from_positions, rhs, rhs_sliding, NO_RIMS};
use crate::Real;

/// One classic RK4 step of size h from y0 (derivative f0) under `f`: writes `out`. Uses k[0..3]
/// for the stages 2-4 (`near_boundary` reads them) and `ytmp` for the stage states; evaluates
/// `f` 3 times.
pub(crate) fn rk4_step<F: FnMut(&[Real], &mut [Real])>(
    k: &mut [Vec<Real>; 7],
    ytmp: &mut [Real],
    y0: &[Real],
    f0: &[Real],
    h: Real,
    out: &mut [Real],
    f: &mut F,
) {
    let [k2, k3, k4, ..] = k;
    for i in 0..y0.len() {
        ytmp[i] = y0[i] + 0.5 * h * f0[i];
    }
    f(ytmp, k2);
    for i in 0..y0.len() {
        ytmp[i] = y0[i] + 0.5 * h * k2[i];
    }
    f(ytmp, k3);
    for i in 0..y0.len() {
        ytmp[i] = y0[i] + h * k3[i];
    }
    f(ytmp, k4);
    for i in 0..y0.len() {
        out[i] = y0[i] + h / 6.0 * (f0[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
    }
}

impl Stepper<'_> {
    /// Integrates [ta, tb] with RK4, locating crossings; `t_env_end` is the env step's end.
    pub(crate) fn rk4_segment<O: Observer>(
        &mut self,
        state: &mut WorldState,
        ta: Real,
        tb: Real,
        t_env_end: Real,
        obs: &mut O,
    ) -> Result<()> {
        let (sc, inputs) = (self.sc, self.inputs);
        let mut t = ta;
        let mut events = 0;
        loop {
            let h = tb - t;
            if h <= 0.0 {
                break;
            }
            self.check_budget(t)?;
            if !self.mem.f0_valid {
                self.eval_f0(state);
            }
            {
                let (active, sliding) = (&state.active, self.mem.sliding_slots());
                let mut f = |y: &[Real], dy: &mut [Real]| rhs_sliding(sc, y, active, inputs, sliding, dy);
                let s = &mut *self.s;
                rk4_step(&mut s.k, &mut s.ytmp, &state.y, &s.f0, h, &mut s.y1, &mut f);
                self.stats.rhs_evals += 3;
            }
            self.stats.steps += 1;
            // f(y1) is needed for the crossing check only near a boundary, and as the next f0
            // only within an env step (the inputs change between env steps).
            let last = tb >= t_env_end;
            let need_f1 = !last || self.near_boundary(&state.y, h, &state.active);
            if need_f1 {
                self.eval_f1(&state.active);
            }
            let found = if need_f1 { self.find_crossing(&state.y, h, &state.active) } else { None };
            match found {
                None => {
                    std::mem::swap(&mut state.y, &mut self.s.y1);
                    if need_f1 {
                        std::mem::swap(&mut self.s.f0, &mut self.s.f1);
                    } else {
                        self.mem.f0_valid = false;
                    }
                    self.mem.just_toggled = None;
                    t = tb;
                    Self::check_finite(&state.y, t)?;
                    if self.check_sliding(state, h, t, obs) {
                        self.mem.f0_valid = false;
                    }
                    obs.point(t, &state.y, &state.active);
                    break;
                }
                Some(_) if events >= self.event_cap() => {
                    self.fallback(state, t, tb, 1, obs)?;
                    break;
                }
                Some((pair, bracket)) => {
                    t = self.on_crossing(state, t, tb, h, pair, bracket, obs)?;
                    events += 1;
                }
            }
        }
        Ok(())
    }

    /// Bounded work: [t, tb] in `nsub` equal RK4 steps with the switch evaluated at each stage,
    /// the switch then set from the positions (each change reported as a crossing).
    pub(crate) fn fallback<O: Observer>(
        &mut self,
        state: &mut WorldState,
        t: Real,
        tb: Real,
        nsub: usize,
        obs: &mut O,
    ) -> Result<()> {
        let hs = (tb - t) / nsub as Real;
        // The fallback evaluates the switch itself.
        for i in 0..self.mem.sliding.len() {
            if self.mem.n_sliding == 0 {
                break;
            }
            self.set_rims(i, NO_RIMS, t, obs);
        }
        for j in 0..nsub {
            self.check_budget(t + j as Real * hs)?;
            self.rk4_switching(&mut state.y, hs);
            let tj = if j + 1 == nsub { tb } else { t + (j + 1) as Real * hs };
            Self::check_finite(&state.y, tj)?;
            self.resync(state, tj, obs);
            obs.point(tj, &state.y, &state.active);
        }
        self.mem.f0_valid = false;
        Ok(())
    }

    /// RK4 with the switch evaluated at every stage (the bounded-work fallback).
    fn rk4_switching(&mut self, y: &mut [Real], h: Real) {
        let (sc, inputs) = (self.sc, self.inputs);
        let s = &mut *self.s;
        let len = y.len();
        let sa = &mut s.stage_active;
        active_from_positions(sc, y, sa);
        rhs(sc, y, sa, inputs, &mut s.k[0]);
        for st in 1..4 {
            let c = if st == 3 { 1.0 } else { 0.5 };
            for i in 0..len {
                s.ytmp[i] = y[i] + c * h * s.k[st - 1][i];
            }
            active_from_positions(sc, &s.ytmp, sa);
            let (_, tail) = s.k.split_at_mut(st);
            rhs(sc, &s.ytmp, sa, inputs, &mut tail[0]);
        }
        for i in 0..len {
            y[i] += h / 6.0 * (s.k[0][i] + 2.0 * s.k[1][i] + 2.0 * s.k[2][i] + s.k[3][i]);
        }
        self.stats.rhs_evals += 4;
        self.stats.fallback_steps += 1;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn decay(y: &[Real], dy: &mut [Real]) {
        for (d, x) in dy.iter_mut().zip(y) {
            *d = -x;
        }
    }

    /// |one RK4 step of size h on y' = -y from 1 - e^-h|.
    pub(crate) fn local_error(h: Real) -> Real {
        let mut k: [Vec<Real>; 7] = Default::default();
        k.iter_mut().for_each(|v| *v = vec![0.0]);
        let (mut ytmp, mut out) = (vec![0.0], vec![0.0]);
        rk4_step(&mut k, &mut ytmp, &[1.0], &[-1.0], h, &mut out, &mut decay);
        (out[0] - (-h).exp()).abs()
    }

    #[test]
    fn rk4_local_error_on_decay_is_fifth_order() {
        // Local error h^5 / 120 + O(h^6): halving h divides it by 2^5 = 32.
        let (e1, e2) = (local_error(0.1), local_error(0.05));
        let ratio = e1 / e2;
        assert!((ratio - 32.0).abs() < 2.0, "ratio {ratio} ({e1:e} / {e2:e})");
        assert!((e1 - 0.1f64.powi(5) / 120.0).abs() < 0.1 * e1, "{e1:e}");
    }
}
