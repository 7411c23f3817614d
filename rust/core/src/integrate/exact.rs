//! Exact free-space steps: away from every safe annulus the closed loop is linear.
//!
//! With every annulus term off (alpha = 0 in eq. (8)), eqs. (1)-(11) are linear and
//! time-invariant and separate into identical x and y parts. Per axis, with the augmented state
//!
//! ```text
//! z = [p (N) | zeta (N) | gamma (1) | p* (N) | g (1) | v (N)]        (4N + 2 values)
//! dp_i/dt    = u_i,   u_i = c_f sum_j w_ij ((p_j - p_i) - (p*_j - p*_i)) - c_P (p_cen - g)
//!                           + c_I gamma + zeta_i                        (eqs. (2)-(7), (11))
//! dzeta_i/dt = c_zeta sum_j w_ij (zeta_j - zeta_i)                      (eq. (10), alpha = 0)
//! dgamma/dt  = g - p_cen                                                (eq. (6))
//! d(p*, g, v)/dt = 0
//! ```
//!
//! (u_i as the input mode says: `Replace` u_i = v_i, `Residual` the law plus v_i,
//! `ReplacePlusZeta` v_i + zeta_i, `LawNoDiffusion` the law without zeta_i, and zeta_i held),
//! z' = A z, so a step of size h is z(h) = e^{A h} z(0): the formation offsets, the goal and a
//! policy's zero-order-hold input v enter as constant states, so one matrix serves both axes,
//! every layout with the same graph and gains, and every action. The control effort
//! int sum_i |u_i|^2 dt over the step is the quadratic form z(0)' W z(0),
//! W = int_0^h e^{A't} C'C e^{At} dt (C the rows of u), from the same exponential by Van Loan's
//! block method: exp([[-A', C'C], [0, A]] h) = [[., F12], [0, e^{Ah}]], W = e^{Ah}' F12.
//!
//! The step is taken only when a bound proves that no robot reaches any safe annulus within
//! it (else the event-locating integrator takes it). With z_d the dynamic part
//! (p, zeta, gamma) and A_d its block, z_d'' = e^{A_d t} z_d''(0) (the constant states drop out
//! of the second derivative), so |p_i''(t)| <= e^{|A_d| h} |z_d''(0)| in the max norm, and by
//! Taylor's theorem p_i stays within rho = h^2 / 2 e^{|A_d| h} |(z_x'', z_y'')(0)| of the
//! segment p_i(0) + t p_i'(0), t in [0, h]. The step is exact when that tube keeps a margin from
//! every annulus boundary. A robot whose velocity depends on no dynamic state (mode `replace`:
//! p_i' = v_i) moves on the segment itself, and its tube has radius 0. The certificate needs
//! only A (sparse), not the exponential, so a refused step costs a few dozen multiplications.

use std::sync::{Arc, Mutex};

use nalgebra::DMatrix;

use crate::model::dynamics::{AgentInput, Layout};
use crate::scenario::Scenario;
use crate::{Real, Vec2};

/// Distance the certified tube must keep from every annulus boundary, on top of the bound:
/// covers the rounding of the exponential and of the chord test (metres, plus 1e-12 relative).
const MARGIN: Real = 1e-9;

/// The input mode of one agent, as a matrix structure.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[repr(u8)]
pub(crate) enum Kind {
    Law,
    Replace,
    Residual,
    ReplacePlusZeta,
    LawNoDiffusion,
}

impl Kind {
    fn of(input: AgentInput) -> (Kind, Vec2) {
        match input {
            AgentInput::Law => (Kind::Law, Vec2::zeros()),
            AgentInput::Replace(v) => (Kind::Replace, v),
            AgentInput::Residual(v) => (Kind::Residual, v),
            AgentInput::ReplacePlusZeta(v) => (Kind::ReplacePlusZeta, v),
            AgentInput::LawNoDiffusion => (Kind::LawNoDiffusion, Vec2::zeros()),
        }
    }
}

/// The linear system of one (graph, gains, step, input kinds): A's dynamic rows and the
/// certificate's constants. Cheap to build (no exponential) and shared by the envs that have it.
#[derive(Debug)]
pub(crate) struct System {
    n: usize,
    h: Real,
    kinds: Vec<Kind>,
    key: Key,
    /// The rows of A for the positions (the velocities p_i'(0) = row i of A z), sparse: row
    /// i's nonzeros are `a_entries[a_start[i]..a_start[i + 1]]`, (column, value).
    a_start: Vec<usize>,
    a_entries: Vec<(usize, Real)>,
    /// The rows of A_d A for the dynamic states (z_d''(0) = A_d A z in one product), sparse
    /// as above.
    a2_start: Vec<usize>,
    a2_entries: Vec<(usize, Real)>,
    /// Robots whose velocity depends on no dynamic state (mode `replace`: p_i' = v_i): they
    /// move on the segment itself, with no tube around it.
    straight: Vec<bool>,
    /// h^2 / 2 e^{|A_d| h}: the radius, per unit of |z_d''(0)|, of the tube around the segment
    /// from p_i(0) along h p_i'(0) that holds p_i over the step (Taylor's remainder).
    tube: Real,
    /// |A_d| in the max norm (the tube of a substep is h_s^2 / 2 e^{|A_d| h_s}).
    norm: Real,
    /// Certified steps a family layout waits for before the exponential is fetched (see
    /// [`threshold`]); u32::MAX: never usable.
    threshold: u32,
    /// Eq. (10)'s diffusion in its eigenbasis, for the straight step's pieces (`straight.rs`).
    modes: Option<Modes>,
}

/// Eq. (10)'s diffusion, dzeta/dt = -c_zeta (L x I) zeta, in the eigenbasis of the graph's
/// Laplacian: L is symmetric (the graph is undirected), L = V diag(lambda) V^T with V
/// orthogonal, so e^{-c_zeta L t} = V diag(e^{-rate t}) V^T for every t at the cost of N
/// exponentials.
#[derive(Debug)]
pub(crate) struct Modes {
    /// c_zeta lambda_k >= 0 per mode.
    pub(crate) rate: Vec<Real>,
    /// V, row-major N x N: v[i * N + k] is robot i's part of mode k.
    pub(crate) v: Vec<Real>,
    /// V^T, row-major: mode k's column of V is vt[k * N..(k + 1) * N].
    pub(crate) vt: Vec<Real>,
}

/// Most iterations nalgebra's symmetric eigensolver may take (bounded work): a small
/// Laplacian converges in a handful; past this the straight step keeps RK4 on zeta.
const EIGEN_MAX_ITERATIONS: usize = 1000;

