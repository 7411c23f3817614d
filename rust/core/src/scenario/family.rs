//! Scenario families: seeded random layouts drawn from a spec (`envs/random_*_v0.json`, ...).
//!
//! A family file names ranges instead of values; [`Family::sample`] turns a seed into a
//! [`Scenario`] with a ChaCha8 stream, so the same family and seed give the same scenario on
//! every machine and in every face (simulate, parallel_env, BatchEnv, the bench runner).
//! A draw is rejected when a robot would start (or end, at the goal) within `r_safe` of an
//! obstacle, when obstacles are closer than `min_gap`, or when no robot's straight path to the
//! goal comes within `r_safe` of an obstacle (avoidance would not be needed). After
//! `max_draws` rejected draws the spec is reported as impossible, with the reasons counted.

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::scenario::MAX_EDGES;
use crate::scenario::{
    AgentSpec, FormationSpec, Gains, GraphSpec, MetricsSpec, ObstacleSpec, RewardSpec, Scenario, ScenarioSpec, SimSpec,
};
use crate::{Real, Vec2};

/// A real range, written as a number (fixed) or `[lo, hi]` (uniform).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum Range {
    Fixed(Real),
    Uniform([Real; 2]),
}

impl Range {
    fn bounds(self) -> (Real, Real) {
        match self {
            Range::Fixed(x) => (x, x),
            Range::Uniform([a, b]) => (a, b),
        }
    }
    fn check(self, path: &str, min: Real, min_inclusive: bool) -> Result<()> {
        let (a, b) = self.bounds();
        if !a.is_finite() || !b.is_finite() {
            return Err(Error::invalid(path, format!("must be finite, got [{a}, {b}]")));
        }
        if a > b {
            return Err(Error::invalid(path, format!("lower bound {a} > upper bound {b}")));
        }
        let bad = if min_inclusive { a < min } else { a <= min };
        if bad {
            let op = if min_inclusive { ">=" } else { ">" };
            return Err(Error::invalid(path, format!("must be {op} {min}, got {a}")));
        }
        Ok(())
    }
    fn draw(self, rng: &mut ChaCha8Rng) -> Real {
        let (a, b) = self.bounds();
        if a == b {
            a
        } else {
            a + (b - a) * rng.random::<Real>()
        }
    }
}

/// An integer range, written as a number or `[lo, hi]` (inclusive).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum Count {
    Fixed(u32),
    Uniform([u32; 2]),
}

impl Count {
    fn bounds(self) -> (u32, u32) {
        match self {
            Count::Fixed(x) => (x, x),
            Count::Uniform([a, b]) => (a, b),
        }
    }
    fn check(self, path: &str, min: u32, max: u32) -> Result<()> {
        let (a, b) = self.bounds();
        if a > b {
            return Err(Error::invalid(path, format!("lower bound {a} > upper bound {b}")));
        }
        if a < min || b > max {
            return Err(Error::invalid(path, format!("must lie in [{min}, {max}], got [{a}, {b}]")));
        }
        Ok(())
    }
    /// The value when the range is a single value, else an error naming `path`.
    fn fixed(self, path: &str, what: &str) -> Result<usize> {
        match self.bounds() {
            (a, b) if a == b => Ok(a as usize),
            (a, b) => Err(Error::invalid(
                path,
                format!("an env that draws its layouts from a family needs a fixed number of {what}, got [{a}, {b}]"),
            )),
        }
    }
    fn draw(self, rng: &mut ChaCha8Rng) -> u32 {
        let (a, b) = self.bounds();
        // u32 sampling: the same values on 32- and 64-bit targets.
        if a == b {
            a
        } else {
            rng.random_range(a..=b)
        }
    }
}

/// Formation shapes, laid out in a frame whose +y axis points from the goal toward the start.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Shape {
    /// Regular polygon with side `spacing`.
    Polygon,
    /// Robots abreast, `spacing` apart, across the direction of travel.
    Line,
    /// A V pointing toward the goal, `spacing` between neighbours on each arm.
    Wedge,
    /// Rows of ceil(sqrt(N)) robots, `spacing` apart.
    Grid,
    /// Uniform in a disc of radius spacing * sqrt(N) / 2, no two robots closer than spacing / 2.
    Random,
}

