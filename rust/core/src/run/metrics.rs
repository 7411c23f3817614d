//! Run metrics, computed on every run from every accepted integration point.

use serde::{Serialize, Serializer};

use crate::integrate::{Crossing, Observer, Stats};
use crate::model::avoidance::boundary_distance;
use crate::model::dynamics::Layout;
use crate::model::formation::formation_error;
use crate::model::group::centroid;
use crate::scenario::Scenario;
use crate::Real;

// Non-finite values serialise as null, so that every serialised form of the metrics (JSON,
// Python objects through pythonize, then `json.dump`) is valid JSON: `min_clearance_overall`
// is +inf without obstacles, and a distance can overflow at coordinates near 1e308.
fn finite_or_null<S: Serializer>(x: &Real, s: S) -> Result<S::Ok, S::Error> {
    x.is_finite().then_some(*x).serialize(s)
}

fn finite_or_null_seq<S: Serializer>(v: &[Real], s: S) -> Result<S::Ok, S::Error> {
    s.collect_seq(v.iter().map(|x| x.is_finite().then_some(*x)))
}

fn finite_or_null_rows<S: Serializer>(v: &[Vec<Real>], s: S) -> Result<S::Ok, S::Error> {
    s.collect_seq(v.iter().map(|row| row.iter().map(|x| x.is_finite().then_some(*x)).collect::<Vec<_>>()))
}

/// The limits of `safe_success` on a scenario, in metres: avoid while keeping the formation.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SafeLimits {
    /// Least clearance to every obstacle boundary: `safe_clearance_ratio` x R_safe.
    pub clearance: Real,
    /// Largest formation error: `safe_formation_ratio` x the formation's shortest edge
    /// (+inf without edges).
    pub formation_error: Real,
}

impl SafeLimits {
    /// The limits of `sc` (its `metrics` section).
    pub fn of(sc: &Scenario) -> Self {
        let m = &sc.spec().metrics;
        SafeLimits {
            clearance: m.safe_clearance_ratio * sc.r_safe,
            formation_error: m.safe_formation_ratio * shortest_edge(sc),
        }
    }

    /// Whether an episode with this outcome is a safe success: `success`, every clearance >=
    /// the limit (so no collision) and the formation error never above its limit. A NaN fails.
    pub fn admit(&self, success: bool, min_clearance: Real, formation_error_peak: Real) -> bool {
        success && min_clearance >= self.clearance && formation_error_peak <= self.formation_error
    }
}

/// The formation's scale: the least ||p*_j - p*_i|| over the graph's edges (+inf without edges).
pub fn shortest_edge(sc: &Scenario) -> Real {
    let mut least = Real::INFINITY;
    for i in 0..sc.num_agents() {
        for (j, _) in sc.graph.neighbours(i) {
            least = least.min((sc.offsets[j] - sc.offsets[i]).norm());
        }
    }
    least
}

/// Entry into or exit from a safe annulus (the barrier term of eq. (8) switching on or off).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct AnnulusEvent {
    pub agent: usize,
    pub obstacle: usize,
    pub time: Real,
    /// "enter" or "exit".
    pub kind: &'static str,
}

/// An agent found inside an obstacle (distance to the boundary < 0) at an accepted point.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Collision {
    pub agent: usize,
    pub obstacle: usize,
    /// First accepted point found inside.
    pub time: Real,
    /// Deepest penetration, metres (> 0).
    #[serde(serialize_with = "finite_or_null")]
    pub depth: Real,
}

/// Everything measured on one run. A value that is not finite (`min_clearance_overall` without
/// obstacles, a distance that overflows) is serialised as null.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Metrics {
    /// max over edges of ||(p_j - p_i) - (p*_j - p*_i)|| at the last sample.
    #[serde(serialize_with = "finite_or_null")]
    pub formation_error_final: Real,
    /// Largest formation error over the samples.
    #[serde(serialize_with = "finite_or_null")]
    pub formation_error_peak: Real,
    /// ||p_cen - g|| at the last sample.
    #[serde(serialize_with = "finite_or_null")]
    pub centroid_distance_final: Real,
    /// Minimum over the run of each agent's distance to each obstacle boundary, [agent][obstacle].
    #[serde(serialize_with = "finite_or_null_rows")]
    pub min_clearance: Vec<Vec<Real>>,
    /// Smallest entry of `min_clearance`: +inf without obstacles, serialised as null.
    #[serde(serialize_with = "finite_or_null")]
    pub min_clearance_overall: Real,
    /// Every entry into / exit from a safe annulus, in time order.
    pub annulus_events: Vec<AnnulusEvent>,
    /// Collisions (agent inside an obstacle), one per episode of penetration.
    pub collisions: Vec<Collision>,
    /// Intervals [start, end] during which two or more agents were inside annuli (Assumption 2.1).
    pub assumption_2_1_violations: Vec<[Real; 2]>,
    /// Total time Assumption 2.1 was violated, seconds.
    #[serde(serialize_with = "finite_or_null")]
    pub assumption_2_1_violation_time: Real,
    /// Distance travelled by each agent (polyline through the accepted points), metres.
    #[serde(serialize_with = "finite_or_null_seq")]
    pub path_length: Vec<Real>,
    /// Control effort, integral of sum_i ||u_i||^2 dt.
    #[serde(serialize_with = "finite_or_null")]
    pub control_effort: Real,
    /// First sample time after which formation error and centroid distance stay below
    /// `converge_tol`; null if the run does not end converged.
    pub time_to_converge: Option<Real>,
    /// The tolerance used for `time_to_converge`.
    pub converge_tol: Real,
    /// Integrator work counters.
    pub integrator: Stats,
}

