//! Error-controlled Dormand-Prince 5(4), with crossings located (reference quality).

use super::{Observer, Stepper, WorldState};
use crate::error::{Error, Result};
use crate::model::dynamics::rhs_sliding;
use crate::Real;

// Dormand-Prince 5(4) tableau (nodes c_i are implicit: the system is autonomous).
pub(crate) const A: [[Real; 6]; 7] = [
    [0.0; 6],
    [1.0 / 5.0, 0.0, 0.0, 0.0, 0.0, 0.0],
    [3.0 / 40.0, 9.0 / 40.0, 0.0, 0.0, 0.0, 0.0],
    [44.0 / 45.0, -56.0 / 15.0, 32.0 / 9.0, 0.0, 0.0, 0.0],
    [19372.0 / 6561.0, -25360.0 / 2187.0, 64448.0 / 6561.0, -212.0 / 729.0, 0.0, 0.0],
    [9017.0 / 3168.0, -355.0 / 33.0, 46732.0 / 5247.0, 49.0 / 176.0, -5103.0 / 18656.0, 0.0],
    [35.0 / 384.0, 0.0, 500.0 / 1113.0, 125.0 / 192.0, -2187.0 / 6784.0, 11.0 / 84.0],
];
/// Weights of the error estimate (5th- minus 4th-order solution).
pub(crate) const E: [Real; 7] =
    [71.0 / 57600.0, 0.0, -71.0 / 16695.0, 71.0 / 1920.0, -17253.0 / 339200.0, 22.0 / 525.0, -1.0 / 40.0];

/// The six stages of a Dormand-Prince step of size h from y0 (derivative f0) under `f`, and the
/// 5th-order solution into `out`; evaluates `f` 5 times.
pub(crate) fn dopri_stages<F: FnMut(&[Real], &mut [Real])>(
    k: &mut [Vec<Real>; 7],
    ytmp: &mut [Real],
    y0: &[Real],
    f0: &[Real],
    h: Real,
    out: &mut [Real],
    f: &mut F,
) {
    let len = y0.len();
    k[0].copy_from_slice(f0);
    for s in 1..6 {
        for i in 0..len {
            let mut acc = 0.0;
            for (j, a) in A[s].iter().enumerate().take(s) {
                acc += a * k[j][i];
            }
            ytmp[i] = y0[i] + h * acc;
        }
        let (_, tail) = k.split_at_mut(s);
        f(ytmp, &mut tail[0]);
    }
    for i in 0..len {
        let mut acc = 0.0;
        for j in 0..6 {
            acc += A[6][j] * k[j][i];
        }
        out[i] = y0[i] + h * acc;
    }
}

/// The scaled RMS norm of the embedded error estimate of a step from y0 to y1 (f1 = f(y1), the
/// 7th stage by first-same-as-last); <= 1 accepts.
pub(crate) fn dopri_error(
    k: &[Vec<Real>; 7],
    f1: &[Real],
    y0: &[Real],
    y1: &[Real],
    h: Real,
    atol: Real,
    rtol: Real,
) -> Real {
    let len = y0.len();
    let mut sum = 0.0;
    for i in 0..len {
        let mut e = 0.0;
        for j in 0..6 {
            e += E[j] * k[j][i];
        }
        e += E[6] * f1[i];
        let sc_i = atol + rtol * y0[i].abs().max(y1[i].abs());
        let r = h * e / sc_i;
        sum += r * r;
    }
    (sum / len as Real).sqrt()
}

/// dopri5's crossing budget per env step, in units of RK4's (see `dopri_segment`).
const DOPRI5_DENSITY: u32 = 2;