/// Formation graph kinds.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GraphKind {
    Complete,
    /// A cycle (a path for N <= 2).
    Ring,
    Path,
    /// A random spanning tree with degrees <= `max_degree`, plus each other admissible edge
    /// with probability `extra_edge_prob`.
    Random,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FormationFamily {
    /// Shapes drawn uniformly.
    pub shapes: Vec<Shape>,
    /// Neighbour distance in the shape, metres.
    pub spacing: Range,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GraphFamily {
    /// Kinds drawn uniformly.
    pub kinds: Vec<GraphKind>,
    /// Degree bound of the `random` kind (>= 2).
    #[serde(default = "default_max_degree")]
    pub max_degree: u32,
    /// Probability of each extra edge of the `random` kind.
    #[serde(default = "default_extra")]
    pub extra_edge_prob: Real,
}

fn default_max_degree() -> u32 {
    4
}
fn default_extra() -> Real {
    0.2
}

/// How obstacles are placed.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FieldKind {
    /// `count` circles with centres in a band around the start-goal segment.
    Scatter,
    /// Two walls of `count` circles each, parallel to the direction of travel, `width` apart.
    Corridor,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObstacleFamily {
    /// How the obstacles are placed: `scatter` or `corridor`.
    pub kind: FieldKind,
    /// Number of obstacles (scatter) or of circles per wall (corridor).
    pub count: Count,
    /// Radius R_k, metres (one draw per obstacle; one per corridor).
    pub radius: Range,
    /// Smallest boundary-to-boundary gap between two obstacles (scatter), or between
    /// consecutive circles of a wall (corridor), metres.
    #[serde(default)]
    pub min_gap: Real,
    /// Where along the start-goal segment the centres (scatter) or the corridor's middle
    /// (corridor) lie, as fractions from the start (0) to the goal (1).
    #[serde(default = "default_along")]
    pub along: Range,
    /// Scatter: centres within this distance of the segment, metres. Corridor: the corridor's
    /// axis is shifted sideways by a draw from [-lateral, lateral].
    #[serde(default)]
    pub lateral: Real,
    /// Corridor only: free width between the walls' boundaries, metres.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub width: Option<Range>,
}

fn default_along() -> Range {
    Range::Uniform([0.25, 0.75])
}

/// Where the group starts: centroid uniform in a disc, in formation, each robot jittered.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StartFamily {
    /// Centre of the disc the start centroid is drawn in, metres.
    pub center: [Real; 2],
    /// Radius of that disc, metres (0: the centroid starts at `center`).
    #[serde(default)]
    pub radius: Real,
    /// Each robot's start is displaced uniformly in a disc of this radius, metres.
    #[serde(default)]
    pub jitter: Real,
}

/// Gains as ranges (see [`Gains`] for the symbols).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GainsFamily {
    /// Formation gain c_f of eq. (3).
    pub c_f: Range,
    /// Proportional group gain c_P of eq. (6).
    pub c_p: Range,
    /// Integral group gain c_I of eq. (6).
    pub c_i: Range,
    /// Barrier gain c_alpha of eq. (8).
    pub c_alpha: Range,
    /// Diffusion gain c_zeta of eq. (10).
    pub c_zeta: Range,
}

/// A family file as written.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FamilySpec {
    /// Versioned family name, e.g. `random_sparse_v0`.
    pub family: String,
    /// Free text: what the family tests.
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub description: String,
    /// Number of robots N.
    pub agents: Count,
    pub formation: FormationFamily,
    pub graph: GraphFamily,
    pub obstacles: ObstacleFamily,
    pub start: StartFamily,
    /// Where the centroid is driven; default [0, 0].
    #[serde(default)]
    pub goal: [Real; 2],
    pub gains: GainsFamily,
    /// Safe distance R_safe to any obstacle boundary, metres.
    pub r_safe: Range,
    /// A scenario's `sim` section, copied into each drawn layout.
    #[serde(default)]
    pub sim: SimSpec,
    /// A scenario's `metrics` section, copied into each drawn layout.
    #[serde(default)]
    pub metrics: MetricsSpec,
    /// A scenario's `reward` section, copied into each drawn layout.
    #[serde(default)]
    pub reward: RewardSpec,
    /// Rejected draws allowed before the spec is reported as impossible.
    #[serde(default = "default_max_draws")]
    pub max_draws: u32,
}

