//! PyO3 bindings: the native module `robottt._engine`. Conversions and error mapping
//! only; every piece of logic lives in a core crate. One file per bound core module.
use pyo3::prelude::*;

mod episode_log;
mod errors;
mod policy;
mod wire;

/// The native module.
#[pymodule]
fn _engine(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    errors::register(m)?;
    policy::register(m)?;
    episode_log::register(m)?;
    wire::register(m)?;
    Ok(())
}