impl Stepper<'_> {
    /// One Dormand-Prince trial step of size h from the state with the switch held: writes
    /// `y1` and `f1`, returns the scaled error norm.
    pub(crate) fn dopri_trial(&mut self, state: &WorldState, h: Real) -> Real {
        let (sc, inputs, active, sliding) = (self.sc, self.inputs, &state.active, self.mem.sliding_slots());
        let mut f = |y: &[Real], dy: &mut [Real]| rhs_sliding(sc, y, active, inputs, sliding, dy);
        let s = &mut *self.s;
        dopri_stages(&mut s.k, &mut s.ytmp, &state.y, &s.f0, h, &mut s.y1, &mut f);
        self.stats.rhs_evals += 5;
        self.eval_f1(&state.active);
        let s = &*self.s;
        dopri_error(&s.k, &s.f1, &state.y, &s.y1, h, self.set.atol, self.set.rtol)
    }

    /// The size of the next trial step at t with `rest` of the stretch left: the adapted size,
    /// or the rest rather than leave a sliver; Err on underflow.
    pub(crate) fn trial_size(&self, t: Real, rest: Real) -> Result<Real> {
        let mut h = self.mem.h_adapt.min(rest);
        if rest - h < 1e-3 * h {
            h = rest;
        }
        if h <= 1e-13 * (1.0 + t.abs()) && h < rest {
            return Err(Error::Diverged { time: t, message: format!("step size underflow (h = {h:e})") });
        }
        Ok(h)
    }

    /// A trial of size h with error norm `err`: None if rejected (the next size shrunk), else
    /// the factor for the next size (counted as a step).
    pub(crate) fn judge(&mut self, h: Real, err: Real) -> Option<Real> {
        if !err.is_finite() || err > 1.0 {
            self.stats.rejected += 1;
            let f = if err.is_finite() { (0.9 * err.powf(-0.2)).max(0.2) } else { 0.2 };
            self.mem.h_adapt = h * f;
            return None;
        }
        self.stats.steps += 1;
        Some(if err > 0.0 { (0.9 * err.powf(-0.2)).clamp(0.2, 5.0) } else { 5.0 })
    }

    /// Integrates [ta, tb] with error-controlled Dormand-Prince, locating crossings.
    pub(crate) fn dopri_segment<O: Observer>(
        &mut self,
        state: &mut WorldState,
        ta: Real,
        tb: Real,
        obs: &mut O,
    ) -> Result<()> {
        let mut t = ta;
        let mut events = 0;
        while t < tb {
            self.check_budget(t)?;
            if !self.mem.f0_valid {
                self.eval_f0(state);
            }
            let rest = tb - t;
            // Twice RK4's crossing density: `max_events` per dt / substeps of time is
            // max_events x substeps per env step (128 by default), and dopri5 gets 2x that, since
            // its long steps meet a graze's crossings in bursts that RK4's substeps spread: at
            // 128, seed 8 of the reference tests' random layouts fell back to first order (6.8e-5
            // from the converged solution), at 192 it followed every crossing (1.7e-6). Per env
            // step alone (16), dopri5 fell back in grazes that RK4 followed (8.4e-4 from scipy
            // on a 398-crossing graze, against 6.3e-9). It costs work where a rim chatters and
            // dopri5 does not slide. With `sim.exact_free_space = false`, max_events per env step.
            let cap = if self.set.exact_free_space {
                DOPRI5_DENSITY
                    .saturating_mul(self.set.max_events)
                    .saturating_mul(self.set.substeps)
                    .saturating_mul(self.crossing_robots.max(1))
            } else {
                self.set.max_events
            };
            if events >= cap {
                // Bounded work: the rest of the env step with the switch at every stage.
                let nsub = (rest / 1e-4).ceil().max(1.0) as usize;
                self.fallback(state, t, tb, nsub, obs)?;
                break;
            }
            let h = self.trial_size(t, rest)?;
            let err = self.dopri_trial(state, h);
            let Some(grow) = self.judge(h, err) else { continue };
            let found = self.find_crossing(&state.y, h, &state.active);
            match found {
                None => {
                    std::mem::swap(&mut state.y, &mut self.s.y1);
                    std::mem::swap(&mut self.s.f0, &mut self.s.f1);
                    self.mem.just_toggled = None;
                    t = if h == rest { tb } else { t + h };
                    if h < rest || grow < 1.0 {
                        self.mem.h_adapt = h * grow;
                    }
                    Self::check_finite(&state.y, t)?;
                    if self.check_sliding(state, h, t, obs) {
                        self.mem.f0_valid = false;
                    }
                    obs.point(t, &state.y, &state.active);
                }
                Some((pair, bracket)) => {
                    t = self.on_crossing(state, t, tb, h, pair, bracket, obs)?;
                    events += 1;
                }
            }
        }
        Ok(())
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

    /// (|5th-order solution - e^-h|, error estimate with atol 1, rtol 0) of one step on y' = -y.
    fn step(h: Real) -> (Real, Real) {
        let mut k: [Vec<Real>; 7] = Default::default();
        k.iter_mut().for_each(|v| *v = vec![0.0]);
        let (mut ytmp, mut out) = (vec![0.0], vec![0.0]);
        dopri_stages(&mut k, &mut ytmp, &[1.0], &[-1.0], h, &mut out, &mut decay);
        let f1 = [-out[0]];
        ((out[0] - (-h).exp()).abs(), dopri_error(&k, &f1, &[1.0], &out, h, 1.0, 0.0))
    }

    #[test]
    fn dopri5_local_error_is_sixth_order_and_its_estimate_fifth() {
        let ((e1, est1), (e2, est2)) = (step(0.4), step(0.2));
        // The 5th-order solution: local error O(h^6), ratio 64.
        let r = e1 / e2;
        assert!((r - 64.0).abs() < 8.0, "solution ratio {r} ({e1:e} / {e2:e})");
        // The estimate (5th minus 4th order): O(h^5), ratio 32.
        let r = est1 / est2;
        assert!((r - 32.0).abs() < 4.0, "estimate ratio {r} ({est1:e} / {est2:e})");
    }

    #[test]
    fn tableau_rows_sum_to_their_nodes_and_the_weights_to_one() {
        let c = [0.0, 0.2, 0.3, 0.8, 8.0 / 9.0, 1.0, 1.0];
        for (s, row) in A.iter().enumerate() {
            let sum: Real = row.iter().sum();
            assert!((sum - c[s]).abs() < 1e-14, "row {s}: {sum} vs {}", c[s]);
        }
        assert!(E.iter().sum::<Real>().abs() < 1e-15);
    }
}