fn default_max_draws() -> u32 {
    1000
}

/// Largest number of robots or obstacles a family may ask for.
pub const MAX_COUNT: u32 = 10_000;
/// Largest `max_draws`: a rejected draw costs up to milliseconds, so this bounds an impossible
/// spec's search to seconds.
pub const MAX_DRAWS: u32 = 100_000;
/// Placement attempts per obstacle within one draw.
const PLACE_TRIES: u32 = 50;

/// A validated family.
#[derive(Clone, Debug)]
pub struct Family {
    spec: FamilySpec,
}

/// One scenario drawn from a family.
#[derive(Clone, Debug)]
pub struct Sample {
    pub scenario: Scenario,
    /// Draws it took (1 = the first draw was accepted).
    pub draws: u32,
}

/// Why a draw was rejected (counted in the impossible-spec error).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Reject {
    ObstaclePlacement,
    StartTooClose,
    GoalTooClose,
    NotInTheWay,
    Scenario,
}

const REJECT_NAMES: [&str; 5] = [
    "an obstacle could not be placed (min_gap)",
    "a robot would start within r_safe of an obstacle",
    "a robot's goal position is within r_safe of an obstacle",
    "no obstacle lies within r_safe of any robot's straight path (avoidance not needed)",
    "the drawn scenario failed validation",
];

fn fin(path: &str, x: Real, min: Real) -> Result<()> {
    if !x.is_finite() || x < min {
        return Err(Error::invalid(path, format!("must be a finite number >= {min}, got {x}")));
    }
    Ok(())
}

impl Family {
    /// Parses JSON text; errors name the JSON path.
    pub fn from_json(text: &str) -> Result<Self> {
        Family::new(crate::error::parse_json(text, "family")?)
    }

