//! The `imitdiff` Python module: a policy directory loaded onto the runtime, acting on numpy observations.
//!
//! ```python
//! import imitdiff
//! policy = imitdiff.Policy.load("weights/demo")            # backend="auto" | "cpu" | "gpu" | "gpu:NAME"
//! chunk = policy.act(images={"front": front, "wrist": wrist},  # uint8 H x W x 3, any size
//!                    masks={"front": [obj_mask], "wrist": []},  # per-object H x W masks, or an H x W x 3 image
//!                    state=state)                                # float vector of state_dim
//! chunk.shape == (chunk_len, action_dim); rows policy.execute[0]:policy.execute[1] are the ones to execute
//! ```
//! Every runtime error is raised as `imitdiff.ImitDiffError` with the runtime's message. Every call waits for the
//! policy with the GIL released; `act` runs on a worker thread and checks for signals every 50 ms, so Ctrl-C raises
//! `KeyboardInterrupt` at once (the interrupted step finishes in the background, and the policy stays usable).

use imitdiff::diffusion::Sampler;
use imitdiff::image::{GrayImage, RgbImage};
use imitdiff::{BackendChoice, CameraObservation, Masks, Observation, Policy, Prompt, Tensor};
use numpy::{PyArray1, PyArrayMethods, PyReadonlyArrayDyn, PyUntypedArrayMethods};
use pyo3::create_exception;
use pyo3::exceptions::PyException;
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList, PyTuple};
use std::sync::{Arc, Mutex};

create_exception!(
    imitdiff,
    ImitDiffError,
    PyException,
    "An error of the imitdiff runtime; the message names the culprit."
);

fn err(e: impl std::fmt::Display) -> PyErr {
    ImitDiffError::new_err(e.to_string())
}

/// A loaded policy. Not shared between threads at once: calls take turns.
#[pyclass(name = "Policy", module = "imitdiff")]
struct PyPolicy {
    inner: Arc<Mutex<Policy>>,
}

/// Runs `f` on the policy; a panic inside it (a bug, never user data) becomes an error and resets the
/// observation history, so the policy stays usable.
fn locked<T>(inner: &Mutex<Policy>, f: impl FnOnce(&mut Policy) -> imitdiff::Result<T>) -> PyResult<T> {
    // The guard is held across catch_unwind, so the mutex is never poisoned; into_inner covers it anyway.
    let mut policy = inner.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
    match std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| f(&mut policy))) {
        Ok(r) => r.map_err(err),
        Err(panic) => {
            policy.reset();
            let what = panic
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| panic.downcast_ref::<String>().cloned())
                .unwrap_or_default();
            Err(err(format!("internal error (please report it): {what}; the observation history was reset")))
        }
    }
}

impl PyPolicy {
    /// `f` on the policy, waiting for it (and running) with the GIL released.
    fn with<T: Send>(&self, py: Python<'_>, f: impl FnOnce(&mut Policy) -> imitdiff::Result<T> + Send) -> PyResult<T> {
        py.detach(|| locked(&self.inner, f))
    }
}

/// A path given as str, bytes or os.PathLike.
fn path_arg(v: &Bound<'_, PyAny>) -> PyResult<std::path::PathBuf> {
    if let Ok(b) = v.cast::<pyo3::types::PyBytes>() {
        #[cfg(unix)]
        return Ok(<std::ffi::OsStr as std::os::unix::ffi::OsStrExt>::from_bytes(b.as_bytes()).into());
        #[cfg(not(unix))]
        return String::from_utf8(b.as_bytes().to_vec()).map(Into::into).map_err(err);
    }
    v.extract::<std::path::PathBuf>().map_err(|_| {
        pyo3::exceptions::PyTypeError::new_err(format!("path: need str, bytes or os.PathLike, got {}", v.get_type()))
    })
}

#[pymethods]
impl PyPolicy {
    /// Loads `path/config.json` and `path/model.safetensors`; every problem is reported at once.
    #[staticmethod]
    #[pyo3(signature = (path, backend = "auto"))]
    fn load(py: Python<'_>, path: &Bound<'_, PyAny>, backend: &str) -> PyResult<PyPolicy> {
        let path = path_arg(path)?;
        let backend: BackendChoice = backend.parse().map_err(err)?;
        let load = || std::panic::catch_unwind(|| Policy::load(&path, backend));
        let policy = py.detach(load).map_err(|_| err("internal error (please report it) while loading"))?;
        Ok(PyPolicy { inner: Arc::new(Mutex::new(policy.map_err(err)?)) })
    }