impl Modes {
    pub(crate) fn of(sc: &Scenario) -> Option<Modes> {
        let n = sc.num_agents();
        let l = DMatrix::from_row_slice(n, n, &sc.graph.laplacian());
        let e = nalgebra::linalg::SymmetricEigen::try_new(l, Real::EPSILON, EIGEN_MAX_ITERATIONS)?;
        // L is positive semi-definite: a negative eigenvalue is rounding of a zero one.
        let rate: Vec<Real> = e.eigenvalues.iter().map(|&x| sc.gains.c_zeta * x.max(0.0)).collect();
        let (mut v, mut vt) = (vec![0.0; n * n], vec![0.0; n * n]);
        for i in 0..n {
            for k in 0..n {
                v[i * n + k] = e.eigenvectors[(i, k)];
                vt[k * n + i] = e.eigenvectors[(i, k)];
            }
        }
        rate.iter().chain(&v).all(|x| x.is_finite()).then_some(Modes { rate, v, vt })
    }
}

/// One env's exact step: its system, the certified steps it has seen with it, and the
/// exponential ([`Exponential`]), fetched only once those steps pay for it.
#[derive(Debug, Clone)]
pub(crate) struct ExactStep {
    sys: Arc<System>,
    /// Wait for the threshold (`sim.exact_amortize`: a layout drawn from a family).
    wait: bool,
    /// Certified steps seen so far with this system (in this episode).
    certified: u32,
    exp: Option<Arc<Exponential>>,
    /// The substep map of the last k asked for: (k, its tube factor, e^{A h / k} and its effort
    /// form), held here so that a substep takes no lock.
    sub: Option<(u32, Real, Arc<Map>)>,
}

/// One step map: the dynamic rows of e^{A tau} and the effort form W over [0, tau]
/// (symmetrised; its upper triangle, off-diagonal doubled: z' W z = sum_{r <= c} w_rc z_r z_c),
/// both sparse: only the entries that can be non-zero (see [`Pattern`]) and are, each row's in
/// column order. Skipping an exact zero term leaves a sum's bits as they were.
#[derive(Debug)]
pub(crate) struct Map {
    /// Row r of e^{A tau} (r < 2N + 1) is `phi[phi_start[r]..phi_start[r + 1]]`, (column, value).
    phi_start: Vec<usize>,
    phi: Vec<(usize, Real)>,
    /// W's rows with an entry: (row, end in `w`); the row's entries (column >= row, value) are
    /// `w[previous end..end]`.
    w_rows: Vec<(usize, usize)>,
    w: Vec<(usize, Real)>,
    /// The zeta rows read only zeta (eq. (10) alone drives it, as in mode `replace`): then
    /// [`zeta_rows`] serves, and writes all of its output or nothing.
    zeta_closed: bool,
    /// The zeta rows as a dense N x N matrix (row-major) when each has all N zeta columns (a
    /// connected graph's diffusion: every entry of e^{-c_zeta L tau} is positive); else empty.
    zeta_dense: Vec<Real>,
}

/// e^{Ah} and the effort form of one key, shared by every env that has it.
#[derive(Debug)]
pub(crate) struct Exponential {
    /// The step map over h: e^{Ah}'s dynamic rows and the effort form.
    map: Map,
    /// The inner points' maps ([`Powers`]), built at the first request of an observer that
    /// wants them (`Observer::wants_substep_points`: `simulate`'s metrics), never by the env.
    powers: Mutex<Option<Arc<Powers>>>,
    /// The substep map e^{A h / k} of the last k asked for (RK4's exact substeps).
    sub: Mutex<Option<(u32, Arc<Map>)>>,
}

/// The maps from a step's start to its inner points t0 + j h / k, j = 1..k - 1: the powers
/// e^{A j h / k} (dynamic rows) and the effort forms W_j over [0, j h / k], from the j-th power
/// of the Van Loan block exponential at h / k (exp(M h / k)^j = exp(M j h / k)). Only for
/// reporting: the step's end point is always e^{Ah} itself.
#[derive(Debug)]
pub(crate) struct Powers {
    k: u32,
    /// The maps over j h / k for j = 1..k - 1.
    maps: Vec<Map>,
}

/// Certified steps a layout drawn from a family (`sim.exact_amortize`) waits for, per episode,
/// before it computes (or fetches) the exponential: about the steps whose savings pay for one exponential of the
/// 2 (4N + 2) Van Loan matrix (0.07 ms at N = 3, 6 ms at N = 20 on the reference machine,
/// against 1 to 15 us saved per step), so that a family env whose graph changes at every reset
/// and whose episodes are short or crowded does not pay more for exponentials than it saves.
/// 10 at N = 3, 21 at N = 4, 270 at N = 10, 2,000 at N = 20. A pure function of N: every env
/// decides alone, deterministically. A fixed scenario's graph never changes, and its
/// exponential is computed once per process: it takes the exact step from the first certified
/// one (waiting cost N = 10 envs 30 RK4 steps per episode, 11x the exact step's cost).
fn threshold(n: usize) -> u32 {
    let dim = (4 * n + 2) as Real;
    (10.0 * (dim / 14.0).powi(3)).ceil().max(1.0) as u32
}

/// Largest |A_d| h (max norm) for which the exact step is considered (see `System::build`).
const MAX_NORM_H: Real = 50.0;

/// Dimensions of the augmented per-axis state.
#[derive(Clone, Copy)]
struct Dims {
    n: usize,
}

impl Dims {
    const fn dim(self) -> usize {
        4 * self.n + 2
    }
    const fn dynamic(self) -> usize {
        2 * self.n + 1
    }
    const fn zeta(self) -> usize {
        self.n
    }
    const fn gamma(self) -> usize {
        2 * self.n
    }
    const fn offsets(self) -> usize {
        2 * self.n + 1
    }
    const fn goal(self) -> usize {
        3 * self.n + 1
    }
    const fn input(self) -> usize {
        3 * self.n + 2
    }
}

/// Most exponentials kept for reuse (a batch on a fixed scenario needs one, a family one per
/// graph it draws); the oldest is dropped beyond it.
const CACHE_SIZE: usize = 256;

type Key = Vec<u64>;

static CACHE: Mutex<Vec<(Key, Arc<Exponential>)>> = Mutex::new(Vec::new());
static SYSTEMS: Mutex<Vec<Arc<System>>> = Mutex::new(Vec::new());

fn key(sc: &Scenario, kinds: &[Kind], h: Real) -> Key {
    let g = &sc.gains;
    let n = sc.num_agents();
    let mut k = vec![n as u64, h.to_bits(), g.c_f.to_bits(), g.c_p.to_bits(), g.c_i.to_bits(), g.c_zeta.to_bits()];
    k.extend(kinds.iter().map(|&c| c as u64));
    for i in 0..n {
        for (j, w) in sc.graph.neighbours(i) {
            k.extend([i as u64, j as u64, w.to_bits()]);
        }
    }
    k
}