/// Builds [`Metrics`] as an [`Observer`] of the integrator, plus per-sample series.
#[derive(Clone, Debug)]
pub struct Recorder {
    layout: Layout,
    m: usize,
    min_clearance: Vec<Real>,
    inside: Vec<bool>,
    collisions: Vec<Collision>,
    open_collision: Vec<Option<usize>>,
    events: Vec<AnnulusEvent>,
    active_count: Vec<u32>,
    agents_active: u32,
    violation_open: Option<Real>,
    violations: Vec<[Real; 2]>,
    /// Formation error per sample.
    pub formation_error: Vec<Real>,
    /// Centroid distance to the goal per sample.
    pub centroid_distance: Vec<Real>,
    sample_t: Vec<Real>,
    last_p: Vec<crate::Vec2>,
    path: Vec<Real>,
}

impl Recorder {
    /// A recorder for a run that starts in `active` (pairs already in an annulus count as
    /// entering at t = 0).
    pub fn new(sc: &Scenario, y0: &[Real], active: &[bool]) -> Self {
        let n = sc.num_agents();
        let m = sc.num_obstacles();
        let mut r = Recorder {
            layout: Layout { n },
            m,
            min_clearance: vec![Real::INFINITY; n * m],
            inside: vec![false; n * m],
            collisions: vec![],
            open_collision: vec![None; n * m],
            events: vec![],
            active_count: vec![0; n],
            agents_active: 0,
            violation_open: None,
            violations: vec![],
            formation_error: vec![],
            centroid_distance: vec![],
            sample_t: vec![],
            last_p: Layout { n }.p(y0).to_vec(),
            path: vec![0.0; n],
        };
        for (pair, &a) in active.iter().enumerate() {
            if a {
                r.crossing(Crossing { time: 0.0, agent: pair / m, obstacle: pair % m, entering: true });
            }
        }
        r.point_with(sc, 0.0, y0);
        r
    }

    fn point_with(&mut self, sc: &Scenario, t: Real, y: &[Real]) {
        let p = self.layout.p(y);
        for (i, pi) in p.iter().enumerate() {
            self.path[i] += (pi - self.last_p[i]).norm();
            self.last_p[i] = *pi;
            for (k, o) in sc.obstacles.iter().enumerate() {
                let pair = i * self.m + k;
                let d = boundary_distance(*pi, o);
                if d < self.min_clearance[pair] {
                    self.min_clearance[pair] = d;
                }
                if d < 0.0 {
                    match self.open_collision[pair] {
                        Some(c) => self.collisions[c].depth = self.collisions[c].depth.max(-d),
                        None => {
                            self.open_collision[pair] = Some(self.collisions.len());
                            self.collisions.push(Collision { agent: i, obstacle: k, time: t, depth: -d });
                        }
                    }
                    self.inside[pair] = true;
                } else {
                    self.inside[pair] = false;
                    self.open_collision[pair] = None;
                }
            }
        }
    }

    /// Records the output sample at time t (an env step boundary).
    pub fn sample(&mut self, sc: &Scenario, t: Real, y: &[Real]) {
        let p = self.layout.p(y);
        self.formation_error.push(formation_error(p, &sc.offsets, &sc.graph));
        self.centroid_distance.push((centroid(p) - sc.goal).norm());
        self.sample_t.push(t);
    }