    /// One control step. `images` and `masks` are dicts by camera name (or lists in the config's camera order);
    /// a camera's masks are a list of H x W object masks (uint8 or bool, non-zero = object), one K x H x W array,
    /// an H x W x 3 uint8 mask image, or None. For a policy with a segmenter, `boxes` (by camera) gives a camera's
    /// task objects as an N x 4 array of (x0, y0, x1, y1) frame pixels at an episode's first step, or `points` as
    /// an N x 2 array of (x, y), one pixel on each object; a camera's masks may then be "track" at later steps;
    /// with `return_objects` the call returns (chunk, objects), objects by camera: for each object a dict of its
    /// mask (uint8 H x W, 255 = object), iou, status ("tracked", "held" or "lost"), missed (steps held) and prompt
    /// (the box, or the first step's point, it was prompted with). `noise` (optional, float32 [K, 1, chunk_len, action_dim]) replaces
    /// the seeded noise, to compare with a PyTorch run. Returns the unnormalised chunk, float32 [chunk_len,
    /// action_dim].
    #[allow(clippy::too_many_arguments)]
    #[pyo3(signature = (*, images, state, masks = None, boxes = None, points = None, noise = None,
                        return_objects = false))]
    fn act<'py>(
        &self,
        py: Python<'py>,
        images: &Bound<'py, PyAny>,
        state: Vec<f32>,
        masks: Option<&Bound<'py, PyAny>>,
        boxes: Option<&Bound<'py, PyAny>>,
        points: Option<&Bound<'py, PyAny>>,
        noise: Option<PyReadonlyArrayDyn<'py, f32>>,
        return_objects: bool,
    ) -> PyResult<Bound<'py, PyAny>> {
        let names = self.with(py, |p| Ok(p.config().cameras.clone()))?;
        let frames = per_camera(images, &names, "images")?;
        let none = || vec![None; names.len()];
        let masks = masks.map(|m| per_camera(m, &names, "masks")).transpose()?.unwrap_or_else(none);
        let boxes = boxes.map(|b| per_camera(b, &names, "boxes")).transpose()?.unwrap_or_else(none);
        let points = points.map(|p| per_camera(p, &names, "points")).transpose()?.unwrap_or_else(none);
        let mut cameras = Vec::new();
        for ((((name, frame), mask), b), p) in names.iter().zip(frames).zip(masks).zip(boxes).zip(points) {
            let frame = frame.ok_or_else(|| err(format!("images: no frame for camera `{name}`")))?;
            let prompts = match (b.filter(|b| !b.is_none()), p.filter(|p| !p.is_none())) {
                (Some(_), Some(_)) => return Err(err(format!("camera `{name}`: give boxes or points, not both"))),
                (Some(b), None) => Some(to_prompts(&b, "boxes", "x0, y0, x1, y1", name)?),
                (None, Some(p)) => Some(to_prompts(&p, "points", "x, y", name)?),
                (None, None) => None,
            };
            let masks = match (prompts, mask.filter(|m| !m.is_none())) {
                (Some(_), Some(_)) => return Err(err(format!("camera `{name}`: give masks or prompts, not both"))),
                (Some(p), None) => Masks::Prompts(p),
                (None, Some(m)) if m.extract::<String>().is_ok_and(|s| s == "track") => Masks::Track,
                (None, m) => to_masks(m, name)?,
            };
            cameras.push(CameraObservation { frame: rgb(&frame, &format!("images[{name}]"))?, masks });
        }
        let obs = Observation { cameras, state };
        let noise = noise
            .map(|n| Tensor::new(n.shape().to_vec(), n.as_array().iter().copied().collect()))
            .transpose()
            .map_err(err)?;
        // The step runs on a worker so that this thread can look for Ctrl-C while it waits.
        let (tx, rx) = std::sync::mpsc::channel();
        let inner = self.inner.clone();
        std::thread::Builder::new()
            .name("imitdiff-act".into())
            .spawn(move || {
                let r = locked(&inner, |p| match &noise {
                    Some(n) => p.act_with_noise(&obs, n),
                    None => p.act(&obs),
                });
                let _ = tx.send(r);
            })
            .map_err(|e| err(format!("cannot start the step's thread: {e}")))?;
        let mut rx = rx;
        let chunk = loop {
            // The receiver goes into the GIL-free closure and back (it is Send, not Sync).
            let (got, back) = py.detach(move || (rx.recv_timeout(std::time::Duration::from_millis(50)), rx));
            rx = back;
            match got {
                Ok(r) => break r?,
                Err(std::sync::mpsc::RecvTimeoutError::Timeout) => py.check_signals()?,
                Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => {
                    return Err(err("the step's thread ended without a result"))
                }
            }
        };
        let array = PyArray1::from_vec(py, chunk.actions).reshape([chunk.chunk_len, chunk.action_dim])?;
        if !return_objects {
            return Ok(array.into_any());
        }
        let objects = PyDict::new(py);
        for (name, found) in names.iter().zip(&chunk.objects).filter(|(_, f)| !f.is_empty()) {
            let list = PyList::empty(py);
            for o in found {
                let (w, h) = o.mask.dimensions();
                let mask = PyArray1::from_slice(py, o.mask.as_raw()).reshape([h as usize, w as usize])?;
                let d = PyDict::new(py);
                d.set_item("mask", mask)?;
                d.set_item("iou", o.iou)?;
                d.set_item("status", o.status.name())?;
                d.set_item("missed", o.status.missed())?;
                d.set_item("prompt", o.prompt.coords().to_vec())?;
                list.append(d)?;
            }
            objects.set_item(name, list)?;
        }
        Ok(PyTuple::new(py, [array.into_any(), objects.into_any()])?.into_any())
    }

    /// Whether the policy's directory has a segmenter, so that `act` takes boxes and "track".
    #[getter]
    fn has_segmenter(&self, py: Python<'_>) -> PyResult<bool> {
        self.with(py, |p| Ok(p.has_segmenter()))
    }

    /// Forgets the observation history: the next `act` starts an episode.
    fn reset(&self, py: Python<'_>) -> PyResult<()> {
        self.with(py, |p| {
            p.reset();
            Ok(())
        })
    }

    /// Re-seeds the noise: the same seed and observations give the same actions.
    fn set_seed(&self, py: Python<'_>, seed: u64) -> PyResult<()> {
        self.with(py, |p| {
            p.set_seed(seed);
            Ok(())
        })
    }

    /// Switches the sampler: "ctm" (steps 1, gamma), "edm_heun", "edm_euler", "ddpm", "ddim"; the teacher
    /// samplers need a teacher network in the weights.
    #[pyo3(signature = (kind, steps = None, gamma = 0.0))]
    fn set_sampler(&self, py: Python<'_>, kind: &str, steps: Option<usize>, gamma: f64) -> PyResult<()> {
        let sampler = match kind {
            "ctm" => Sampler::ctm(steps.unwrap_or(1), gamma),
            "edm_heun" => Sampler::edm_heun(steps.unwrap_or(18)),
            "edm_euler" => {
                let mut s = Sampler::edm_heun(steps.unwrap_or(18));
                if let Sampler::Edm { solver, .. } = &mut s {
                    *solver = imitdiff::diffusion::EdmSolver::Euler;
                }
                s
            }
            "ddpm" => Sampler::ddpm(steps.unwrap_or(100)),
            "ddim" => Sampler::ddim(steps.unwrap_or(8)),
            _ => return Err(err(format!("sampler `{kind}` is not one of ctm, edm_heun, edm_euler, ddpm, ddim"))),
        };
        self.with(py, |p| p.set_sampler(sampler))
    }

    /// `cpu` or `gpu (<adapter>)`.
    #[getter]
    fn backend(&self, py: Python<'_>) -> PyResult<String> {
        self.with(py, |p| Ok(p.backend_name()))
    }

    #[getter]
    fn cameras(&self, py: Python<'_>) -> PyResult<Vec<String>> {
        self.with(py, |p| Ok(p.config().cameras.clone()))
    }

    /// The chunk rows meant to be executed, as (start, end).
    #[getter]
    fn execute(&self, py: Python<'_>) -> PyResult<(usize, usize)> {
        let rows = self.with(py, |p| Ok(p.config().execute_rows()))?;
        Ok((rows.start, rows.end))
    }

    #[getter]
    fn sampler(&self, py: Python<'_>) -> PyResult<String> {
        self.with(py, |p| Ok(p.sampler().name().to_string()))
    }

    /// Stage times of the last `act`, in milliseconds.
    #[getter]
    fn timings<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let t = self.with(py, |p| Ok(p.timings()))?;
        let d = PyDict::new(py);
        d.set_item("segment", t.segment.as_secs_f64() * 1e3)?;
        d.set_item("preprocess", t.preprocess.as_secs_f64() * 1e3)?;
        d.set_item("perception", t.perception.as_secs_f64() * 1e3)?;
        d.set_item("action_head", t.action_head.as_secs_f64() * 1e3)?;
        Ok(d)
    }

    /// The policy's config.json, as a dict.
    #[getter]
    fn config<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let text = self.with(py, |p| Ok(serde_json::to_string(p.config()).expect("a config serialises")))?;
        py.import("json")?.call_method1("loads", (text,))
    }

    fn __repr__(&self, py: Python<'_>) -> PyResult<String> {
        self.with(py, |p| {
            Ok(format!(
                "Policy({:?}, backend={:?}, sampler={:?})",
                p.dir().display().to_string(),
                p.backend_name(),
                p.sampler().name()
            ))
        })
    }
}

