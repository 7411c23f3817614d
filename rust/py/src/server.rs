//! The environment server (`formation_server`) started from Python: `serve(...)` returns a
//! `Server` with `.port` and `.stop(grace)`; the server runs on its own threads, without the GIL.

use std::sync::Mutex;
use std::time::Duration;

use formation_server::{Config, ServerHandle};
use pyo3::exceptions::{PyOSError, PyRuntimeError};
use pyo3::prelude::*;

use crate::errors::to_py;
use crate::outputs::count_arg;

/// A running dm_env_rpc server (see `formation_gym.serve`).
#[pyclass(module = "formation_gym._core", name = "Server", frozen)]
pub struct PyServer {
    handle: Mutex<Option<ServerHandle>>,
    port: u16,
    host: String,
}

/// Binds and starts serving; returns once the port is bound. `port=0` picks a free port;
/// defaults: port 50051, 2 threads.
#[pyfunction]
#[pyo3(signature = (host="127.0.0.1", port=None, threads=None, token=None, insecure=false, tls_cert=None, tls_key=None, max_connections=None, max_worlds=None, max_env_agents=None, max_message_mb=None))]
#[allow(clippy::too_many_arguments)]
pub(crate) fn serve(
    py: Python<'_>,
    host: &str,
    port: Option<&Bound<'_, PyAny>>,
    threads: Option<&Bound<'_, PyAny>>,
    token: Option<String>,
    insecure: bool,
    tls_cert: Option<Vec<u8>>,
    tls_key: Option<Vec<u8>>,
    max_connections: Option<&Bound<'_, PyAny>>,
    max_worlds: Option<&Bound<'_, PyAny>>,
    max_env_agents: Option<&Bound<'_, PyAny>>,
    max_message_mb: Option<&Bound<'_, PyAny>>,
) -> PyResult<PyServer> {
    let port = port.map_or(Ok(50051), |p| count_arg("port", p))?;
    let port = u16::try_from(port)
        .map_err(|_| to_py(formation_core::Error::setting("port", format!("must be in 0..=65535, got {port}"))))?;
    let threads = threads.map_or(Ok(2), |t| count_arg("threads", t))?;
    formation_core::env::batch::check_threads("threads", threads).map_err(to_py)?;
    let tls = match (tls_cert, tls_key) {
        (Some(cert_pem), Some(key_pem)) => Some(formation_server::Tls { cert_pem, key_pem }),
        (None, None) => None,
        _ => return Err(to_py(formation_core::Error::setting("tls_cert", "needs tls_key, and tls_key tls_cert"))),
    };
    let mut config = Config { host: host.to_string(), port, token, insecure, tls, threads, ..Config::default() };
    // A limit of 0 would refuse everything: each is a count >= 1, named when it is not.
    let limit = |name: &str, v: Option<&Bound<'_, PyAny>>, default: usize| -> PyResult<usize> {
        let Some(v) = v else { return Ok(default) };
        match count_arg(name, v)? {
            0 => Err(to_py(formation_core::Error::setting(name, "must be >= 1, got 0"))),
            n => Ok(n),
        }
    };
    let l = &mut config.limits;
    l.max_connections = limit("max_connections", max_connections, l.max_connections)?;
    l.max_worlds = limit("max_worlds", max_worlds, l.max_worlds)?;
    l.world.max_env_agents = limit("max_env_agents", max_env_agents, l.world.max_env_agents)?;
    let mb = limit("max_message_mb", max_message_mb, config.max_message_bytes >> 20)?;
    let bytes = mb
        .checked_mul(1 << 20)
        .filter(|&b| b <= u32::MAX as usize)
        .ok_or_else(|| to_py(formation_core::Error::setting("max_message_mb", format!("must be <= 4095, got {mb}"))))?;
    config.max_message_bytes = bytes;
    config.limits.world.max_response_bytes = bytes;
    let handle = py.detach(|| formation_server::serve(config)).map_err(PyOSError::new_err)?;
    Ok(PyServer { port: handle.port(), host: host.to_string(), handle: Mutex::new(Some(handle)) })
}

#[pymethods]
impl PyServer {
    /// The bound port.
    #[getter]
    fn port(&self) -> u16 {
        self.port
    }
    /// The address clients connect to (host and port).
    #[getter]
    fn address(&self) -> String {
        format!("{}:{}", self.host, self.port)
    }
    /// Worlds held (0 after stop).
    #[getter]
    fn worlds(&self) -> usize {
        self.handle.lock().map_or(0, |h| h.as_ref().map_or(0, |h| h.worlds()))
    }
    /// Open connections (0 after stop).
    #[getter]
    fn connections(&self) -> usize {
        self.handle.lock().map_or(0, |h| h.as_ref().map_or(0, |h| h.connections()))
    }
    /// Whether it is serving.
    #[getter]
    fn running(&self) -> bool {
        self.handle.lock().is_ok_and(|h| h.is_some())
    }
    /// Stops: in-flight replies are delivered, streams end with UNAVAILABLE, and after `grace`
    /// seconds the rest is cut; returns once the port is free. A second call does nothing.
    #[pyo3(signature = (grace=2.0))]
    fn stop(&self, py: Python<'_>, grace: f64) -> PyResult<()> {
        if !(grace.is_finite() && grace >= 0.0) {
            return Err(to_py(formation_core::Error::setting("grace", format!("must be >= 0 seconds, got {grace}"))));
        }
        let handle = self.handle.lock().map_err(|_| PyRuntimeError::new_err("the server's lock is poisoned"))?.take();
        if let Some(h) = handle {
            py.detach(|| h.stop(Duration::from_secs_f64(grace.min(3600.0))));
        }
        Ok(())
    }
    fn __repr__(&self) -> String {
        format!("Server(address={:?}, running={})", self.address(), self.running())
    }
}

impl Drop for PyServer {
    fn drop(&mut self) {
        // A server whose handle is garbage-collected stops, instead of leaking its port.
        if let Ok(mut h) = self.handle.lock() {
            if let Some(h) = h.take() {
                h.stop(Duration::from_secs(1));
            }
        }
    }
}
