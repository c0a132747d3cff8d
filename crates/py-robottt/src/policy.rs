//! Bindings of the policy API: `robottt._engine.Policy` wraps `robottt::Policy`.
//! numpy inputs are read in place (`PyReadonlyArray`, no copy when C-contiguous) and the
//! GIL is released during a step.
use std::path::PathBuf;

use numpy::prelude::*;
use numpy::{PyArray1, PyArrayDyn, PyReadonlyArrayDyn, PyUntypedArray};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyDict, PyList};
use robottt::{Frame, Observation, StateData, TensorRef};

use crate::errors::{observation, to_py};

/// A loaded RoboTTT policy (Rust engine).
#[pyclass(name = "Policy", module = "robottt._engine")]
pub struct PyPolicy {
    inner: robottt::Policy,
}

/// A numpy array borrowed for the duration of a call, plus a contiguous copy when the
/// caller's array is not C-contiguous.
struct Borrowed<'py, T: numpy::Element> {
    array: PyReadonlyArrayDyn<'py, T>,
    copy: Option<Vec<T>>,
}

impl<T: numpy::Element + Copy> Borrowed<'_, T> {
    fn view(&self) -> TensorRef<'_, T> {
        let shape = self.array.shape();
        match (&self.copy, self.array.as_slice()) {
            (Some(c), _) => TensorRef::new(c, shape),
            (None, Ok(s)) => TensorRef::new(s, shape),
            (None, Err(_)) => TensorRef::new(&[], shape),
        }
    }
}

fn describe(obj: &Bound<'_, PyAny>) -> String {
    match obj.cast::<PyUntypedArray>() {
        Ok(a) => format!("{} {:?}", a.dtype(), a.shape()),
        Err(_) => obj
            .get_type()
            .name()
            .map(|n| n.to_string())
            .unwrap_or_else(|_| "an object".into()),
    }
}

fn borrow<'py, T: numpy::Element + Copy>(
    obj: &Bound<'py, PyAny>,
    field: &str,
    dtype: &str,
    convert: bool,
) -> PyResult<Borrowed<'py, T>> {
    let array = match obj.extract::<PyReadonlyArrayDyn<'py, T>>() {
        Ok(a) => a,
        Err(_) if convert => {
            // Lists, float64 arrays, ...: numpy converts (as the PyTorch policy does).
            let np = obj.py().import("numpy")?;
            let conv = np
                .call_method1("asarray", (obj, dtype))
                .map_err(|_| observation(field, dtype, describe(obj)))?;
            conv.extract::<PyReadonlyArrayDyn<'py, T>>()
                .map_err(|_| observation(field, dtype, describe(obj)))?
        }
        Err(_) => {
            return Err(observation(
                field,
                &format!("a {dtype} numpy array"),
                describe(obj),
            ));
        }
    };
    let copy = match array.as_slice() {
        Ok(_) => None,
        Err(_) => Some(array.as_array().iter().copied().collect()),
    };
    Ok(Borrowed { array, copy })
}

fn required<'py>(obs: &Bound<'py, PyDict>, key: &str) -> PyResult<Bound<'py, PyAny>> {
    obs.get_item(key)?
        .ok_or_else(|| observation(key, "a value (missing from the obs dict)", "nothing".into()))
}

fn instruction(obs: &Bound<'_, PyDict>) -> PyResult<String> {
    let v = required(obs, "instruction")?;
    v.extract::<String>()
        .map_err(|_| observation("instruction", "a str", describe(&v)))
}

fn is_first(obs: &Bound<'_, PyDict>) -> PyResult<bool> {
    match obs.get_item("is_first")? {
        None => Ok(false),
        Some(v) => v.is_truthy(),
    }
}

/// One episode's temporal state for `Policy.step_batch` (made by `Policy.new_episode`).
#[pyclass(name = "Episode", module = "robottt._engine")]
pub struct PyEpisode {
    /// `None` only while a batch step holds it.
    inner: Option<robottt::Episode>,
}

#[pymethods]
impl PyEpisode {
    /// Steps since the episode's last reset.
    #[getter]
    fn context_len(&self) -> u64 {
        self.inner.as_ref().map_or(0, robottt::Episode::context_len)
    }

    /// Reseeds the episode's noise generator (used when an observation has no "noise").
    fn set_seed(&mut self, seed: u64) {
        if let Some(e) = self.inner.as_mut() {
            e.set_seed(seed);
        }
    }

    fn __repr__(&self) -> String {
        format!("Episode(context_len={})", self.context_len())
    }
}

/// One observation dict's arrays, borrowed for a call.
struct ObsArrays<'py> {
    images: Borrowed<'py, u8>,
    state: Borrowed<'py, f32>,
    noise: Option<Borrowed<'py, f32>>,
    instruction: String,
    first: bool,
}