/// A dict by camera name or a list in camera order, as one optional entry per camera.
fn per_camera<'py>(v: &Bound<'py, PyAny>, names: &[String], what: &str) -> PyResult<Vec<Option<Bound<'py, PyAny>>>> {
    if let Ok(d) = v.cast::<PyDict>() {
        for key in d.keys() {
            let key: String = key.extract()?;
            if !names.contains(&key) {
                return Err(err(format!("{what}: camera `{key}` is not one of the policy's {names:?}")));
            }
        }
        return names.iter().map(|n| d.get_item(n)).collect();
    }
    if v.cast::<PyList>().is_ok() || v.cast::<PyTuple>().is_ok() {
        let items: Vec<Bound<'py, PyAny>> = v.try_iter()?.collect::<PyResult<_>>()?;
        if items.len() != names.len() {
            return Err(err(format!("{what}: {} entries given, the policy has cameras {names:?}", items.len())));
        }
        return Ok(items.into_iter().map(Some).collect());
    }
    Err(err(format!("{what}: give a dict by camera name or a list in the order {names:?}")))
}

/// Pixels one frame or mask may have (the runtime's default budget), checked from the shape before any copy.
fn check_pixels(shape: &[usize], what: &str) -> PyResult<()> {
    let max = imitdiff::Budget::default().max_frame_pixels;
    let pixels = shape.iter().take(2).try_fold(1u64, |a, &d| a.checked_mul(d as u64));
    match pixels {
        Some(p) if p <= max => Ok(()),
        _ => Err(err(format!("{what}: shape {shape:?} has more than max_frame_pixels {max} pixels"))),
    }
}