/// The continuous-time matrix A of the augmented per-axis system.
fn matrix(sc: &Scenario, kinds: &[Kind]) -> DMatrix<Real> {
    let n = sc.num_agents();
    let d = Dims { n };
    let g = &sc.gains;
    let mut a = DMatrix::<Real>::zeros(d.dim(), d.dim());
    for (i, &kind) in kinds.iter().enumerate() {
        let law = matches!(kind, Kind::Law | Kind::Residual | Kind::LawNoDiffusion);
        if law {
            // Eq. (3): c_f sum_j w_ij ((p_j - p_i) - (p*_j - p*_i)).
            for (j, w) in sc.graph.neighbours(i) {
                a[(i, j)] += g.c_f * w;
                a[(i, i)] -= g.c_f * w;
                a[(i, d.offsets() + j)] -= g.c_f * w;
                a[(i, d.offsets() + i)] += g.c_f * w;
            }
            // Eq. (6): -c_P (p_cen - g) + c_I gamma.
            for j in 0..n {
                a[(i, j)] -= g.c_p / n as Real;
            }
            a[(i, d.goal())] += g.c_p;
            a[(i, d.gamma())] += g.c_i;
        }
        if matches!(kind, Kind::Law | Kind::Residual | Kind::ReplacePlusZeta) {
            a[(i, d.zeta() + i)] += 1.0; // eq. (11)
        }
        if matches!(kind, Kind::Replace | Kind::Residual | Kind::ReplacePlusZeta) {
            a[(i, d.input() + i)] += 1.0;
        }
        if kind != Kind::LawNoDiffusion {
            // Eq. (10) with alpha = 0.
            for (j, w) in sc.graph.neighbours(i) {
                a[(d.zeta() + i, d.zeta() + j)] += g.c_zeta * w;
                a[(d.zeta() + i, d.zeta() + i)] -= g.c_zeta * w;
            }
        }
    }
    for j in 0..n {
        a[(d.gamma(), j)] -= 1.0 / n as Real;
    }
    a[(d.gamma(), d.goal())] += 1.0;
    a
}

impl Exponential {
    /// From the process-wide cache, or computed: a pure function of the key, so sharing
    /// changes no bit.
    fn get(sc: &Scenario, kinds: &[Kind], h: Real, k: &Key) -> Arc<Exponential> {
        // A poisoned lock only means another thread panicked while holding it; the list itself
        // is always valid.
        if let Some((_, e)) = CACHE.lock().unwrap_or_else(|p| p.into_inner()).iter().find(|(kk, _)| kk == k) {
            return e.clone();
        }
        let e = Arc::new(Exponential::build(sc, kinds, h));
        let mut c = CACHE.lock().unwrap_or_else(|p| p.into_inner());
        if !c.iter().any(|(kk, _)| kk == k) {
            if c.len() >= CACHE_SIZE {
                c.remove(0);
            }
            c.push((k.clone(), e.clone()));
        }
        e
    }

    fn build(sc: &Scenario, kinds: &[Kind], h: Real) -> Exponential {
        let map = Map::of(&van_loan(sc, kinds, h).exp(), &Pattern::of(sc, kinds));
        Exponential { map, powers: Mutex::new(None), sub: Mutex::new(None) }
    }

    /// The substep map e^{A h / k} (built once per k, then shared).
    fn substep(&self, sc: &Scenario, kinds: &[Kind], h: Real, k: u32) -> Arc<Map> {
        // A poisoned lock only means another thread panicked while holding it; the value is
        // always valid (set in one assignment).
        let mut slot = self.sub.lock().unwrap_or_else(|p| p.into_inner());
        if let Some((_, m)) = slot.as_ref().filter(|(kk, _)| *kk == k) {
            return m.clone();
        }
        let m = Arc::new(Map::of(&van_loan(sc, kinds, h / k as Real).exp(), &Pattern::of(sc, kinds)));
        *slot = Some((k, m.clone()));
        m
    }

    /// The inner points' maps for k points per step (built once per k, then shared).
    fn powers(&self, sc: &Scenario, kinds: &[Kind], h: Real, k: u32) -> Arc<Powers> {
        // A poisoned lock only means another thread panicked while holding it; the value is
        // always valid (set in one assignment).
        let mut slot = self.powers.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(p) = slot.as_ref().filter(|p| p.k == k) {
            return p.clone();
        }
        let pattern = Pattern::of(sc, kinds);
        let f = van_loan(sc, kinds, h / k as Real).exp();
        let mut fj = f.clone();
        let mut maps = Vec::with_capacity(k as usize - 1);
        for j in 1..k {
            if j > 1 {
                fj = &fj * &f;
            }
            maps.push(Map::of(&fj, &pattern));
        }
        let p = Arc::new(Powers { k, maps });
        *slot = Some(p.clone());
        p
    }
}

/// Eqs. (1)-(11) with alpha = 0, control effort: Van Loan's block matrix [[-A', C'C], [0, A]] h,
/// with C the rows of u (the p rows of A).
fn van_loan(sc: &Scenario, kinds: &[Kind], h: Real) -> DMatrix<Real> {
    let n = sc.num_agents();
    let dim = Dims { n }.dim();
    let a = matrix(sc, kinds);
    let c = a.rows(0, n).into_owned();
    let q = c.transpose() * &c;
    let mut big = DMatrix::<Real>::zeros(2 * dim, 2 * dim);
    big.view_mut((0, 0), (dim, dim)).copy_from(&(-a.transpose() * h));
    big.view_mut((0, dim), (dim, dim)).copy_from(&(&q * h));
    big.view_mut((dim, dim), (dim, dim)).copy_from(&(&a * h));
    big
}

/// Where the step map can be non-zero. Entry (r, c) of e^{A t} is zero for every t unless
/// state r depends on state c through a chain of A's non-zero entries (the power series of
/// e^{A t} has no other terms), and W_rc unless some u_k depends on both r and c. In mode
/// `replace` most of both are zero (p_i(h) = p_i + h v_i, effort h |v_i|^2); computed, their
/// entries are rounding noise or exact zeros, so neither is stored.
struct Pattern {
    dim: usize,
    dy: usize,
    /// reach[r * dim + c]: state r depends on state c (r < dim, reflexive).
    reach: Vec<bool>,
    /// w[r * dim + c]: W_rc can be non-zero.
    w: Vec<bool>,
}

impl Pattern {
    fn of(sc: &Scenario, kinds: &[Kind]) -> Pattern {
        let n = sc.num_agents();
        let d = Dims { n };
        let (dim, dy) = (d.dim(), d.dynamic());
        let a = matrix(sc, kinds);
        let mut reach: Vec<bool> =
            (0..dim * dim).map(|rc| rc / dim == rc % dim || a[(rc / dim, rc % dim)] != 0.0).collect();
        // Transitive closure (Floyd-Warshall on booleans): dim <= a few hundred, built once per key.
        for k in 0..dim {
            for r in 0..dim {
                if reach[r * dim + k] {
                    for c in 0..dim {
                        if reach[k * dim + c] {
                            reach[r * dim + c] = true;
                        }
                    }
                }
            }
        }
        // u_k = row k of A (k < N): it depends on c where some entry A[k][j] != 0 reaches c.
        let mut u_dep = vec![false; n * dim];
        for k in 0..n {
            for j in (0..dim).filter(|&j| a[(k, j)] != 0.0) {
                for c in 0..dim {
                    u_dep[k * dim + c] |= reach[j * dim + c];
                }
            }
        }
        let w =
            (0..dim * dim).map(|rc| (0..n).any(|k| u_dep[k * dim + rc / dim] && u_dep[k * dim + rc % dim])).collect();
        Pattern { dim, dy, reach, w }
    }
}