impl<'py> ObsArrays<'py> {
    fn read(obs: &Bound<'py, PyDict>) -> PyResult<Self> {
        Ok(Self {
            images: borrow::<u8>(&required(obs, "images")?, "images", "uint8", false)?,
            state: borrow::<f32>(&required(obs, "state")?, "state", "float32", true)?,
            noise: match obs.get_item("noise")? {
                Some(n) if !n.is_none() => Some(borrow::<f32>(&n, "noise", "float32", true)?),
                _ => None,
            },
            instruction: instruction(obs)?,
            first: is_first(obs)?,
        })
    }

    fn view(&self) -> Observation<'_> {
        Observation {
            images: self.images.view(),
            state: self.state.view(),
            instruction: &self.instruction,
            is_first: self.first,
            noise: self.noise.as_ref().map(|n| n.view()),
        }
    }
}

#[pymethods]
impl PyPolicy {
    /// Loads a `model.safetensors` checkpoint; raises `CheckpointError` listing every
    /// problem (format version, metadata, tensor names, dtypes, shapes, NaN/Inf).
    #[staticmethod]
    fn load(py: Python<'_>, path: PathBuf) -> PyResult<Self> {
        let inner = py.detach(|| robottt::Policy::load(&path)).map_err(to_py)?;
        Ok(Self { inner })
    }

    /// Forgets the episode (fast weights back to W0, empty history).
    fn reset(&mut self) -> PyResult<()> {
        self.inner.reset().map_err(to_py)
    }

    /// Reseeds the noise generator used when `obs` has no "noise".
    fn set_seed(&mut self, seed: u64) {
        self.inner.set_seed(seed);
    }