    /// Closes open intervals and assembles the metrics.
    pub fn finish(mut self, sc: &Scenario, t_end: Real, y: &[Real], stats: Stats) -> Metrics {
        if let Some(t0) = self.violation_open.take() {
            self.violations.push([t0, t_end]);
        }
        let tol = sc.converge_tol();
        let mut time_to_converge = None;
        for k in (0..self.sample_t.len()).rev() {
            if self.formation_error[k] < tol && self.centroid_distance[k] < tol {
                time_to_converge = Some(self.sample_t[k]);
            } else {
                break;
            }
        }
        let n = self.layout.n;
        let m = self.m;
        Metrics {
            formation_error_final: *self.formation_error.last().unwrap_or(&Real::NAN),
            formation_error_peak: self.formation_error.iter().copied().fold(0.0, Real::max),
            centroid_distance_final: *self.centroid_distance.last().unwrap_or(&Real::NAN),
            min_clearance: (0..n).map(|i| self.min_clearance[i * m..(i + 1) * m].to_vec()).collect(),
            min_clearance_overall: self.min_clearance.iter().copied().fold(Real::INFINITY, Real::min),
            annulus_events: self.events,
            collisions: self.collisions,
            assumption_2_1_violation_time: self.violations.iter().fold(0.0, |acc, v| acc + (v[1] - v[0])),
            assumption_2_1_violations: self.violations,
            path_length: self.path,
            control_effort: y[self.layout.effort()],
            time_to_converge,
            converge_tol: tol,
            integrator: stats,
        }
    }
}

/// A recorder bound to its scenario, as the integrator's observer.
pub struct Observing<'a> {
    pub sc: &'a Scenario,
    pub rec: &'a mut Recorder,
}

impl Observer for Observing<'_> {
    fn point(&mut self, t: Real, y: &[Real], _active: &[bool]) {
        self.rec.point_with(self.sc, t, y);
    }
    fn crossing(&mut self, c: Crossing) {
        self.rec.crossing(c);
    }
    fn rim(&mut self, agent: usize, _obstacle: usize, time: Real, riding: bool) {
        // Assumption 2.1's count: a robot riding a rim is outside its annulus (`Observer::rim`).
        self.rec.count(agent, !riding, time);
    }
    /// The metrics taken at accepted points (path length, clearances, collisions) see an exact
    /// free-space step at `sim.substeps` points, as an RK4 run at those substeps.
    fn wants_substep_points(&self) -> bool {
        true
    }
}

impl Recorder {
    fn crossing(&mut self, c: Crossing) {
        self.events.push(AnnulusEvent {
            agent: c.agent,
            obstacle: c.obstacle,
            time: c.time,
            kind: if c.entering { "enter" } else { "exit" },
        });
        self.count(c.agent, c.entering, c.time);
    }

    /// One annulus of `agent` more (`entering`) or less at `time`, for Assumption 2.1.
    fn count(&mut self, agent: usize, entering: bool, time: Real) {
        let cnt = &mut self.active_count[agent];
        let was = *cnt > 0;
        if entering {
            *cnt += 1;
        } else {
            *cnt = cnt.saturating_sub(1);
        }
        let now = *cnt > 0;
        match (was, now) {
            (false, true) => self.agents_active += 1,
            (true, false) => self.agents_active -= 1,
            _ => {}
        }
        if self.agents_active >= 2 && self.violation_open.is_none() {
            self.violation_open = Some(time);
        } else if self.agents_active < 2 {
            if let Some(t0) = self.violation_open.take() {
                self.violations.push([t0, time]);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fig1() -> Scenario {
        crate::scenario::builtin::load("paper_fig1_v0").unwrap()
    }

    #[test]
    fn safe_limits_come_from_r_safe_and_the_shortest_edge() {
        // Offsets (0, 0), (0, 3), (-2, 0) on the complete graph: edges 3, 2 and sqrt(13) m.
        let sc = fig1();
        assert_eq!(shortest_edge(&sc), 2.0);
        assert_eq!(SafeLimits::of(&sc), SafeLimits { clearance: 0.25, formation_error: 1.0 });
    }

    #[test]
    fn admit_holds_at_both_edges_and_fails_past_them() {
        let lim = SafeLimits { clearance: 0.25, formation_error: 1.0 };
        let below = |x: Real| x - x * Real::EPSILON;
        let above = |x: Real| x + x * Real::EPSILON;
        assert!(lim.admit(true, 0.25, 1.0));
        assert!(!lim.admit(false, 0.25, 1.0));
        assert!(!lim.admit(true, below(0.25), 1.0));
        assert!(!lim.admit(true, 0.25, above(1.0)));
        assert!(lim.admit(true, Real::INFINITY, 0.0), "no obstacle is clear of every obstacle");
        assert!(!lim.admit(true, Real::NAN, 0.0) && !lim.admit(true, 1.0, Real::NAN));
        assert!(!lim.admit(true, -0.1, 0.0), "a collision is never safe");
    }
}
