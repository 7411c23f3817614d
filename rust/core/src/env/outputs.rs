//! The one output schema of the env: every array a step or reset writes, described once.
//!
//! [`for_each_output!`] lists the fields (name, element type, per-env shape, meaning). From that
//! list come the owned buffers ([`OutputBuffers`]), the borrowed ones a step writes into
//! ([`Outputs`]), their size checks, their split into per-env parts, the table [`FIELDS`] that
//! the spec, the binding, the Python faces and the server read, and the binding's NumPy
//! buffers. A single env is a batch of one: it writes into an [`Outputs`] of one env.
//!
//! Adding an output is one line in [`for_each_output!`] plus the line of `Env` that writes it
//! (in `env/mod.rs`), and its test.

use crate::error::{Error, Result};

/// Calls `$cb! { name: type [dims] "doc", ... }` with the list of output fields. Dims are
/// [`Dim`] names: `K` controlled agents, `N` robots, `Obs` observation length, `State` state
/// length, `Terms` reward terms, `Two` the plane. Every field has a leading batch axis B.
#[macro_export]
macro_rules! for_each_output {
    ($cb:ident) => {
        $cb! {
            obs: f32 [K, Obs] "observation of each controlled agent, clipped to +-OBS_BOUND";
            reward: f64 [K] "reward of each agent: the sum of its reward terms";
            reward_terms: f64 [K, Terms] "weighted reward terms of each agent, in Term order";
            cost: f64 [K] "safety cost: 1 when the agent's clearance fell below cost_margin during the step";
            clearance: f64 [K] "minimum distance to any obstacle boundary during the step, m (1e9 without obstacles)";
            reference_action: f64 [K, Two] "the paper's u_i (eq. (2)) at the current state, in action units";
            cbf_feasible: bool [K] "whether the CBF-QP was feasible for the agent at the last step (true without cbf)";
            shield_correction: f64 [K] "|u applied - u requested| over u_max: how much the shield changed the action";
            terminated: bool [] "the episode ended by collision or success";
            truncated: bool [] "the episode ended by max_cycles";
            success: bool [] "formation error and centroid distance below success_tol now";
            safe_success: bool [] "success now, and over the episode every clearance >= metrics.safe_clearance_ratio x r_safe and the formation error <= metrics.safe_formation_ratio x the shortest formation edge";
            collision: bool [] "some robot was inside an obstacle during the step";
            state: f32 [State] "global state: p (2N), zeta (2N), gamma (2), goal (2), obstacles (3m)";
            positions: f64 [N, Two] "positions of all robots, m";
            episode_return: f64 [K] "on the step that ends an episode: each agent's return; else 0";
            episode_length: u32 [] "on the step that ends an episode: its length in steps; else 0";
            episode_formation_error: f64 [] "on the step that ends an episode: the final formation error, m; else 0";
            episode_centroid_error: f64 [] "on the step that ends an episode: the final centroid distance to the goal, m; else 0";
            episode_min_clearance: f64 [] "on the step that ends an episode: its minimum clearance, m (1e9 without obstacles); else 0";
            episode_formation_error_peak: f64 [] "on the step that ends an episode: its peak formation error, m; else 0";
        }
    };
}

/// Most output bytes one env may need (its observations dominate: k x obs_dim floats).
pub const MAX_ENV_OUTPUT_BYTES: usize = 1 << 28;
/// Most output bytes a batch may need: 8 GiB (a larger request is more likely a mistyped size
/// than a plan, and would exhaust a typical workstation's memory).
pub const MAX_BATCH_OUTPUT_BYTES: usize = 1 << 33;

/// Clearance reported when the scenario has no obstacle (a finite sentinel, not infinity).
pub const CLEARANCE_NONE: f64 = 1e9;

/// One axis of an output's per-env shape.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Dim {
    /// Controlled agents.
    K,
    /// All robots.
    N,
    /// Observation length.
    Obs,
    /// State length.
    State,
    /// Reward terms.
    Terms,
    /// 2: the plane.
    Two,
}

