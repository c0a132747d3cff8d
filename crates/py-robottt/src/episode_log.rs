//! Bindings of `robot_io::log`: the MCAP episode log (docs/episode-log.md).
//!
//! The Python side (`robottt.episode_log`) turns these flat arrays into a
//! `robottt.data.Episode`; nothing here interprets the data.
use std::path::PathBuf;
use std::sync::Mutex;

use numpy::{
    PyArray1, PyReadonlyArray1, PyReadonlyArray2, PyReadonlyArray4, PyUntypedArrayMethods,
};
use pyo3::prelude::*;
use pyo3::types::PyDict;
use robottt::robot_io::Error as IoError;

use crate::errors::{CorruptLogError, EpisodeLogError, LogInputError, log_to_py as to_py};
use robottt::robot_io::log::{
    self, EpisodeMeta, EpisodeWriter, ImageRef, Outcome, Source, StepFlags, StepRecord,
    WriterOptions,
};

/// Streaming writer of one episode log: `write_step` per control step, then `finish`.
#[pyclass(name = "EpisodeLogWriter", module = "robottt._engine")]
pub struct PyEpisodeWriter {
    // The MCAP/zstd writer is Send but not Sync; Python objects must be both.
    inner: Mutex<Option<EpisodeWriter>>,
    path: PathBuf,
}

impl PyEpisodeWriter {
    fn lock(&self) -> PyResult<std::sync::MutexGuard<'_, Option<EpisodeWriter>>> {
        self.inner
            .lock()
            .map_err(|_| EpisodeLogError::new_err("episode writer poisoned by an earlier panic"))
    }
}

#[pymethods]
impl PyEpisodeWriter {
    /// Creates the file; `meta_json` is the `robottt.episode` record as JSON.
    #[new]
    #[pyo3(signature = (path, meta_json, chunk_size=None, flush_every_steps=None))]
    fn new(
        path: PathBuf,
        meta_json: &str,
        chunk_size: Option<u64>,
        flush_every_steps: Option<u32>,
    ) -> PyResult<Self> {
        let meta: EpisodeMeta = serde_json::from_str(meta_json)
            .map_err(|e| LogInputError::new_err(format!("episode metadata JSON: {e}")))?;
        let mut options = WriterOptions::default();
        if let Some(c) = chunk_size {
            options.chunk_size = c;
        }
        if flush_every_steps.is_some() {
            options.flush_every_steps = flush_every_steps;
        }
        let inner = EpisodeWriter::create_with_options(&path, &meta, options).map_err(to_py)?;
        Ok(Self {
            inner: Mutex::new(Some(inner)),
            path,
        })
    }

    /// Appends one step. `images` is uint8 `[n_cams, H, W, 3]`; arrays are read in place.
    #[pyo3(signature = (stamp_ns, state, images, is_first, context_only, supervise, source, stage,
                        action_chunk=None, action_applied=None, latency_ns=None))]
    #[allow(clippy::too_many_arguments)]
    fn write_step(
        &mut self,
        py: Python<'_>,
        stamp_ns: u64,
        state: PyReadonlyArray1<'_, f32>,
        images: PyReadonlyArray4<'_, u8>,
        is_first: bool,
        context_only: bool,
        supervise: bool,
        source: u8,
        stage: i32,
        action_chunk: Option<PyReadonlyArray2<'_, f32>>,
        action_applied: Option<PyReadonlyArray1<'_, f32>>,
        latency_ns: Option<u64>,
    ) -> PyResult<()> {
        let mut guard = self.lock()?;
        let writer = guard.as_mut().ok_or_else(|| to_py(IoError::WriterClosed))?;
        let source = Source::from_code(u64::from(source))
            .ok_or_else(|| LogInputError::new_err(format!("unknown source code {source}")))?;
        let shape = images.shape();
        let (n_cams, h, w) = (shape[0], shape[1], shape[2]);
        if shape[3] != 3 {
            return Err(LogInputError::new_err(format!(
                "images must be [n_cams, H, W, 3], got {shape:?}"
            )));
        }
        let pixels = images
            .as_slice()
            .map_err(|_| LogInputError::new_err("images must be C-contiguous"))?;
        let frame = h * w * 3;
        let refs: Vec<ImageRef<'_>> = (0..n_cams)
            .map(|c| ImageRef {
                width: w as u32,
                height: h as u32,
                rgb: &pixels[c * frame..(c + 1) * frame],
            })
            .collect();
        let state = state
            .as_slice()
            .map_err(|_| LogInputError::new_err("state must be contiguous"))?;
        let chunk = match &action_chunk {
            Some(a) => Some(
                a.as_slice()
                    .map_err(|_| LogInputError::new_err("action_chunk must be C-contiguous"))?,
            ),
            None => None,
        };
        let applied = match &action_applied {
            Some(a) => Some(
                a.as_slice()
                    .map_err(|_| LogInputError::new_err("action_applied must be contiguous"))?,
            ),
            None => None,
        };
        let rec = StepRecord {
            stamp_ns,
            state,
            images: &refs,
            action_chunk: chunk,
            action_applied: applied,
            flags: StepFlags {
                is_first,
                context_only,
                supervise,
            },
            source,
            stage,
            latency_ns,
        };
        py.detach(|| writer.write_step(&rec)).map_err(to_py)
    }

    /// Writes the outcome and closes the file; returns the number of steps written.
    #[pyo3(signature = (success=None, stages_completed=0))]
    fn finish(&mut self, success: Option<bool>, stages_completed: u32) -> PyResult<u64> {
        let mut writer = self
            .lock()?
            .take()
            .ok_or_else(|| to_py(IoError::WriterClosed))?;
        writer
            .finish(&Outcome {
                success,
                stages_completed,
            })
            .map_err(to_py)
    }

    /// Steps written so far.
    #[getter]
    fn steps_written(&self) -> PyResult<u64> {
        Ok(self.lock()?.as_ref().map_or(0, |w| w.steps_written()))
    }

    /// The file being written.
    #[getter]
    fn path(&self) -> PathBuf {
        self.path.clone()
    }
}