impl Map {
    /// From exp of Van Loan's matrix over a time tau: the dynamic rows of e^{A tau} and the
    /// effort form W = e^{A tau}' F12 (symmetrised; upper triangle, off-diagonal doubled).
    fn of(f: &DMatrix<Real>, pat: &Pattern) -> Map {
        let (dim, dy) = (pat.dim, pat.dy);
        let phi_m = f.view((dim, dim), (dim, dim)).into_owned();
        let f12 = f.view((0, dim), (dim, dim)).into_owned();
        let wm = phi_m.transpose() * f12;
        let wm = (&wm + wm.transpose()) * 0.5;
        let (mut phi_start, mut phi) = (vec![0], vec![]);
        for r in 0..dy {
            phi.extend(
                (0..dim).filter(|&c| pat.reach[r * dim + c] && phi_m[(r, c)] != 0.0).map(|c| (c, phi_m[(r, c)])),
            );
            phi_start.push(phi.len());
        }
        let (mut w_rows, mut w) = (vec![], vec![]);
        for r in 0..dim {
            let before = w.len();
            for c in (r..dim).filter(|&c| pat.w[r * dim + c]) {
                let v = if c == r { wm[(r, r)] } else { 2.0 * wm[(r, c)] };
                if v != 0.0 {
                    w.push((c, v));
                }
            }
            if w.len() > before {
                w_rows.push((r, w.len()));
            }
        }
        let d = Dims { n: (dim - 2) / 4 };
        let zeta_closed =
            phi[phi_start[d.zeta()]..phi_start[d.gamma()]].iter().all(|&(c, _)| (d.zeta()..d.gamma()).contains(&c));
        let zeta_rows = &phi[phi_start[d.zeta()]..phi_start[d.gamma()]];
        let zeta_dense = if zeta_closed && zeta_rows.len() == d.n * d.n {
            zeta_rows.iter().map(|&(_, a)| a).collect()
        } else {
            vec![]
        };
        Map { phi_start, phi, w_rows, w, zeta_closed, zeta_dense }
    }
}

/// The augmented state from y, both axes interleaved, z[2 c + axis]: p, zeta, gamma as in y;
/// then p*, g, v.
fn fill(sc: &Scenario, d: Dims, y: &[Real], vs: &[Vec2], z: &mut [Real]) {
    let (n, dy) = (d.n, d.dynamic());
    z[..2 * dy].copy_from_slice(&y[..2 * dy]);
    // The constant states as (x, y) pairs: offsets (N), goal (1), inputs (N), in z's order.
    let zp: &mut [[Real; 2]] = bytemuck::cast_slice_mut(&mut z[2 * d.offsets()..2 * d.dim()]);
    let (offsets, rest) = zp.split_at_mut(n);
    let (goal, inputs) = rest.split_at_mut(1);
    for (o, q) in offsets.iter_mut().zip(&sc.offsets) {
        *o = [q.x, q.y];
    }
    goal[0] = [sc.goal.x, sc.goal.y];
    for (o, v) in inputs.iter_mut().zip(vs) {
        *o = [v.x, v.y];
    }
}

/// Eqs. (1)-(11) with alpha = 0 over one step: applies a step map to the augmented state z
/// (both axes interleaved): the dynamic part of y (2N + 1 rows per axis) into `out`, and y's
/// effort plus the step's.
fn apply(m: &Map, z: &[Real], y: &[Real], out: &mut [Real]) {
    // z as (x, y) pairs: the two axes' products pair up.
    let zp: &[[Real; 2]] = bytemuck::cast_slice(z);
    // z_d(h) = rows of e^{Ah} z (the dynamic part of y has the layout of z's first rows).
    let dy = m.phi_start.len() - 1;
    for (r, o) in out[..2 * dy].chunks_exact_mut(2).enumerate() {
        let (mut sx, mut sy) = (0.0, 0.0);
        for &(c, a) in &m.phi[m.phi_start[r]..m.phi_start[r + 1]] {
            let zc = zp[c];
            sx += a * zc[0];
            sy += a * zc[1];
        }
        o[0] = sx;
        o[1] = sy;
    }
    // Effort: z' W z on each axis (W's upper triangle, row by row).
    let mut effort = 0.0;
    let mut from = 0;
    for &(r, to) in &m.w_rows {
        let (mut sx, mut sy) = (0.0, 0.0);
        for &(c, w) in &m.w[from..to] {
            let zc = zp[c];
            sx += w * zc[0];
            sy += w * zc[1];
        }
        from = to;
        effort += zp[r][0] * sx + zp[r][1] * sy;
    }
    let e = 2 * dy; // the effort's index in y (Layout::effort: 4N + 2 = 2 (2N + 1))
    out[e] = y[e] + effort;
}

/// Eq. (10) with alpha = 0: the zeta rows of a step map applied to y (N points into `zeta`);
/// false (`zeta` untouched) if a zeta row reads a state other than zeta.
fn zeta_rows(m: &Map, n: usize, y: &[Real], zeta: &mut [Vec2]) -> bool {
    if !m.zeta_closed {
        return false;
    }
    let d = Dims { n };
    let yz: &[[Real; 2]] = bytemuck::cast_slice(&y[2 * d.zeta()..2 * d.gamma()]);
    // The small groups (the paper's 3, the families' 4) dense and unrolled: the same products
    // summed in the same column order from 0, so the sparse loop's bits.
    macro_rules! fixed {
        ($($n:literal)*) => {
            if m.zeta_dense.len() == n * n {
                match n {
                    $($n => return dense_zeta_rows::<$n>(&m.zeta_dense, yz, zeta),)*
                    _ => {}
                }
            }
        };
    }
    fixed!(2 3 4 5 6);
    let rows = &m.phi_start[d.zeta()..=d.gamma()];
    for (w, z) in rows.windows(2).zip(zeta.iter_mut()) {
        let (mut sx, mut sy) = (0.0, 0.0);
        for &(c, a) in &m.phi[w[0]..w[1]] {
            // Columns below zeta's are wrapped to large indices, so one check covers both ends
            // (never fails: `zeta_closed`).
            let Some(yc) = yz.get(c.wrapping_sub(n)) else { return false };
            sx += a * yc[0];
            sy += a * yc[1];
        }
        *z = Vec2::new(sx, sy);
    }
    true
}