/// A uint8 (or bool) array of any shape, as its shape and values.
fn bytes(v: &Bound<'_, PyAny>, what: &str) -> PyResult<(Vec<usize>, Vec<u8>)> {
    if let Ok(a) = v.extract::<PyReadonlyArrayDyn<'_, u8>>() {
        check_pixels(a.shape(), what)?;
        return Ok((a.shape().to_vec(), a.as_array().iter().copied().collect()));
    }
    if let Ok(a) = v.extract::<PyReadonlyArrayDyn<'_, bool>>() {
        check_pixels(a.shape(), what)?;
        return Ok((a.shape().to_vec(), a.as_array().iter().map(|&b| b as u8).collect()));
    }
    let kind = v.getattr("dtype").map(|d| d.to_string()).unwrap_or_else(|_| v.get_type().to_string());
    Err(err(format!("{what}: need a numpy uint8 array, got {kind}")))
}

/// An object mask of any integer, bool or float dtype, as 0 / 255 bytes: non-zero is the object (the rule of
/// `imitdiff.policy.preprocess.object_mask` for PNGs).
fn mask_bytes(v: &Bound<'_, PyAny>, what: &str) -> PyResult<(Vec<usize>, Vec<u8>)> {
    macro_rules! nonzero {
        ($($t:ty),*) => {$(
            if let Ok(a) = v.extract::<PyReadonlyArrayDyn<'_, $t>>() {
                check_pixels(a.shape(), what)?;
                let on = a.as_array().iter().map(|&x| if x != (0 as $t) { 255 } else { 0 }).collect();
                return Ok((a.shape().to_vec(), on));
            }
        )*};
    }
    nonzero!(u8, u16, u32, u64, i8, i16, i32, i64, f32, f64);
    bytes(v, what)
}

