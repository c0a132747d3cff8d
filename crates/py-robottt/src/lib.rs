//! PyO3 bindings: the native module `robottt._engine`. Conversions only.
use pyo3::prelude::*;

/// The native module.
#[pymodule]
fn _engine(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
