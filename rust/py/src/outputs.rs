//! The output schema as NumPy buffers owned by an env object, and argument checks shared by
//! the env classes. The buffers come from the core's list ([`formation_core::for_each_output!`]),
//! so a new output needs no change here.

use formation_core::env::outputs::{Dim, Dims};
use formation_core::error::Error;
use formation_core::{OutputBuffers, Outputs};
use numpy::{PyArrayDyn, PyArrayMethods};
use pyo3::prelude::*;
use pyo3::types::PyDict;

use crate::errors::to_py;

fn shape(b: usize, d: Dims, dims: &[Dim]) -> Vec<usize> {
    let mut s = vec![b];
    s.extend(d.shape(dims));
    s
}

macro_rules! py_outputs {
    ($($name:ident: $ty:ident [$($dim:ident),*] $doc:literal;)*) => {
        /// One NumPy buffer per output field, with a leading batch axis.
        pub(crate) struct PyOutputs {
            $($name: Py<PyArrayDyn<$ty>>,)*
        }

        impl PyOutputs {
            pub(crate) fn new(py: Python<'_>, b: usize, d: Dims) -> Self {
                PyOutputs {
                    $($name: PyArrayDyn::<$ty>::zeros(py, shape(b, d, &[$(Dim::$dim),*]), false).unbind(),)*
                }
            }

            /// The buffers by name (views: the core overwrites them on every reset and step).
            pub(crate) fn dict<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
                let d = PyDict::new(py);
                $(d.set_item(stringify!($name), self.$name.bind(py))?;)*
                Ok(d)
            }

            /// Copies `src` (buffers of the same sizes, written off the GIL) into the NumPy buffers.
            pub(crate) fn load(&self, py: Python<'_>, src: &OutputBuffers) -> PyResult<()> {
                self.with(py, |out| {
                    $(out.$name.copy_from_slice(&src.$name);)*
                    Ok(())
                })
            }

            /// Lends the buffers to `f` as the core's [`Outputs`].
            pub(crate) fn with<R>(&self, py: Python<'_>, f: impl FnOnce(Outputs) -> PyResult<R>) -> PyResult<R> {
                $(let mut $name = self.$name.bind(py).try_readwrite()
                    .map_err(|e| pyo3::exceptions::PyRuntimeError::new_err(
                        format!("{}: the output buffer is borrowed elsewhere ({e})", stringify!($name))))?;)*
                f(Outputs { $($name: $name.as_slice_mut()?,)* })
            }
        }
    };
}

formation_core::for_each_output!(py_outputs);

/// An integer argument as u64, with a message naming it for negatives and oversize values
/// (PyO3's own conversion raises a bare OverflowError).
pub(crate) fn u64_arg(name: &str, obj: &Bound<'_, PyAny>) -> PyResult<u64> {
    let v: i128 = obj.extract().map_err(|_| {
        to_py(Error::setting(
            name,
            format!("must be an integer, got {}", obj.repr().map_or("?".into(), |r| r.to_string())),
        ))
    })?;
    u64::try_from(v).map_err(|_| to_py(Error::setting(name, format!("must be an integer in [0, 2**64), got {v}"))))
}

/// An optional seed: None, or an integer in [0, 2**64).
pub(crate) fn seed_arg(name: &str, obj: Option<&Bound<'_, PyAny>>) -> PyResult<Option<u64>> {
    match obj {
        None => Ok(None),
        Some(o) if o.is_none() => Ok(None),
        Some(o) => u64_arg(name, o).map(Some),
    }
}

/// A count argument (num_envs, num_threads) as usize, with a message naming it.
pub(crate) fn count_arg(name: &str, obj: &Bound<'_, PyAny>) -> PyResult<usize> {
    let v = u64_arg(name, obj)?;
    usize::try_from(v).map_err(|_| to_py(Error::limit(name, format!("too large: {v}"))))
}