    /// One control step. `obs`: "images" uint8 [n_cams, H, W, 3], "state" float32 [S]
    /// (physical units), "instruction" str, optional "is_first" bool and "noise" float32
    /// [H, A]. Returns the action chunk float32 [H, A] in physical units.
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        obs: &Bound<'py, PyDict>,
    ) -> PyResult<Bound<'py, PyArrayDyn<f32>>> {
        let arrays = ObsArrays::read(obs)?;
        let o = arrays.view();
        let inner = &mut self.inner;
        let chunk = py.detach(|| inner.step(&o)).map_err(to_py)?;
        PyArray1::from_vec(py, chunk.values).reshape(vec![chunk.horizon, chunk.action_dim])
    }

    /// A new episode for `step_batch` (fast weights at W0, step 0), its noise generator
    /// seeded with `seed`.
    #[pyo3(signature = (seed = 0))]
    fn new_episode(&self, seed: u64) -> PyEpisode {
        PyEpisode {
            inner: Some(self.inner.new_episode(seed)),
        }
    }

    /// Forgets an episode of `step_batch` (as `reset` the policy's own).
    fn reset_episode(&mut self, episode: &mut PyEpisode) -> PyResult<()> {
        match episode.inner.as_mut() {
            Some(e) => self.inner.reset_episode(e).map_err(to_py),
            None => Err(PyValueError::new_err(
                "this episode is in use by a batch step",
            )),
        }
    }

    /// One control step of several independent episodes at once (several robots, or
    /// evaluation episodes): `observations[b]` (a dict as for `step`) steps `episodes[b]`.
    /// Returns the chunks float32 [B, H, A], each what `step` would give that episode
    /// alone; the head's products run once for the whole batch. Raises ObservationError
    /// naming the observation at fault, and then no episode advances.
    fn step_batch<'py>(
        &mut self,
        py: Python<'py>,
        episodes: &Bound<'py, PyList>,
        observations: &Bound<'py, PyList>,
    ) -> PyResult<Bound<'py, PyArrayDyn<f32>>> {
        let b = episodes.len();
        if observations.len() != b || b == 0 {
            return Err(PyValueError::new_err(format!(
                "step_batch needs one observation per episode and at least one: got {b} episodes and {} observations",
                observations.len()
            )));
        }
        let arrays = observations
            .iter()
            .map(|o| {
                let d = o
                    .cast::<PyDict>()
                    .map_err(|_| observation("observations", "a list of dicts", describe(&o)))?;
                ObsArrays::read(d)
            })
            .collect::<PyResult<Vec<_>>>()?;
        let mut refs = Vec::with_capacity(b);
        for (i, item) in episodes.iter().enumerate() {
            let ep = item.cast::<PyEpisode>().map_err(|_| {
                PyValueError::new_err(format!(
                    "episodes[{i}] is {}, not an Episode (Policy.new_episode)",
                    describe(&item)
                ))
            })?;
            let r = ep.try_borrow_mut().map_err(|_| {
                PyValueError::new_err(format!("episodes[{i}] appears twice in the batch"))
            })?;
            refs.push(r);
        }
        let mut eps: Vec<robottt::Episode> = Vec::with_capacity(b);
        for r in &mut refs {
            match r.inner.take() {
                Some(e) => eps.push(e),
                None => {
                    for (r, e) in refs.iter_mut().zip(eps.drain(..)) {
                        r.inner = Some(e);
                    }
                    return Err(PyValueError::new_err(
                        "an episode is in use by another batch step",
                    ));
                }
            }
        }
        let c = self.inner.config();
        let (h, a) = (c.horizon, c.action_dim);
        let mut out = vec![0.0f32; b * h * a];
        let obs: Vec<Observation<'_>> = arrays.iter().map(ObsArrays::view).collect();
        let inner = &mut self.inner;
        let r = py.detach(|| inner.step_batch(&mut eps, &obs, &mut out));
        for (r, e) in refs.iter_mut().zip(eps) {
            r.inner = Some(e);
        }
        r.map_err(to_py)?;
        PyArray1::from_vec(py, out).reshape(vec![b, h, a])
    }

    /// A context-only step (e.g. a human-video frame): "images", "instruction", optional
    /// "is_first"; the temporal state advances, no action. With `episode`, that episode of
    /// `step_batch` takes the step instead of the policy's own.
    #[pyo3(signature = (obs, episode = None))]
    fn observe_context(
        &mut self,
        py: Python<'_>,
        obs: &Bound<'_, PyDict>,
        episode: Option<&mut PyEpisode>,
    ) -> PyResult<()> {
        let images = borrow::<u8>(&required(obs, "images")?, "images", "uint8", false)?;
        let instruction = instruction(obs)?;
        let f = Frame {
            images: images.view(),
            instruction: &instruction,
            is_first: is_first(obs)?,
        };
        let inner = &mut self.inner;
        match episode {
            None => py.detach(|| inner.observe_context(&f)).map_err(to_py),
            Some(ep) => match ep.inner.as_mut() {
                Some(e) => py
                    .detach(|| inner.observe_context_episode(e, &f))
                    .map_err(to_py),
                None => Err(PyValueError::new_err(
                    "this episode is in use by a batch step",
                )),
            },
        }
    }

    /// λ of the state decay after every step, `W ← W0 + (1 − λ)(W − W0)` for the TTT
    /// mixers (docs/model.md "State decay"); 0 (the default) is the trained recipe. Raises
    /// ValueError outside [0, 1).
    #[getter]
    fn get_state_decay(&self) -> f32 {
        self.inner.state_decay()
    }

    #[setter]
    fn set_state_decay(&mut self, lambda: f32) -> PyResult<()> {
        self.inner.set_state_decay(lambda).map_err(to_py)
    }

    /// Threads a step's large products may use (process-wide; 1, the default, is the
    /// calling thread only; the chunks are the same bit for bit). Raises ValueError
    /// outside 1 to 1024.
    #[getter]
    fn get_threads(&self) -> usize {
        self.inner.threads()
    }

    #[setter]
    fn set_threads(&mut self, n: usize) -> PyResult<()> {
        self.inner.set_threads(n).map_err(to_py)
    }

    /// A snapshot of the temporal state (fast weights, step counter, image history).
    fn state<'py>(&self, py: Python<'py>) -> Bound<'py, PyBytes> {
        PyBytes::new(py, &self.inner.state())
    }

    /// Restores a `state()` snapshot; raises `StateError` for one of another shape.
    fn restore(&mut self, snapshot: &[u8]) -> PyResult<()> {
        self.inner.restore(snapshot).map_err(to_py)
    }

    /// The temporal state as {name: ndarray}, named as python's
    /// `PolicyState.to_flat_dict()` (docs/model.md "Temporal state").
    fn state_tensors<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let d = PyDict::new(py);
        for t in self.inner.state_tensors() {
            match t.data {
                StateData::F32(v) => {
                    d.set_item(&t.name, PyArray1::from_vec(py, v).reshape(t.shape)?)?
                }
                StateData::U8(v) => {
                    d.set_item(&t.name, PyArray1::from_vec(py, v).reshape(t.shape)?)?
                }
            }
        }
        Ok(d)
    }

    /// Steps since the last reset.
    #[getter]
    fn context_len(&self) -> u64 {
        self.inner.context_len()
    }

    /// The architecture as a dict (the checkpoint's `robottt.config`).
    #[getter]
    fn config<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let s = serde_json::to_string(self.inner.config())
            .map_err(|e| crate::errors::EngineError::new_err(e.to_string()))?;
        py.import("json")?.call_method1("loads", (s,))
    }

    /// The normalization statistics as a dict.
    #[getter]
    fn normalization<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let s = serde_json::to_string(&self.inner.metadata().normalization)
            .map_err(|e| crate::errors::EngineError::new_err(e.to_string()))?;
        py.import("json")?.call_method1("loads", (s,))
    }

    /// Camera names, in image order.
    #[getter]
    fn camera_names(&self) -> Vec<String> {
        self.inner.metadata().camera_names.clone()
    }

    /// The instruction recorded in the checkpoint, if any.
    #[getter]
    fn instruction(&self) -> Option<String> {
        self.inner.metadata().instruction.clone()
    }

    fn __repr__(&self) -> String {
        let c = self.inner.config();
        format!(
            "Policy(name={:?}, mixer={}, d_model={}, dit_blocks={}, horizon={}, context_len={})",
            c.name,
            c.mixer,
            c.d_model,
            c.dit_blocks,
            c.horizon,
            self.inner.context_len()
        )
    }
}

/// Adds this module's classes and functions to `robottt._engine`.
pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyPolicy>()?;
    m.add_class::<PyEpisode>()?;
    Ok(())
}