    /// Validates the ranges that can be checked without drawing.
    pub fn new(spec: FamilySpec) -> Result<Self> {
        if spec.family.trim().is_empty() {
            return Err(Error::invalid("family", "must not be empty"));
        }
        spec.agents.check("agents", 1, MAX_COUNT)?;
        if spec.formation.shapes.is_empty() {
            return Err(Error::invalid("formation.shapes", "must list at least one shape"));
        }
        spec.formation.spacing.check("formation.spacing", 0.0, false)?;
        let g = &spec.graph;
        if g.kinds.is_empty() {
            return Err(Error::invalid("graph.kinds", "must list at least one kind"));
        }
        if g.kinds.contains(&GraphKind::Random) && g.max_degree < 2 && spec.agents.bounds().1 > 2 {
            return Err(Error::invalid(
                "graph.max_degree",
                format!("must be >= 2 for a connected graph on more than 2 robots, got {}", g.max_degree),
            ));
        }
        if !(0.0..=1.0).contains(&g.extra_edge_prob) {
            return Err(Error::invalid(
                "graph.extra_edge_prob",
                format!("must lie in [0, 1], got {}", g.extra_edge_prob),
            ));
        }
        let o = &spec.obstacles;
        o.count.check("obstacles.count", 0, MAX_COUNT)?;
        o.radius.check("obstacles.radius", 0.0, false)?;
        fin("obstacles.min_gap", o.min_gap, 0.0)?;
        fin("obstacles.lateral", o.lateral, 0.0)?;
        o.along.check("obstacles.along", 0.0, true)?;
        if o.along.bounds().1 > 1.0 {
            return Err(Error::invalid(
                "obstacles.along",
                format!("must lie in [0, 1], got upper bound {}", o.along.bounds().1),
            ));
        }
        match (o.kind, o.width) {
            (FieldKind::Corridor, None) => {
                return Err(Error::invalid("obstacles.width", "is required for kind corridor"))
            }
            (FieldKind::Corridor, Some(w)) => w.check("obstacles.width", 0.0, false)?,
            (FieldKind::Scatter, Some(_)) => {
                return Err(Error::invalid("obstacles.width", "applies to kind corridor only"))
            }
            (FieldKind::Scatter, None) => {}
        }
        for (c, x) in spec.start.center.iter().chain(spec.goal.iter()).enumerate() {
            if !x.is_finite() {
                let path = if c < 2 { format!("start.center[{c}]") } else { format!("goal[{}]", c - 2) };
                return Err(Error::invalid(path, format!("must be a finite number, got {x}")));
            }
        }
        fin("start.radius", spec.start.radius, 0.0)?;
        fin("start.jitter", spec.start.jitter, 0.0)?;
        let gs = &spec.gains;
        gs.c_f.check("gains.c_f", 0.0, false)?;
        gs.c_p.check("gains.c_p", 0.0, false)?;
        gs.c_i.check("gains.c_i", 0.0, true)?;
        gs.c_alpha.check("gains.c_alpha", 0.0, false)?;
        gs.c_zeta.check("gains.c_zeta", 0.0, false)?;
        spec.r_safe.check("r_safe", 0.0, false)?;
        if spec.max_draws == 0 || spec.max_draws > MAX_DRAWS {
            return Err(Error::invalid("max_draws", format!("must be in 1..={MAX_DRAWS}, got {}", spec.max_draws)));
        }
        let n_max = spec.agents.bounds().1 as u64;
        if spec.graph.kinds.contains(&GraphKind::Complete) && n_max * n_max.saturating_sub(1) / 2 > MAX_EDGES as u64 {
            return Err(Error::invalid(
                "graph.kinds",
                format!(
                    "a complete graph on up to {n_max} agents has {} edges, over the limit of {MAX_EDGES}",
                    n_max * (n_max - 1) / 2
                ),
            ));
        }
        Ok(Family { spec })
    }

    pub fn spec(&self) -> &FamilySpec {
        &self.spec
    }

    pub fn name(&self) -> &str {
        &self.spec.family
    }