fn rgb(v: &Bound<'_, PyAny>, what: &str) -> PyResult<RgbImage> {
    let (shape, data) = bytes(v, what)?;
    match shape[..] {
        [h, w, 3] => RgbImage::from_raw(w as u32, h as u32, data).ok_or_else(|| err(format!("{what}: bad buffer"))),
        _ => Err(err(format!("{what}: need shape (H, W, 3), got {shape:?}"))),
    }
}

fn gray(shape: &[usize], data: Vec<u8>, what: &str) -> PyResult<GrayImage> {
    GrayImage::from_raw(shape[1] as u32, shape[0] as u32, data).ok_or_else(|| err(format!("{what}: bad buffer")))
}

/// A camera's boxes: an N x 4 array (or nested sequences) of (x0, y0, x1, y1).
/// An N x 4 array of boxes (`what` "boxes") or an N x 2 array of points as prompts.
fn to_prompts(v: &Bound<'_, PyAny>, what: &str, form: &str, camera: &str) -> PyResult<Vec<Prompt>> {
    let rows: Vec<Vec<f32>> =
        v.extract().map_err(|_| err(format!("{what}[{camera}]: need an array of {form} rows")))?;
    rows.into_iter()
        .map(|r| match (what, r.as_slice()) {
            ("boxes", &[x0, y0, x1, y1]) => Ok(Prompt::Box([x0, y0, x1, y1])),
            ("points", &[x, y]) => Ok(Prompt::Point([x, y])),
            _ => Err(err(format!("{what}[{camera}]: {r:?} is not {form}"))),
        })
        .collect()
}

fn to_masks(v: Option<Bound<'_, PyAny>>, camera: &str) -> PyResult<Masks> {
    let what = format!("masks[{camera}]");
    let Some(v) = v.filter(|v| !v.is_none()) else { return Ok(Masks::Objects(Vec::new())) };
    if v.cast::<PyList>().is_ok() || v.cast::<PyTuple>().is_ok() {
        let mut objects = Vec::new();
        for (k, m) in v.try_iter()?.enumerate() {
            let w = format!("{what}[{k}]");
            let (shape, data) = mask_bytes(&m?, &w)?;
            if shape.len() != 2 {
                return Err(err(format!("{w}: need shape (H, W), got {shape:?}")));
            }
            objects.push(gray(&shape, data, &w)?);
        }
        return Ok(Masks::Objects(objects));
    }
    let (shape, data) = bytes(&v, &what)?;
    match shape[..] {
        [h, w, 3] => Ok(Masks::Image(RgbImage::from_raw(w as u32, h as u32, data).ok_or_else(|| err("bad buffer"))?)),
        [_, _] => Ok(Masks::Objects(vec![gray(&shape, data, &what)?])),
        [k, h, w] => {
            let plane = h * w;
            (0..k)
                .map(|i| gray(&[h, w], data[i * plane..(i + 1) * plane].to_vec(), &what))
                .collect::<PyResult<_>>()
                .map(Masks::Objects)
        }
        _ => Err(err(format!("{what}: need (H, W), (K, H, W) or (H, W, 3), got {shape:?}"))),
    }
}

/// The SIMD tier the CPU backend's kernels run with: "avx512", "avx2", "neon" or "scalar".
#[pyfunction]
fn cpu_tier() -> &'static str {
    imitdiff::CpuTier::current().name()
}

/// Runs the CPU backend's kernels of the whole process on a lower tier from now on (as IMITDIFF_CPU does), to
/// benchmark or test one tier; an ImitDiffError if this CPU does not run it.
#[pyfunction]
fn set_cpu_tier(name: &str) -> PyResult<()> {
    name.parse::<imitdiff::CpuTier>().and_then(|t| t.force()).map_err(err)
}

#[pymodule]
#[pyo3(name = "imitdiff")]
fn imitdiff_module(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyPolicy>()?;
    m.add_function(wrap_pyfunction!(cpu_tier, m)?)?;
    m.add_function(wrap_pyfunction!(set_cpu_tier, m)?)?;
    m.add("ImitDiffError", m.py().get_type::<ImitDiffError>())?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