/// [`zeta_rows`] for N robots known at compile time, from the dense rows.
fn dense_zeta_rows<const N: usize>(a: &[Real], yz: &[[Real; 2]], zeta: &mut [Vec2]) -> bool {
    let yz: &[[Real; 2]; N] = yz.try_into().expect("N zeta points");
    for (row, z) in a.chunks_exact(N).zip(&mut zeta[..N]) {
        let row: &[Real; N] = row.try_into().expect("rows of N");
        let (mut sx, mut sy) = (0.0, 0.0);
        for c in 0..N {
            sx += row[c] * yz[c][0];
            sy += row[c] * yz[c][1];
        }
        *z = Vec2::new(sx, sy);
    }
    true
}

impl Powers {
    /// zeta at the j-th inner point (1 <= j < k) of a step from y, as [`ExactStep::free_zeta`]
    /// gives the end's.
    pub(crate) fn zeta_at(&self, j: usize, n: usize, y: &[Real], zeta: &mut [Vec2]) -> bool {
        zeta_rows(&self.maps[j - 1], n, y, zeta)
    }

    /// The state at the j-th inner point (1 <= j < k) of a step from y, whose augmented state
    /// `z` the step has filled (`ExactStep::step`), into `out`.
    pub(crate) fn point(&self, j: usize, y: &[Real], z: &[Real], out: &mut [Real]) {
        apply(&self.maps[j - 1], z, y, out);
    }
}

impl System {
    fn build(sc: &Scenario, kinds: &[Kind], h: Real, key: Key) -> System {
        let n = sc.num_agents();
        let d = Dims { n };
        let (dim, dy) = (d.dim(), d.dynamic());
        let a = matrix(sc, kinds);
        let sparse = |m: &DMatrix<Real>, rows: usize| {
            let (mut start, mut entries) = (vec![0], vec![]);
            for r in 0..rows {
                entries.extend((0..dim).filter(|&c| m[(r, c)] != 0.0).map(|c| (c, m[(r, c)])));
                start.push(entries.len());
            }
            (start, entries)
        };
        let (a_start, a_entries) = sparse(&a, n);
        let a2 = a.view((0, 0), (dy, dy)) * a.rows(0, dy);
        let (a2_start, a2_entries) = sparse(&a2, dy);
        let straight = (0..n).map(|i| (0..dy).all(|c| a[(i, c)] == 0.0)).collect();
        // |A_d| in the max norm: the largest absolute row sum of the dynamic block.
        let norm = (0..dy).map(|r| (0..dy).map(|c| a[(r, c)].abs()).sum::<Real>()).fold(0.0, Real::max);
        // Past |A_d| h = MAX_NORM_H the tube factor e^{|A_d| h} > 1e21 refuses every step, and
        // nalgebra's exponential of a matrix with huge or non-finite entries (gains near the
        // largest float) would not be meaningful: such a system never takes the exact step.
        let usable = (norm * h).is_finite() && norm * h <= MAX_NORM_H;
        System {
            n,
            h,
            kinds: kinds.to_vec(),
            key,
            a_start,
            a_entries,
            a2_start,
            a2_entries,
            straight,
            tube: if usable { h * h / 2.0 * (norm * h).exp() } else { Real::INFINITY },
            norm,
            threshold: if usable { threshold(n) } else { u32::MAX },
            modes: Modes::of(sc),
        }
    }
}

impl ExactStep {
    /// The system of `sc`'s graph and gains, step h and these input kinds (shared, from the
    /// process-wide list, or built).
    pub(crate) fn new(sc: &Scenario, kinds: &[Kind], h: Real, wait: bool) -> ExactStep {
        let k = key(sc, kinds, h);
        // A poisoned lock only means another thread panicked while holding it; the list itself
        // is always valid.
        let found = SYSTEMS.lock().unwrap_or_else(|p| p.into_inner()).iter().find(|s| s.key == k).cloned();
        let sys = found.unwrap_or_else(|| {
            let sys = Arc::new(System::build(sc, kinds, h, k));
            let mut c = SYSTEMS.lock().unwrap_or_else(|p| p.into_inner());
            if c.len() >= CACHE_SIZE {
                c.remove(0);
            }
            c.push(sys.clone());
            sys
        });
        ExactStep { sys, wait, certified: 0, exp: None, sub: None }
    }

    /// Back to the state of a new one (the same system): no certified step counted, no
    /// exponential held.
    pub(crate) fn restart(&mut self) {
        self.certified = 0;
        self.exp = None;
        self.sub = None;
    }

    /// Whether this system is the one of `sc` with these input kinds (`check_key`: compare the
    /// graph and gains too, after a reset, where a family env may have drawn a new layout).
    pub(crate) fn fits(&self, sc: &Scenario, kinds: &[Kind], check_key: bool) -> bool {
        self.sys.kinds == kinds && (!check_key || self.sys.key == key(sc, kinds, self.sys.h))
    }

    /// The exact step from y, written into `out` (p, zeta, gamma, effort), if no robot can
    /// reach a safe annulus within it and the exponential is at hand; false (`out`
    /// unspecified) otherwise. `z` is scratch of 2 (4N + 2) + 2 (2N + 1) values; both axes are
    /// processed together (x, y interleaved).
    pub(crate) fn step(&mut self, sc: &Scenario, y: &[Real], vs: &[Vec2], z: &mut [Real], out: &mut [Real]) -> bool {
        let d = Dims { n: self.sys.n };
        let dim = d.dim();
        let (z, zd) = z.split_at_mut(2 * dim);
        fill(sc, d, y, vs, z);
        if !sc.obstacles.is_empty() && !self.sys.certify(sc, y, z, zd, self.sys.h, self.sys.tube) {
            return false;
        }
        if !self.after_certified(sc) {
            return false;
        }
        // Set by `after_certified` returning true.
        let Some(e) = self.exp.as_deref() else { return false };
        apply(&e.map, z, y, out);
        true
    }

    /// One exact RK4 substep of size h / k from y (into `out`), under the same conditions as
    /// [`ExactStep::step`] for that shorter step: its own tube, h_s^2 / 2 e^{|A_d| h_s}, and the
    /// map e^{A h / k}. A certified substep counts toward the threshold as a step does.
    pub(crate) fn substep(
        &mut self,
        sc: &Scenario,
        k: u32,
        y: &[Real],
        vs: &[Vec2],
        z: &mut [Real],
        out: &mut [Real],
    ) -> bool {
        if self.sys.threshold == u32::MAX {
            return false;
        }
        let d = Dims { n: self.sys.n };
        let dim = d.dim();
        let hs = self.sys.h / k as Real;
        let tube = match self.sub {
            Some((kk, tube, _)) if kk == k => tube,
            _ => hs * hs / 2.0 * (self.sys.norm * hs).exp(),
        };
        let (z, zd) = z.split_at_mut(2 * dim);
        fill(sc, d, y, vs, z);
        if !sc.obstacles.is_empty() && !self.sys.certify(sc, y, z, zd, hs, tube) {
            return false;
        }
        if !self.after_certified(sc) {
            return false;
        }
        if !matches!(self.sub, Some((kk, _, _)) if kk == k) {
            // Set by `after_certified` returning true.
            let Some(e) = self.exp.as_deref() else { return false };
            let m = e.substep(sc, &self.sys.kinds, self.sys.h, k);
            self.sub = Some((k, tube, m));
        }
        // Set just above.
        let Some((_, _, map)) = self.sub.as_ref() else { return false };
        apply(map, z, y, out);
        true
    }