/// Reads a whole episode log (a cut-off file yields every complete chunk) into a dict of
/// flat numpy arrays plus `meta_json`, `outcome` and `truncation` (None or a reason).
#[pyfunction]
fn read_episode_raw<'py>(py: Python<'py>, path: PathBuf) -> PyResult<Bound<'py, PyDict>> {
    let data = py.detach(|| log::read_episode(&path)).map_err(to_py)?;
    let d = PyDict::new(py);
    let meta_json = serde_json::to_string(&data.meta)
        .map_err(|e| CorruptLogError::new_err(format!("metadata: {e}")))?;
    d.set_item("meta_json", meta_json)?;
    match &data.outcome {
        Some(o) => {
            let od = PyDict::new(py);
            od.set_item("success", o.success)?;
            od.set_item("stages_completed", o.stages_completed)?;
            d.set_item("outcome", od)?;
        }
        None => d.set_item("outcome", py.None())?,
    }
    match &data.truncation {
        Some(t) => d.set_item("truncation", t.to_string())?,
        None => d.set_item("truncation", py.None())?,
    }
    d.set_item("len", data.len)?;
    d.set_item("stamp_ns", PyArray1::from_vec(py, data.stamp_ns))?;
    d.set_item("images", PyArray1::from_vec(py, data.images))?;
    d.set_item("state", PyArray1::from_vec(py, data.state))?;
    d.set_item("action", PyArray1::from_vec(py, data.action))?;
    d.set_item("has_action", PyArray1::from_vec(py, data.has_action))?;
    d.set_item("action_chunk", PyArray1::from_vec(py, data.action_chunk))?;
    d.set_item(
        "has_action_chunk",
        PyArray1::from_vec(py, data.has_action_chunk),
    )?;
    d.set_item("is_first", PyArray1::from_vec(py, data.is_first))?;
    d.set_item("context_only", PyArray1::from_vec(py, data.context_only))?;
    d.set_item("supervise", PyArray1::from_vec(py, data.supervise))?;
    d.set_item("source", PyArray1::from_vec(py, data.source))?;
    d.set_item("stage", PyArray1::from_vec(py, data.stage))?;
    d.set_item("latency_ns", PyArray1::from_vec(py, data.latency_ns))?;
    d.set_item("has_latency", PyArray1::from_vec(py, data.has_latency))?;
    Ok(d)
}

/// Rewrites a cut-off or damaged log whole; returns `{steps, problem, had_outcome}`.
#[pyfunction]
fn recover_episode<'py>(
    py: Python<'py>,
    input: PathBuf,
    output: PathBuf,
) -> PyResult<Bound<'py, PyDict>> {
    let report = py.detach(|| log::recover(&input, &output)).map_err(to_py)?;
    let d = PyDict::new(py);
    d.set_item("steps", report.steps)?;
    d.set_item("problem", report.problem)?;
    d.set_item("had_outcome", report.had_outcome)?;
    Ok(d)
}

/// Adds this module's classes and functions to `robottt._engine`.
pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyEpisodeWriter>()?;
    m.add_function(wrap_pyfunction!(read_episode_raw, m)?)?;
    m.add_function(wrap_pyfunction!(recover_episode, m)?)?;
    Ok(())
}