    /// The family as pretty JSON (defaults filled in).
    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(&self.spec).expect("validated family serialises")
    }

    /// (N, m, neighbour bound) shared by every draw, which an env that redraws its layout at
    /// each reset needs (its observation and state sizes must not change); an error names the
    /// range that is not fixed.
    pub fn fixed_shape(&self) -> Result<(usize, usize, usize)> {
        let s = &self.spec;
        let n = s.agents.fixed("agents", "robots")?;
        let c = s.obstacles.count.fixed("obstacles.count", "obstacles")?;
        let m = if s.obstacles.kind == FieldKind::Corridor { 2 * c } else { c };
        let cap = n.saturating_sub(1);
        let deg = s
            .graph
            .kinds
            .iter()
            .map(|k| match k {
                GraphKind::Complete => cap,
                GraphKind::Ring | GraphKind::Path => cap.min(2),
                GraphKind::Random => cap.min(s.graph.max_degree.max(2) as usize),
            })
            .max()
            .unwrap_or(0);
        Ok((n, m, deg))
    }

    /// Draws the scenario of `seed`: the same seed gives the same scenario everywhere.
    pub fn sample(&self, seed: u64) -> Result<Sample> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut rejects = [0u32; 5];
        for draw in 1..=self.spec.max_draws {
            match self.draw(&mut rng, seed, draw) {
                Ok(scenario) => return Ok(Sample { scenario, draws: draw }),
                Err(r) => rejects[r as usize] += 1,
            }
        }
        let reasons: Vec<String> =
            rejects.iter().zip(REJECT_NAMES).filter(|(c, _)| **c > 0).map(|(c, n)| format!("{c} x {n}")).collect();
        Err(Error::invalid(
            "family",
            format!(
                "{}: no valid layout in max_draws = {} draws for seed {seed} (rejected: {}); \
                 the obstacles, start region and formation cannot be made to fit, so relax the spec",
                self.spec.family,
                self.spec.max_draws,
                reasons.join("; ")
            ),
        ))
    }

    fn draw(&self, rng: &mut ChaCha8Rng, seed: u64, draw: u32) -> std::result::Result<Scenario, Reject> {
        let s = &self.spec;
        let n = s.agents.draw(rng) as usize;
        let shape = s.formation.shapes[rng.random_range(0..s.formation.shapes.len() as u32) as usize];
        let spacing = s.formation.spacing.draw(rng);
        let kind = s.graph.kinds[rng.random_range(0..s.graph.kinds.len() as u32) as usize];
        let gains = Gains {
            c_f: s.gains.c_f.draw(rng),
            c_p: s.gains.c_p.draw(rng),
            c_i: s.gains.c_i.draw(rng),
            c_alpha: s.gains.c_alpha.draw(rng),
            c_zeta: s.gains.c_zeta.draw(rng),
        };
        let r_safe = s.r_safe.draw(rng);
        let goal = Vec2::new(s.goal[0], s.goal[1]);
        let start = Vec2::new(s.start.center[0], s.start.center[1]) + s.start.radius * disc(rng);
        // Frame: `fwd` from start to goal, `side` to its left.
        let travel = goal - start;
        let fwd = if travel.norm() > 0.0 { travel / travel.norm() } else { Vec2::new(0.0, -1.0) };
        let side = Vec2::new(-fwd.y, fwd.x);
        let local = shape_offsets(shape, n, spacing, rng);
        let offsets: Vec<Vec2> = local.iter().map(|q| q.x * side - q.y * fwd).collect();
        let edges = graph_edges(kind, n, s.graph.max_degree as usize, s.graph.extra_edge_prob, rng);
        let p0: Vec<Vec2> = offsets.iter().map(|o| start + o + s.start.jitter * disc(rng)).collect();
        let pg: Vec<Vec2> = offsets.iter().map(|o| goal + o).collect();

        let obstacles = self.place_obstacles(rng, start, goal, fwd, side, r_safe)?;
        let clear = |q: &Vec2| obstacles.iter().all(|(c, r)| (q - c).norm() - r > r_safe);
        if !p0.iter().all(clear) {
            return Err(Reject::StartTooClose);
        }
        if !pg.iter().all(clear) {
            return Err(Reject::GoalTooClose);
        }
        let in_the_way = !obstacles.is_empty()
            && p0
                .iter()
                .zip(&pg)
                .any(|(a, b)| obstacles.iter().any(|(c, r)| segment_distance(*a, *b, *c) < r + r_safe));
        if !obstacles.is_empty() && !in_the_way {
            return Err(Reject::NotInTheWay);
        }

        let spec = ScenarioSpec {
            name: format!("{}_seed{seed}", s.family),
            description: format!(
                "Drawn from family {} with seed {seed} (draw {draw}): {n} robots, {shape:?} formation, {kind:?} graph, {} obstacles.",
                s.family,
                obstacles.len()
            ),
            agents: p0.iter().map(|p| AgentSpec { position: [p.x, p.y], zeta: [0.0, 0.0] }).collect(),
            formation: FormationSpec { offsets: offsets.iter().map(|o| [o.x, o.y]).collect() },
            graph: GraphSpec { edges, weights: None },
            obstacles: obstacles.iter().map(|(c, r)| ObstacleSpec { center: [c.x, c.y], radius: *r }).collect(),
            gains,
            r_safe,
            goal: s.goal,
            gamma: [0.0, 0.0],
            sim: SimSpec { exact_amortize: true, ..s.sim.clone() },
            metrics: s.metrics.clone(),
            reward: s.reward.clone(),
        };
        Scenario::new(spec).map_err(|_| Reject::Scenario)
    }

    fn place_obstacles(
        &self,
        rng: &mut ChaCha8Rng,
        start: Vec2,
        goal: Vec2,
        fwd: Vec2,
        side: Vec2,
        _r_safe: Real,
    ) -> std::result::Result<Vec<(Vec2, Real)>, Reject> {
        let o = &self.spec.obstacles;
        let count = o.count.draw(rng) as usize;
        let travel = goal - start;
        let mut out: Vec<(Vec2, Real)> = Vec::with_capacity(count * 2);
        match o.kind {
            FieldKind::Scatter => {
                for _ in 0..count {
                    let mut placed = false;
                    for _ in 0..PLACE_TRIES {
                        let c =
                            start + o.along.draw(rng) * travel + o.lateral * (2.0 * rng.random::<Real>() - 1.0) * side;
                        let r = o.radius.draw(rng);
                        if out.iter().all(|(c2, r2)| (c - c2).norm() - r - r2 >= o.min_gap) {
                            out.push((c, r));
                            placed = true;
                            break;
                        }
                    }
                    if !placed {
                        return Err(Reject::ObstaclePlacement);
                    }
                }
            }
            FieldKind::Corridor => {
                let width = o.width.expect("validated").draw(rng);
                let r = o.radius.draw(rng);
                let mid = start + o.along.draw(rng) * travel + o.lateral * (2.0 * rng.random::<Real>() - 1.0) * side;
                let pitch = 2.0 * r + o.min_gap;
                for wall in [-1.0, 1.0] {
                    for j in 0..count {
                        let along = (j as Real - (count as Real - 1.0) / 2.0) * pitch;
                        out.push((mid + along * fwd + wall * (width / 2.0 + r) * side, r));
                    }
                }
            }
        }
        Ok(out)
    }
}

