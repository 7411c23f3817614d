//! Thin PyO3 binding of formation-core: `formation_gym._core`. No dynamics here; one file per
//! part of the core.

mod batch;
mod bench;
mod env;
mod errors;
mod outputs;
mod remote;
mod scenario;
mod server;
mod shared;
mod sim;

use pyo3::prelude::*;

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<scenario::PyScenario>()?;
    m.add_class::<sim::PySimulator>()?;
    m.add_class::<env::PyEnv>()?;
    m.add_class::<batch::PyBatchEnv>()?;
    m.add_class::<scenario::PyFamily>()?;
    m.add_class::<bench::PyBenchRun>()?;
    m.add_function(wrap_pyfunction!(scenario::family_names, m)?)?;
    m.add_function(wrap_pyfunction!(scenario::controller_names, m)?)?;
    m.add_function(wrap_pyfunction!(scenario::is_family, m)?)?;
    m.add_function(wrap_pyfunction!(scenario::builtin_names, m)?)?;
    m.add_function(wrap_pyfunction!(scenario::builtin_text, m)?)?;
    m.add_class::<server::PyServer>()?;
    m.add_class::<remote::PyRemoteCore>()?;
    m.add_function(wrap_pyfunction!(server::serve, m)?)?;
    errors::register(m)?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    // "pgo" from dev/build_pgo, so that a benchmark can say which build it measured.
    m.add("__build__", option_env!("FORMATION_GYM_BUILD").unwrap_or("release"))?;
    Ok(())
}
