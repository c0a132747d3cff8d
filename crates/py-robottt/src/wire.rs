//! Bindings of `robot_io::payload`: the wire format's constants, reason names and struct
//! layouts (docs/wire-format.md), so that `robottt.client` reads them from the Rust side
//! instead of repeating them.
use std::mem::{align_of, offset_of, size_of};

use pyo3::prelude::*;
use pyo3::types::PyDict;
use robottt::robot_io::payload::{
    self as p, ActionHeader, ControlRequest, ControlResponse, ObservationHeader, Reason,
};

macro_rules! layout {
    ($py:expr, $ty:ty, [$($field:ident),* $(,)?]) => {{
        let d = PyDict::new($py);
        d.set_item("size", size_of::<$ty>())?;
        d.set_item("align", align_of::<$ty>())?;
        let fields = PyDict::new($py);
        $(fields.set_item(stringify!($field), offset_of!($ty, $field))?;)*
        d.set_item("offsets", fields)?;
        d
    }};
}

/// `{"constants": {...}, "reasons": {code: name}, "commands": {...}, "layouts": {...}}`.
#[pyfunction]
fn wire_format(py: Python<'_>) -> PyResult<Bound<'_, PyDict>> {
    let c = PyDict::new(py);
    c.set_item("STATE_CAPACITY", p::STATE_CAPACITY)?;
    c.set_item("TEXT_CAPACITY", p::TEXT_CAPACITY)?;
    c.set_item("MAX_CAMERAS", p::MAX_CAMERAS)?;
    c.set_item("MAX_IMAGE_SIDE", p::MAX_IMAGE_SIDE)?;
    c.set_item("MAX_HORIZON", p::MAX_HORIZON)?;
    c.set_item("MAX_ACTION_DIM", p::MAX_ACTION_DIM)?;
    c.set_item("FLAG_IS_FIRST", p::FLAG_IS_FIRST)?;
    c.set_item("FLAG_CONTEXT_ONLY", p::FLAG_CONTEXT_ONLY)?;
    c.set_item("CONTROL_FLAG_SEED", p::CONTROL_FLAG_SEED)?;
    c.set_item("STATUS_OK", p::STATUS_OK)?;
    c.set_item("STATUS_HOLD", p::STATUS_HOLD)?;
    let reasons = PyDict::new(py);
    for r in Reason::ALL {
        reasons.set_item(r.code(), r.name())?;
    }
    let commands = PyDict::new(py);
    for cmd in [
        p::Command::Reset,
        p::Command::LoadContext,
        p::Command::Snapshot,
        p::Command::Restore,
        p::Command::Stats,
    ] {
        commands.set_item(format!("{cmd:?}"), cmd as u32)?;
    }
    let layouts = PyDict::new(py);
    layouts.set_item(
        "ObservationHeader",
        layout!(
            py,
            ObservationHeader,
            [
                seq, stamp_ns, episode_id, flags, state_dim, state, n_cams, height, width, reserved
            ]
        ),
    )?;
    layouts.set_item(
        "ActionHeader",
        layout!(
            py,
            ActionHeader,
            [
                seq,
                observation_seq,
                latency_ns,
                status,
                reason,
                horizon,
                action_dim
            ]
        ),
    )?;
    layouts.set_item(
        "ControlRequest",
        layout!(
            py,
            ControlRequest,
            [command, path_len, path, flags, reserved, seed]
        ),
    )?;
    layouts.set_item(
        "ControlResponse",
        layout!(
            py,
            ControlResponse,
            [
                command,
                status,
                context_len,
                steps,
                holds,
                last_latency_ns,
                max_latency_ns,
                message_len,
                reserved,
                message
            ]
        ),
    )?;
    let d = PyDict::new(py);
    d.set_item("constants", c)?;
    d.set_item("reasons", reasons)?;
    d.set_item("commands", commands)?;
    d.set_item("layouts", layouts)?;
    Ok(d)
}

/// Adds `wire_format` to `robottt._engine`.
pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(wire_format, m)?)?;
    Ok(())
}