/// Uniform point in the unit disc.
fn disc(rng: &mut ChaCha8Rng) -> Vec2 {
    let r = rng.random::<Real>().sqrt();
    let t = 2.0 * std::f64::consts::PI * rng.random::<Real>();
    Vec2::new(r * t.cos(), r * t.sin())
}

/// Distance from c to the segment [a, b].
fn segment_distance(a: Vec2, b: Vec2, c: Vec2) -> Real {
    let ab = b - a;
    let l2 = ab.norm_squared();
    let t = if l2 > 0.0 { ((c - a).dot(&ab) / l2).clamp(0.0, 1.0) } else { 0.0 };
    (a + t * ab - c).norm()
}

/// Offsets of a shape in the local frame (x: sideways, y: backwards from the goal), centred.
fn shape_offsets(shape: Shape, n: usize, s: Real, rng: &mut ChaCha8Rng) -> Vec<Vec2> {
    let mut q: Vec<Vec2> = match shape {
        Shape::Polygon if n >= 3 => {
            let rad = s / (2.0 * (std::f64::consts::PI / n as Real).sin());
            (0..n)
                .map(|i| {
                    let t = 2.0 * std::f64::consts::PI * i as Real / n as Real;
                    Vec2::new(rad * t.sin(), -rad * t.cos())
                })
                .collect()
        }
        Shape::Polygon | Shape::Line => (0..n).map(|i| Vec2::new(i as Real * s, 0.0)).collect(),
        Shape::Wedge => (0..n)
            .map(|i| {
                // Tip first, then alternately left and right arm, 45 degrees back.
                let k = i.div_ceil(2) as Real;
                let sign = if i % 2 == 1 { -1.0 } else { 1.0 };
                let h = s * std::f64::consts::FRAC_1_SQRT_2;
                Vec2::new(sign * k * h, k * h)
            })
            .collect(),
        Shape::Grid => {
            let cols = (n as Real).sqrt().ceil() as usize;
            (0..n).map(|i| Vec2::new((i % cols) as Real * s, (i / cols) as Real * s)).collect()
        }
        Shape::Random => {
            let rad = s * (n as Real).sqrt() / 2.0;
            let mut pts: Vec<Vec2> = Vec::with_capacity(n);
            // Bounded: the disc holds n points at spacing s / 2 with room to spare (packing
            // density about 1/4); after the tries a point is accepted regardless.
            for _ in 0..n {
                let mut p = rad * disc(rng);
                for _ in 0..100 {
                    if pts.iter().all(|q| (p - q).norm() >= s / 2.0) {
                        break;
                    }
                    p = rad * disc(rng);
                }
                pts.push(p);
            }
            pts
        }
    };
    let mean = q.iter().sum::<Vec2>() / n as Real;
    q.iter_mut().for_each(|p| *p -= mean);
    q
}