/// The sizes the dims stand for, in one env.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Dims {
    pub k: usize,
    pub n: usize,
    pub obs: usize,
    pub state: usize,
    pub terms: usize,
}

impl Dims {
    /// The size of one axis.
    pub fn of(&self, d: Dim) -> usize {
        match d {
            Dim::K => self.k,
            Dim::N => self.n,
            Dim::Obs => self.obs,
            Dim::State => self.state,
            Dim::Terms => self.terms,
            Dim::Two => 2,
        }
    }
    /// The per-env shape of a field.
    pub fn shape(&self, dims: &[Dim]) -> Vec<usize> {
        dims.iter().map(|&d| self.of(d)).collect()
    }
    /// Elements per env of a field.
    pub fn len(&self, dims: &[Dim]) -> usize {
        dims.iter().map(|&d| self.of(d)).product()
    }
    /// Bytes of every output of one env (saturating: for size checks before allocating).
    pub fn bytes(&self) -> usize {
        FIELDS.iter().fold(0usize, |acc, f| {
            let n = f.dims.iter().fold(1usize, |a, &d| a.saturating_mul(self.of(d)));
            acc.saturating_add(n.saturating_mul(f.dtype.size()))
        })
    }
}

/// Element type of an output.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DType {
    F32,
    F64,
    Bool,
    U32,
}

impl DType {
    /// Bytes of one element.
    pub fn size(self) -> usize {
        match self {
            DType::F32 | DType::U32 => 4,
            DType::F64 => 8,
            DType::Bool => 1,
        }
    }
    /// NumPy's name of the type.
    pub fn name(self) -> &'static str {
        match self {
            DType::F32 => "float32",
            DType::F64 => "float64",
            DType::Bool => "bool",
            DType::U32 => "uint32",
        }
    }
}

/// Maps an element type to its [`DType`].
pub trait Element: Copy + Default + Send + Sync {
    const DTYPE: DType;
}
impl Element for f32 {
    const DTYPE: DType = DType::F32;
}
impl Element for f64 {
    const DTYPE: DType = DType::F64;
}
impl Element for bool {
    const DTYPE: DType = DType::Bool;
}
impl Element for u32 {
    const DTYPE: DType = DType::U32;
}

/// One output field.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Field {
    pub name: &'static str,
    pub dtype: DType,
    /// Per-env shape (the batch axis B comes first).
    pub dims: &'static [Dim],
    pub doc: &'static str,
}