    /// Eq. (10) with alpha = 0 over the whole step, for a step whose robots all move straight
    /// and meet no annulus (`straight.rs` has shown it): zeta(h) = the zeta rows of e^{Ah}
    /// applied to y, into `zeta` (N points). Counts as a certified step; false (`zeta`
    /// untouched) while the exponential may not be used yet, or if a zeta row reads a state
    /// other than zeta (not so in mode `replace`, where eq. (10) alone drives zeta).
    pub(crate) fn free_zeta(&mut self, sc: &Scenario, y: &[Real], zeta: &mut [Vec2]) -> bool {
        if !self.after_certified(sc) {
            return false;
        }
        let Some(e) = self.exp.as_deref() else { return false };
        zeta_rows(&e.map, self.sys.n, y, zeta)
    }

    /// Counts a certified step; true once the exponential may be used (fetched the first time):
    /// at once, or for a family layout once the threshold is reached.
    fn after_certified(&mut self, sc: &Scenario) -> bool {
        self.certified = self.certified.saturating_add(1);
        if self.exp.is_none() {
            let sys = &self.sys;
            // (u32::MAX: never, see `System::build`.)
            if sys.threshold == u32::MAX || (self.wait && self.certified < sys.threshold) {
                return false;
            }
            self.exp = Some(Exponential::get(sc, &sys.kinds, sys.h, &sys.key));
        }
        true
    }

    /// Eq. (10)'s diffusion modes (None: the straight step integrates zeta by RK4).
    pub(crate) fn modes(&self) -> Option<&Modes> {
        self.sys.modes.as_ref()
    }

    /// The inner points' maps for k points per step; call only after `step` returned true (the
    /// exponential is then at hand).
    pub(crate) fn powers(&self, sc: &Scenario, k: u32) -> Arc<Powers> {
        let sys = &self.sys;
        // `step` returned true, which it does only with the exponential fetched.
        let e = self.exp.as_ref().expect("powers() after a successful step");
        e.powers(sc, &sys.kinds, sys.h, k)
    }
}

impl System {
    /// The certificate: with p_i'(0) = rows of A z and z_d''(0) = A_d A z, every robot
    /// stays within tube |z_d''(0)| of the segment p_i(0) + t p_i'(0), t in [0, h], and that
    /// tube keeps clear of every safe annulus.
    fn certify(&self, sc: &Scenario, y: &[Real], z: &[Real], zd: &mut [Real], h: Real, tube: Real) -> bool {
        let n = self.n;
        let dy = Dims { n }.dynamic();
        // (x, y) pairs, as in `apply`: one index check per term.
        let zp: &[[Real; 2]] = bytemuck::cast_slice(z);
        let product = |start: &[usize], entries: &[(usize, Real)], r: usize| {
            let (mut sx, mut sy) = (0.0, 0.0);
            for &(c, a) in &entries[start[r]..start[r + 1]] {
                let zc = zp[c];
                sx += a * zc[0];
                sy += a * zc[1];
            }
            [sx, sy]
        };
        // The tube's radius: 0 when every robot moves straight (z_d'' is then not needed).
        let mut rho = 0.0;
        if self.straight.iter().any(|&s| !s) {
            let (mut mx, mut my): (Real, Real) = (0.0, 0.0);
            for r in 0..dy {
                let [sx, sy] = product(&self.a2_start, &self.a2_entries, r);
                mx = mx.max(sx.abs());
                my = my.max(sy.abs());
            }
            rho = tube * (mx * mx + my * my).sqrt();
            if !rho.is_finite() {
                return false;
            }
        }
        let vel: &mut [[Real; 2]] = bytemuck::cast_slice_mut(&mut zd[..2 * n]);
        for (i, v) in vel.iter_mut().enumerate() {
            *v = product(&self.a_start, &self.a_entries, i);
        }
        let p0s = Layout { n }.p(y);
        for ((&p0, v), &straight) in p0s.iter().zip(vel.iter()).zip(&self.straight) {
            let rho = if straight { 0.0 } else { rho };
            let seg = h * Vec2::new(v[0], v[1]);
            let len2 = seg.norm_squared();
            let inv_len2 = if len2 > 0.0 { 1.0 / len2 } else { 0.0 };
            let scale = p0.norm() + seg.norm();
            for o in &sc.obstacles {
                // The segment's point nearest the centre; certified when it is farther than
                // R + R_safe + rho + margin (compared squared: both sides are >= 0).
                let t = ((o.center - p0).dot(&seg) * inv_len2).clamp(0.0, 1.0);
                let q = p0 + t * seg - o.center;
                let need = o.radius + sc.r_safe + rho + MARGIN + 1e-12 * (o.center.norm() + scale);
                // Written so that a NaN anywhere refuses the step.
                let certified = q.norm_squared() > need * need;
                if !certified {
                    return false;
                }
            }
        }
        true
    }
}