/// Edges of a connected graph of the given kind on n nodes.
fn graph_edges(kind: GraphKind, n: usize, max_degree: usize, extra: Real, rng: &mut ChaCha8Rng) -> Vec<[usize; 2]> {
    let mut edges = Vec::new();
    match kind {
        GraphKind::Complete => {
            for i in 0..n {
                for j in i + 1..n {
                    edges.push([i, j]);
                }
            }
        }
        GraphKind::Path => edges.extend((1..n).map(|i| [i - 1, i])),
        GraphKind::Ring => {
            edges.extend((1..n).map(|i| [i - 1, i]));
            if n >= 3 {
                edges.push([n - 1, 0]);
            }
        }
        GraphKind::Random => {
            let d = max_degree.max(2);
            let mut order: Vec<usize> = (0..n).collect();
            for i in (1..n).rev() {
                let j = rng.random_range(0..=i as u32) as usize;
                order.swap(i, j);
            }
            let mut deg = vec![0usize; n];
            let mut adj = vec![false; n * n];
            for k in 1..n {
                // A tree with max degree d >= 2 always has a leaf (degree <= 1 < d) to attach to.
                let open: Vec<usize> = order[..k].iter().copied().filter(|&u| deg[u] < d).collect();
                let u = open[rng.random_range(0..open.len() as u32) as usize];
                let v = order[k];
                edges.push([u.min(v), u.max(v)]);
                deg[u] += 1;
                deg[v] += 1;
                adj[u * n + v] = true;
                adj[v * n + u] = true;
            }
            for i in 0..n {
                for j in i + 1..n {
                    let r = rng.random::<Real>();
                    if !adj[i * n + j] && r < extra && deg[i] < d && deg[j] < d {
                        edges.push([i, j]);
                        deg[i] += 1;
                        deg[j] += 1;
                    }
                }
            }
        }
    }
    edges
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rng() -> ChaCha8Rng {
        ChaCha8Rng::seed_from_u64(7)
    }

    #[test]
    fn random_graphs_are_connected_and_degree_bounded() {
        let mut r = rng();
        for n in 1..40 {
            let e = graph_edges(GraphKind::Random, n, 3, 0.5, &mut r);
            let g = crate::model::graph::Graph::new(n, &e, &vec![1.0; e.len()]).expect("connected, no duplicates");
            for i in 0..n {
                assert!(g.neighbours(i).count() <= 3, "n {n} node {i}");
            }
        }
    }

    #[test]
    fn shapes_are_centred_and_spaced() {
        let mut r = rng();
        for shape in [Shape::Polygon, Shape::Line, Shape::Wedge, Shape::Grid, Shape::Random] {
            for n in [1, 2, 3, 7, 24] {
                let q = shape_offsets(shape, n, 2.0, &mut r);
                assert_eq!(q.len(), n);
                assert!(q.iter().sum::<Vec2>().norm() < 1e-9, "{shape:?} {n}");
                if shape != Shape::Random && n >= 2 {
                    let dmin = (0..n)
                        .flat_map(|i| (i + 1..n).map(move |j| (i, j)))
                        .map(|(i, j)| (q[i] - q[j]).norm())
                        .fold(Real::INFINITY, Real::min);
                    assert!((dmin - 2.0).abs() < 1e-9, "{shape:?} n {n}: closest pair {dmin}");
                }
            }
        }
    }

    #[test]
    fn segment_distance_cases() {
        let a = Vec2::new(0.0, 0.0);
        let b = Vec2::new(2.0, 0.0);
        assert_eq!(segment_distance(a, b, Vec2::new(1.0, 3.0)), 3.0);
        assert_eq!(segment_distance(a, b, Vec2::new(5.0, 4.0)), 5.0);
        assert_eq!(segment_distance(a, a, Vec2::new(3.0, 4.0)), 5.0);
    }
}
