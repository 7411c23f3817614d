//! The integrator's work vectors, kept apart from the state and never serialised.

use super::exact::Kind;
use crate::{Real, Vec2};

/// The integrator's work vectors: stage derivatives, trial states, the stage switching state.
/// Nothing in them outlives a call of `advance` except f0 (see `Memory::f0_valid`), so the envs
/// of a batch share one per thread instead of carrying their own
/// ([`super::Integrator::lend_scratch`]).
#[derive(Clone, Debug, Default)]
pub(crate) struct Scratch {
    /// Stage derivatives (RK4 uses k[0..3] for its stages 2-4, Dormand-Prince all 7).
    pub(crate) k: [Vec<Real>; 7],
    /// Stage state.
    pub(crate) ytmp: Vec<Real>,
    /// End of the trial step.
    pub(crate) y1: Vec<Real>,
    /// End of a partial step (event location).
    pub(crate) yp: Vec<Real>,
    /// The latest partial step past a boundary (event location).
    pub(crate) yb: Vec<Real>,
    /// Derivative at the start of the step.
    pub(crate) f0: Vec<Real>,
    /// Derivative at the end of the trial step.
    pub(crate) f1: Vec<Real>,
    /// Switching state at a stage (the fallback evaluates the switch at each stage).
    pub(crate) stage_active: Vec<bool>,
    /// The exact step's augmented state and its derivative, both axes (`exact.rs`).
    pub(crate) ez: Vec<Real>,
    /// The input kind of each agent in the current step (`exact.rs`).
    pub(crate) kinds: Vec<Kind>,
    /// The held input v of each agent in the current step (`exact.rs`).
    pub(crate) vs: Vec<Vec2>,
    /// The state at the start of a straight step (`straight.rs`).
    pub(crate) y0: Vec<Real>,
    /// A straight step's switch toggles, (time in the step, pair): at most 3 per pair.
    pub(crate) toggles: Vec<(Real, usize)>,
    /// A straight step's forcing (eq. (8)) at this time from its start, with the switches as
    /// they are now, is in `k[4]` (the last piece's end): the next piece starts from it (RK4
    /// on zeta only: the modal pieces' Gauss-Legendre nodes are inside each step).
    pub(crate) forcing_at: Option<Real>,
}

impl Scratch {
    pub(crate) fn sized(len: usize, pairs: usize) -> Self {
        let z = || vec![0.0; len];
        Scratch {
            k: [z(), z(), z(), z(), z(), z(), z()],
            ytmp: z(),
            y1: z(),
            yp: z(),
            yb: z(),
            f0: z(),
            f1: z(),
            stage_active: vec![false; pairs],
            // len = 4N + 3; the exact step's state has 2 (4N + 2) values (both axes), its
            // derivative 2 (2N + 1).
            ez: vec![0.0; 3 * len - 3],
            kinds: Vec::with_capacity((len - 3) / 4),
            vs: Vec::with_capacity((len - 3) / 4),
            y0: z(),
            toggles: Vec::with_capacity(3 * pairs),
            forcing_at: None,
        }
    }

    /// Whether it fits a state of length `len` with `pairs` agent-obstacle pairs.
    pub fn fits(&self, len: usize, pairs: usize) -> bool {
        self.f0.len() == len && self.stage_active.len() == pairs
    }

    /// Bytes held.
    pub(crate) fn memory_bytes(&self) -> usize {
        8 * (self.k.iter().map(Vec::capacity).sum::<usize>()
            + self.ytmp.capacity()
            + self.y1.capacity()
            + self.yp.capacity()
            + self.yb.capacity()
            + self.f0.capacity()
            + self.f1.capacity()
            + self.ez.capacity()
            + self.y0.capacity())
            + 16 * self.toggles.capacity()
            + 16 * self.vs.capacity()
            + self.kinds.capacity()
            + self.stage_active.capacity()
    }
}