/// The input kinds and held inputs of a step (`inputs` empty: every agent on the law).
pub(crate) fn kinds_of(inputs: &[AgentInput], n: usize, kinds: &mut Vec<Kind>, vs: &mut Vec<Vec2>) {
    // Written in place once sized (every step but the first): no capacity check per push.
    kinds.resize(n, Kind::Law);
    vs.resize(n, Vec2::zeros());
    for (i, (k, v)) in kinds.iter_mut().zip(vs.iter_mut()).enumerate() {
        (*k, *v) = Kind::of(inputs.get(i).copied().unwrap_or_default());
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::integrate::{Integrator, NoObserver, WorldState};
    use crate::scenario::{builtin, Method};

    /// paper_fig1_v0 with its obstacles moved 100 m away: every step is free.
    fn free_space(exact: bool) -> Scenario {
        let mut spec = builtin::load("paper_fig1_v0").unwrap().spec().clone();
        for o in &mut spec.obstacles {
            o.center = [o.center[0] - 100.0, o.center[1] - 100.0];
        }
        spec.sim.exact_free_space = exact;
        spec.sim.integrator = Method::Dopri5;
        spec.sim.rtol = 1e-13;
        spec.sim.atol = 1e-15;
        Scenario::new(spec).unwrap()
    }

    #[test]
    fn the_exact_step_matches_dopri5_at_rtol_1e_13_in_every_input_mode() {
        let (sx, sr) = (free_space(true), free_space(false));
        let v = |i: usize| Vec2::new(1.5 - i as Real, 0.5 * i as Real - 2.0);
        type Make = fn(Vec2) -> AgentInput;
        let modes: [(&str, Make); 5] = [
            ("law", |_| AgentInput::Law),
            ("replace", AgentInput::Replace),
            ("residual", AgentInput::Residual),
            ("replace_plus_zeta", AgentInput::ReplacePlusZeta),
            ("law_no_diffusion", |_| AgentInput::LawNoDiffusion),
        ];
        for (name, mk) in modes {
            // A mixed assignment too: agent 0 in the mode, the others on the law.
            for mixed in [false, true] {
                let inputs: Vec<AgentInput> =
                    (0..3).map(|i| if mixed && i > 0 { AgentInput::Law } else { mk(v(i)) }).collect();
                let (mut ix, mut ir) = (Integrator::new(&sx), Integrator::new(&sr));
                let mut yx = WorldState::initial(&sx);
                // Start with zeta and gamma away from zero, so every term acts.
                for (k, x) in yx.y[6..14].iter_mut().enumerate() {
                    *x = 0.3 * k as Real - 1.0;
                }
                let mut yr = yx.clone();
                for _ in 0..200 {
                    ix.advance(&sx, &mut yx, &inputs, &mut NoObserver).unwrap();
                    ir.advance(&sr, &mut yr, &inputs, &mut NoObserver).unwrap();
                }
                // Every step (a fixed scenario does not wait for the threshold).
                assert_eq!(ix.stats.exact_steps, 200, "{name}");
                assert_eq!(ir.stats.exact_steps, 0);
                for (k, (a, b)) in yx.y.iter().zip(&yr.y).enumerate() {
                    let tol = 1e-10 * (1.0 + b.abs());
                    assert!((a - b).abs() < tol, "{name} mixed={mixed}: y[{k}] = {a} vs dopri5 {b}");
                }
            }
        }
    }

    #[test]
    fn a_fixed_scenario_steps_exactly_at_once_and_a_family_layout_after_the_threshold() {
        let run = |family: bool| {
            let mut spec = free_space(true).spec().clone();
            spec.sim.exact_amortize = family;
            let sc = Scenario::new(spec).unwrap();
            let mut integ = Integrator::new(&sc);
            let mut st = WorldState::initial(&sc);
            let mut exact = vec![];
            for episode in 0..2 {
                if episode > 0 {
                    integ.reset();
                    st = WorldState::initial(&sc);
                }
                for _ in 0..50 {
                    integ.advance(&sc, &mut st, &[], &mut NoObserver).unwrap();
                }
                exact.push(integ.stats.exact_steps);
            }
            (exact, st.y)
        };
        let ((fixed, y_fixed), (family, y_family)) = (run(false), run(true));
        assert_eq!(fixed, vec![50, 50]);
        // The first threshold(3) - 1 = 9 certified steps of each episode by RK4, then exact.
        assert_eq!(family, vec![50 - (threshold(3) as u64 - 1); 2]);
        assert_ne!(y_fixed, y_family);
    }

    #[test]
    fn the_dense_zeta_rows_give_the_sparse_loops_bits() {
        // Arbitrary zeta rows and states, signed zeros among them, for every N the dense path
        // unrolls and the first one it does not; the same map with its dense copy dropped takes
        // the sparse loop.
        let mut next = crate::tests::draws(0x9E37_79B9_7F4A_7C15, 9, 3.0);
        for n in 1..=7 {
            let d = Dims { n };
            for _ in 0..50 {
                // Rows p (empty), zeta (all N zeta columns), gamma (empty).
                let mut phi_start = vec![0; d.zeta() + 1];
                let mut phi = vec![];
                for _ in 0..n {
                    phi.extend((0..n).map(|c| (d.zeta() + c, next())));
                    phi_start.push(phi.len());
                }
                let zeta_dense = phi.iter().map(|e| e.1).collect();
                let mut m = Map { phi_start, phi, w_rows: vec![], w: vec![], zeta_closed: true, zeta_dense };
                let y: Vec<Real> = (0..2 * d.dynamic() + 1).map(|_| next()).collect();
                let (mut dense, mut sparse) = (vec![Vec2::repeat(7.0); n], vec![Vec2::repeat(7.0); n]);
                assert!(zeta_rows(&m, n, &y, &mut dense));
                m.zeta_dense.clear();
                assert!(zeta_rows(&m, n, &y, &mut sparse));
                let bits = |z: &[Vec2]| z.iter().flat_map(|p| [p.x.to_bits(), p.y.to_bits()]).collect::<Vec<_>>();
                assert_eq!(bits(&dense), bits(&sparse), "n {n}");
                assert!(dense.iter().all(|z| *z != Vec2::repeat(7.0)), "n {n}: every row written");
            }
        }
        // The paper's connected graph under `replace`: the dense rows serve.
        let kinds = [Kind::Replace; 3];
        let m = Map::of(&van_loan(&free_space(true), &kinds, 0.01).exp(), &Pattern::of(&free_space(true), &kinds));
        assert!(m.zeta_closed && m.zeta_dense.len() == 9, "{:?}", m.zeta_dense);
    }

    #[test]
    fn the_sparse_step_map_drops_only_zeros_and_is_sparse_under_replace() {
        let sc = free_space(true);
        let d = Dims { n: 3 };
        let (dim, dy) = (d.dim(), d.dynamic());
        for kind in [Kind::Law, Kind::Replace, Kind::Residual, Kind::ReplacePlusZeta, Kind::LawNoDiffusion] {
            let kinds = [kind, Kind::Law, kind];
            let f = van_loan(&sc, &kinds, 0.01).exp();
            let m = Map::of(&f, &Pattern::of(&sc, &kinds));
            let phi = f.view((dim, dim), (dim, dim)).into_owned();
            let f12 = f.view((0, dim), (dim, dim)).into_owned();
            let w = phi.transpose() * f12;
            // Every entry of the dense map that the sparse one leaves out is zero up to rounding
            // (|e^{Ah}| entries are O(1), W's O(h)).
            for r in 0..dy {
                let kept: Vec<usize> = m.phi[m.phi_start[r]..m.phi_start[r + 1]].iter().map(|e| e.0).collect();
                for c in (0..dim).filter(|c| !kept.contains(c)) {
                    assert!(phi[(r, c)].abs() < 1e-15, "{kind:?}: phi[{r}][{c}] = {} dropped", phi[(r, c)]);
                }
            }
            let mut from = 0;
            let mut kept_w = vec![];
            for &(r, to) in &m.w_rows {
                kept_w.extend(m.w[from..to].iter().map(|e| (r, e.0)));
                from = to;
            }
            for r in 0..dim {
                for c in r..dim {
                    if !kept_w.contains(&(r, c)) {
                        let v = w[(r, c)] + w[(c, r)];
                        assert!(v.abs() < 1e-17, "{kind:?}: W[{r}][{c}] = {v} dropped");
                    }
                }
            }
        }
        // Every robot replaced: p_i(h) = p_i + h v_i (two entries per p row), and the effort is
        // h sum |v_i|^2 (W diagonal in v).
        let kinds = [Kind::Replace; 3];
        let m = Map::of(&van_loan(&sc, &kinds, 0.01).exp(), &Pattern::of(&sc, &kinds));
        for r in 0..3 {
            assert_eq!(
                m.phi_start[r + 1] - m.phi_start[r],
                2,
                "row {r}: {:?}",
                &m.phi[m.phi_start[r]..m.phi_start[r + 1]]
            );
        }
        assert_eq!(m.w.len(), 3, "{:?} in rows {:?}", m.w, m.w_rows);
        assert!(m.w_rows.iter().all(|&(r, _)| r >= d.input()));
    }

    #[test]
    fn the_tube_never_lets_a_crossing_through() {
        // Robots shot at an annulus from every direction and speed, under Replace inputs (p moves
        // on a straight line, so every method follows it exactly): the crossings with exact
        // steps on are the crossings without, at the same times.
        let base = builtin::load("paper_fig1_v0").unwrap();
        let o = base.obstacles[0];
        let mut checked = 0;
        for dir in 0..16 {
            for speed in [0.5, 3.0, 10.0, 40.0] {
                let th = dir as Real * std::f64::consts::PI / 8.0 + 0.1;
                // Aim past the centre by a miss distance from 0 (head-on) to 1.3 m (a graze:
                // R + R_safe = 1.25).
                for miss in [0.0, 0.9, 1.2, 1.249, 1.26] {
                    let mut crossings = vec![];
                    for exact in [true, false] {
                        let mut spec = base.spec().clone();
                        spec.sim.exact_free_space = exact;
                        let sc = Scenario::new(spec).unwrap();
                        let mut integ = Integrator::new(&sc);
                        let mut st = WorldState::initial(&sc);
                        let (u, n) = (Vec2::new(th.cos(), th.sin()), Vec2::new(-th.sin(), th.cos()));
                        let start = o.center - 4.0 * u + miss * n;
                        st.y[0] = start.x;
                        st.y[1] = start.y;
                        st.active.iter_mut().for_each(|a| *a = false);
                        let inputs = [AgentInput::Replace(speed * u), AgentInput::Law, AgentInput::Law];
                        let mut obs = Log::default();
                        let steps = (8.0 / speed / 0.01) as usize + 1;
                        for _ in 0..steps.min(400) {
                            integ.advance(&sc, &mut st, &inputs, &mut obs).unwrap();
                        }
                        crossings.push(obs.0);
                    }
                    let (a, b) = (&crossings[0], &crossings[1]);
                    assert_eq!(a.len(), b.len(), "dir {dir} speed {speed} miss {miss}: {a:?} vs {b:?}");
                    for (x, y) in a.iter().zip(b) {
                        assert!(x.agent == y.agent && x.obstacle == y.obstacle && x.entering == y.entering);
                        assert!((x.time - y.time).abs() < 1e-9, "dir {dir} speed {speed} miss {miss}: {x:?} vs {y:?}");
                    }
                    checked += a.len();
                }
            }
        }
        assert!(checked > 200, "{checked} crossings compared");
    }

    #[test]
    fn gains_near_the_largest_float_never_take_the_exact_step_and_do_not_panic() {
        for c_f in [1e9, 1e200, 1e308] {
            let mut spec = free_space(true).spec().clone();
            spec.gains.c_f = c_f;
            let Ok(sc) = Scenario::new(spec) else { continue };
            let mut integ = Integrator::new(&sc);
            let mut st = WorldState::initial(&sc);
            for _ in 0..20 {
                if integ.advance(&sc, &mut st, &[], &mut NoObserver).is_err() {
                    break;
                }
            }
            if c_f > 1e100 {
                assert_eq!(integ.stats.exact_steps, 0, "c_f = {c_f}");
            }
        }
    }

    /// Every accepted point: (t, p, effort); `inner` is what it answers to
    /// `wants_substep_points`.
    struct Points {
        inner: bool,
        pts: Vec<(Real, Vec<Real>, Real)>,
    }
    impl crate::integrate::Observer for Points {
        fn point(&mut self, t: Real, y: &[Real], _: &[bool]) {
            self.pts.push((t, y[..6].to_vec(), y[Layout { n: 3 }.effort()]));
        }
        fn crossing(&mut self, _: crate::integrate::Crossing) {}
        fn wants_substep_points(&self) -> bool {
            self.inner
        }
    }

    #[test]
    fn an_observer_that_wants_them_sees_the_rk4_substep_points_inside_exact_steps() {
        // paper_fig1_v0 under the law, RK4 at 8 substeps: most steps are exact, those near the
        // annuli are not. With the inner points the observer sees, inside every exact step, the
        // points of the run without exact steps (same times; states within RK4's error there,
        // 3e-7 on this run, and a point one substep off would be 1e-3 away), with the effort
        // integrated to the inner point; without them, one point per exact step.
        let base = builtin::load("paper_fig1_v0").unwrap();
        let run = |exact: bool, inner: bool| {
            let mut spec = base.spec().clone();
            spec.sim.exact_free_space = exact;
            let sc = Scenario::new(spec).unwrap();
            let mut integ = Integrator::new(&sc);
            let mut st = WorldState::initial(&sc);
            let mut obs = Points { inner, pts: vec![] };
            for _ in 0..1500 {
                integ.advance(&sc, &mut st, &[], &mut obs).unwrap();
            }
            (obs.pts, integ.stats.exact_steps, st.y)
        };
        let (reference, none, y_ref) = run(false, true);
        let (with_inner, exact_steps, y_inner) = run(true, true);
        let (without, _, y_without) = run(true, false);
        assert_eq!(none, 0);
        assert!(exact_steps > 1000, "{exact_steps} exact steps");
        // The trajectory does not depend on the observer.
        assert_eq!(y_inner, y_without);
        assert!((y_inner[0] - y_ref[0]).abs() < 1e-6);
        assert_eq!(with_inner.len(), without.len() + 7 * exact_steps as usize);
        // Every point at a substep time (the same bits in both runs) agrees with the run without.
        let at: std::collections::HashMap<u64, (&Vec<Real>, Real)> =
            reference.iter().map(|(t, p, e)| (t.to_bits(), (p, *e))).collect();
        let mut compared = 0;
        for (ta, pa, ea) in &with_inner {
            let Some((pb, eb)) = at.get(&ta.to_bits()) else { continue };
            compared += 1;
            for (a, b) in pa.iter().zip(pb.iter()) {
                assert!((a - b).abs() < 1e-6, "t = {ta}: p {a} vs {b} without exact steps");
            }
            assert!((ea - eb).abs() < 1e-6 * (1.0 + eb), "t = {ta}: effort {ea} vs {eb}");
        }
        assert!(compared >= 8 * exact_steps as usize, "{compared} points compared");
    }

    #[derive(Default)]
    struct Log(Vec<crate::integrate::Crossing>);
    impl crate::integrate::Observer for Log {
        fn point(&mut self, _: Real, _: &[Real], _: &[bool]) {}
        fn crossing(&mut self, c: crate::integrate::Crossing) {
            if c.agent == 0 {
                self.0.push(c);
            }
        }
    }
}