macro_rules! define {
    ($($name:ident: $ty:ident [$($dim:ident),*] $doc:literal;)*) => {
        /// Every output field, in schema order.
        pub const FIELDS: &[Field] = &[
            $(Field { name: stringify!($name), dtype: <$ty as Element>::DTYPE, dims: &[$(Dim::$dim),*], doc: $doc },)*
        ];

        /// Owned output buffers of B envs (row-major, B first), for Rust callers; the Python
        /// binding owns NumPy arrays instead.
        #[derive(Clone, Debug, Default, PartialEq)]
        pub struct OutputBuffers {
            $(#[doc = $doc] pub $name: Vec<$ty>,)*
        }

        impl OutputBuffers {
            /// Zeroed buffers for `b` envs of the given sizes.
            pub fn new(b: usize, d: Dims) -> Self {
                OutputBuffers { $($name: vec![<$ty>::default(); b * d.len(&[$(Dim::$dim),*])],)* }
            }
            /// The buffers lent as [`Outputs`].
            pub fn outputs(&mut self) -> Outputs<'_> {
                Outputs { $($name: &mut self.$name,)* }
            }
        }

        /// One env's length of every output field, for sizes `d`.
        #[derive(Clone, Copy, Debug)]
        pub struct EnvSizes {
            $(pub $name: usize,)*
        }

        impl EnvSizes {
            pub fn of(d: Dims) -> Self {
                EnvSizes { $($name: d.len(&[$(Dim::$dim),*]),)* }
            }
        }

        /// Caller-owned output buffers of one step of B envs (row-major, B first); for one env
        /// a step writes into an `Outputs` of B = 1.
        #[derive(Debug)]
        pub struct Outputs<'a> {
            $(#[doc = $doc] pub $name: &'a mut [$ty],)*
        }

        impl<'a> Outputs<'a> {
            /// Checks that every buffer holds `b` envs of sizes `d`; the error names the field.
            pub fn check(&self, b: usize, d: Dims) -> Result<()> {
                $(
                    let want = b * d.len(&[$(Dim::$dim),*]);
                    if self.$name.len() != want {
                        return Err(Error::setting(
                            concat!("outputs.", stringify!($name)),
                            format!("expected {want} values for {b} envs, got {}", self.$name.len()),
                        ));
                    }
                )*
                Ok(())
            }

            /// Splits after the first `envs` envs (sizes `d`).
            pub fn split_at(self, envs: usize, d: Dims) -> (Outputs<'a>, Outputs<'a>) {
                $(let $name = self.$name.split_at_mut(envs * d.len(&[$(Dim::$dim),*]));)*
                (Outputs { $($name: $name.0,)* }, Outputs { $($name: $name.1,)* })
            }

            /// Env j's part (sizes `s`): the batch's per-env loop, one view per env, not a
            /// split of what is left at each env.
            #[inline]
            pub fn env(&mut self, j: usize, s: &EnvSizes) -> Outputs<'_> {
                Outputs { $($name: &mut self.$name[j * s.$name..(j + 1) * s.$name],)* }
            }

            /// A shorter-lived view of the same buffers.
            pub fn reborrow(&mut self) -> Outputs<'_> {
                Outputs { $($name: &mut *self.$name,)* }
            }
        }
    };
}

for_each_output!(define);

/// Field `name` of the schema.
pub fn field(name: &str) -> Option<&'static Field> {
    FIELDS.iter().find(|f| f.name == name)
}

#[cfg(test)]
mod tests {
    use super::*;

    const D: Dims = Dims { k: 3, n: 4, obs: 24, state: 20, terms: 5 };

    #[test]
    fn buffers_have_the_schema_sizes_and_split_per_env() {
        let mut b = OutputBuffers::new(5, D);
        assert_eq!(b.obs.len(), 5 * 3 * 24);
        assert_eq!(b.positions.len(), 5 * 4 * 2);
        assert_eq!(b.terminated.len(), 5);
        let out = b.outputs();
        out.check(5, D).unwrap();
        let (head, mut tail) = out.split_at(2, D);
        head.check(2, D).unwrap();
        tail.check(3, D).unwrap();
        assert!(tail.check(2, D).unwrap_err().to_string().starts_with("outputs.obs: expected 144 values"));
        let s = EnvSizes::of(D);
        for j in 0..3 {
            let one = tail.env(j, &s);
            one.check(1, D).unwrap();
            one.obs[0] = j as f32 + 1.0;
            one.terminated[0] = j == 1;
        }
        assert_eq!([tail.obs[0], tail.obs[3 * 24], tail.obs[2 * 3 * 24]], [1.0, 2.0, 3.0]);
        assert_eq!(&tail.terminated[..], &[false, true, false]);
    }

    #[test]
    fn field_names_are_unique_and_documented() {
        for (i, f) in FIELDS.iter().enumerate() {
            assert!(!f.doc.is_empty(), "{} has no doc", f.name);
            assert!(FIELDS[..i].iter().all(|g| g.name != f.name), "{} twice", f.name);
        }
        assert_eq!(field("obs").unwrap().dtype, DType::F32);
        assert_eq!(field("episode_length").unwrap().dtype, DType::U32);
    }
}
