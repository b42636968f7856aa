//! The C ABI of imitdiff: an opaque policy handle, plain structs for observations, and a status code from every
//! call. `include/imitdiff.h` is generated from this file by cbindgen (`capi/cbindgen.toml`); its opening comment
//! states the conventions (errors, ownership, thread safety), which this file implements:
//!
//! * every entry point runs inside `catch_unwind`, so no panic crosses into C: a panic becomes
//!   `IMITDIFF_STATUS_PANIC` and leaves the handle's mutex poisoned, after which the handle only reports errors;
//! * every pointer and size that can be checked is checked before it is read (null, stride below the row's bytes,
//!   sizes whose byte count overflows), and the output buffer's length before the policy runs;
//! * the message of a failed call is kept per thread (`imitdiff_last_error`), as errno is, so that separate
//!   handles on separate threads never see each other's messages;
//! * a handle holds its `Policy` behind a mutex, so one handle may be shared between threads (calls take turns)
//!   and separate handles run in parallel.

// The contract of each unsafe entry point is stated in its doc comment ("Requires: ..."), which cbindgen copies into
// the header where C callers read it; a Rust `# Safety` heading would read oddly there.
#![allow(clippy::missing_safety_doc)]

use imitdiff::diffusion::{EdmSolver, Sampler};
use imitdiff::image::{GrayImage, RgbImage};
use imitdiff::segment::{TrackStatus, TrackedObject};
use imitdiff::{BackendChoice, CameraObservation, Error, Masks, Observation, Policy, Prompt};
use std::cell::RefCell;
use std::ffi::{c_char, CStr, CString};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::{Mutex, MutexGuard};

/// The result of every call. Anything but `IMITDIFF_STATUS_OK` leaves a message for `imitdiff_last_error`.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ImitdiffStatus {
    Ok = 0,
    /// A null pointer, a size that cannot be right (a stride below the row's bytes, an overflowing byte count),
    /// text that is not UTF-8, or an index out of range: a bug in the caller, found before anything ran.
    InvalidArgument = 1,
    /// The output buffer is shorter than `chunk_len * action_dim`; the chunk info, if asked for, is filled in.
    BufferTooSmall = 2,
    /// The policy directory cannot be used: a missing or invalid `config.json`, weights that do not fit it.
    Policy = 3,
    /// No GPU adapter matched, the adapter lacks a limit or feature, or the device failed or was lost.
    Backend = 4,
    /// The runtime rejected the observation: a wrong camera count, state length, a mask not the frame's size, an
    /// empty frame, a non-finite state value.
    Input = 5,
    /// A setting out of range: an unknown backend or sampler name, steps or gamma the sampler does not accept, a
    /// sampler whose network the weights lack.
    Config = 6,
    /// A run failed: a stage produced NaN or infinity (no actions are written), or another runtime error.
    Runtime = 7,
    /// An internal error (a panic inside the runtime, caught at the boundary). The handle it happened on is
    /// unusable from then on: free it and load the policy again.
    Panic = 8,
}

/// An 8-bit image in caller memory, read during the call only (never kept). Rows are `stride` bytes apart; a
/// stride of 0 means tightly packed rows. RGB images have 3 bytes a pixel (R, G, B), masks 1.
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct ImitdiffImage {
    pub data: *const u8,
    pub width: u32,
    pub height: u32,
    /// Bytes from one row to the next: at least `width * channels`, or 0 for exactly that.
    pub stride: usize,
}

/// One camera's part of an observation.
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct ImitdiffCamera {
    /// The RGB8 frame, any size (the policy resizes it).
    pub frame: ImitdiffImage,
    /// `masks_len` 8-bit masks, one per task object (non-zero = object), each the frame's size; composed into the
    /// mask image as the policy's config says. May be null when `masks_len` is 0 (no objects: a black mask image).
    pub masks: *const ImitdiffImage,
    pub masks_len: usize,
    /// Instead of `masks`: a prepared RGB8 mask image the frame's size, used as it is; null when `masks` are given.
    pub mask_image: *const ImitdiffImage,
    /// For a policy with a segmenter (`imitdiff_policy_has_segmenter`), instead of masks, at an episode's first
    /// step: `boxes_len` boxes, one per task object in view, each 4 floats (x0, y0, x1, y1) in frame pixels, from
    /// which the policy segments and then tracks the objects. Null when `boxes_len` is 0.
    pub boxes: *const f32,
    pub boxes_len: usize,
    /// Or instead of boxes: `points_len` points, one on each task object, each 2 floats (x, y: a pixel's column and
    /// row). Null when `points_len` is 0.
    pub points: *const f32,
    pub points_len: usize,
    /// For a policy with a segmenter, at the steps after the boxes or points: true to track the objects (no masks,
    /// mask image, boxes or points). `imitdiff_policy_object` reads what was found.
    pub track: bool,
}

/// What the robot sees at one control step.
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct ImitdiffObservation {
    /// One entry per camera, in the policy's camera order (`imitdiff_policy_camera_name`).
    pub cameras: *const ImitdiffCamera,
    pub cameras_len: usize,
    /// The proprio state, `state_len` = `imitdiff_policy_state_dim` values in the dataset's units.
    pub state: *const f32,
    pub state_len: usize,
}

/// The shape of a chunk and the rows meant to be executed before the next control step.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct ImitdiffChunkInfo {
    pub chunk_len: usize,
    pub action_dim: usize,
    /// Rows `execute_start` (inclusive) to `execute_end` (exclusive).
    pub execute_start: usize,
    pub execute_end: usize,
}

/// Wall time of each stage of the last successful act, in milliseconds.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ImitdiffTimings {
    /// The input stage where it segments: the segmenter and trackers with the frames' resizing (zero where every
    /// camera brings its masks).
    pub segment_ms: f64,
    /// The host's checks and conversions, and the input stage (the frames resized on the backend) where nothing is
    /// segmented.
    pub preprocess_ms: f64,
    pub perception_ms: f64,
    pub action_head_ms: f64,
}

/// How a tracked object fared at the last act.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ImitdiffTrackStatus {
    /// This step's mask is the segmenter's.
    Tracked = 0,
    /// The segmenter found nothing good enough: the last good mask is given again (for a few steps).
    Held = 1,
    /// Held too long: the mask is empty from now on, until the next prompts.
    Lost = 2,
}

/// One object the policy's segmenter found in a camera at the last act.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ImitdiffObject {
    pub status: ImitdiffTrackStatus,
    /// Steps in a row the last good mask has been held (0 when tracked or lost).
    pub missed: u32,
    /// The segmenter's prediction of this step's mask's IoU (0 for a lost object).
    pub iou: f32,
    /// What this step's mask was prompted with, frame pixels: a box (x0, y0, x1, y1), or at the first step a point
    /// (x, y, then two zeros).
    pub prompt: [f32; 4],
    /// 4 for a box, 2 for a point.
    pub prompt_len: u32,
    /// The mask's size, the frame's: `imitdiff_policy_object` writes width * height bytes.
    pub width: u32,
    pub height: u32,
}

/// A loaded policy (opaque). Made by `imitdiff_policy_load`, released by `imitdiff_policy_free`.
pub struct ImitdiffPolicy {
    policy: Mutex<Policy>,
    /// Per camera, the objects the last successful act segmented (empty for cameras given masks).
    objects: Mutex<Vec<Vec<TrackedObject>>>,
    has_segmenter: bool,
    // Fixed for the handle's life, so their getters do not lock and their strings stay valid until it is freed.
    cameras: Vec<CString>,
    backend: CString,
    info: ImitdiffChunkInfo,
    state_dim: usize,
}

/// A failed call: its status and the message `imitdiff_last_error` returns.
struct Failure {
    status: ImitdiffStatus,
    msg: String,
}

type Res<T> = Result<T, Failure>;

fn invalid(msg: impl Into<String>) -> Failure {
    Failure { status: ImitdiffStatus::InvalidArgument, msg: msg.into() }
}

impl From<Error> for Failure {
    fn from(e: Error) -> Failure {
        let status = match &e {
            Error::Policy { .. } | Error::Weights { .. } | Error::Shape { .. } | Error::Unsupported { .. } => {
                ImitdiffStatus::Policy
            }
            Error::Plan { .. } => ImitdiffStatus::Policy,
            Error::NoAdapter(_) | Error::AdapterLimit { .. } | Error::AdapterFeature { .. } | Error::Device(_) => {
                ImitdiffStatus::Backend
            }
            Error::Input { .. } => ImitdiffStatus::Input,
            Error::Config { .. } => ImitdiffStatus::Config,
            Error::NonFinite { .. } | Error::Divergence { .. } => ImitdiffStatus::Runtime,
        };
        Failure { status, msg: e.to_string() }
    }
}

thread_local! {
    static LAST_ERROR: RefCell<CString> = RefCell::new(CString::default());
}

fn set_last_error(msg: &str) {
    // A message with a NUL inside would be cut there by C; none should have one, but no panic over it.
    let c = CString::new(msg.replace('\0', " ")).unwrap_or_default();
    LAST_ERROR.with(|e| *e.borrow_mut() = c);
}

/// Runs one entry point: a panic or a failure becomes its status, with the message kept for this thread.
fn guard(f: impl FnOnce() -> Res<()>) -> ImitdiffStatus {
    let failure = match catch_unwind(AssertUnwindSafe(f)) {
        Ok(Ok(())) => return ImitdiffStatus::Ok,
        Ok(Err(failure)) => failure,
        Err(payload) => {
            let what = payload
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| payload.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "unknown panic".into());
            Failure { status: ImitdiffStatus::Panic, msg: format!("internal error (panic) in imitdiff: {what}") }
        }
    };
    set_last_error(&failure.msg);
    failure.status
}

/// A `&T` from a pointer the caller promises is valid when non-null.
unsafe fn get<'a, T>(p: *const T, what: &str) -> Res<&'a T> {
    // SAFETY: null is checked; a non-null pointer is the caller's promise of a valid T.
    unsafe { p.as_ref() }.ok_or_else(|| invalid(format!("`{what}` is null")))
}

unsafe fn out_ref<'a, T>(p: *mut T, what: &str) -> Res<&'a mut T> {
    // SAFETY: as `get`.
    unsafe { p.as_mut() }.ok_or_else(|| invalid(format!("`{what}` is null")))
}

unsafe fn text<'a>(p: *const c_char, what: &str) -> Res<&'a str> {
    if p.is_null() {
        return Err(invalid(format!("`{what}` is null")));
    }
    // SAFETY: non-null, and the caller promises a NUL-terminated string.
    unsafe { CStr::from_ptr(p) }.to_str().map_err(|_| invalid(format!("`{what}` is not UTF-8")))
}

/// `n` elements at `p` as a slice; a null `p` is allowed for `n` = 0 only.
unsafe fn slice<'a, T>(p: *const T, n: usize, what: &str) -> Res<&'a [T]> {
    if n == 0 {
        return Ok(&[]);
    }
    if p.is_null() {
        return Err(invalid(format!("`{what}` is null but its length is {n}")));
    }
    if n.checked_mul(size_of::<T>()).is_none_or(|b| b > isize::MAX as usize) {
        return Err(invalid(format!("`{what}` length {n} is impossible")));
    }
    // SAFETY: non-null, size checked against isize::MAX; the caller promises `n` readable elements.
    Ok(unsafe { std::slice::from_raw_parts(p, n) })
}

/// The pixels of `img`, rows packed, after checking its stride and size.
unsafe fn pixels(img: &ImitdiffImage, channels: usize, what: &str) -> Res<Vec<u8>> {
    if img.data.is_null() {
        return Err(invalid(format!("`{what}.data` is null")));
    }
    let (w, h) = (img.width as usize, img.height as usize);
    let row = w * channels; // u32 * 3 fits a 64-bit usize
    let stride = if img.stride == 0 { row } else { img.stride };
    if stride < row {
        return Err(invalid(format!(
            "`{what}.stride` is {stride} bytes, less than a row of {w} pixels x {channels} bytes = {row}"
        )));
    }
    if w == 0 || h == 0 {
        return Ok(Vec::new()); // the runtime says what is wrong with an empty frame or mask
    }
    // The last row need not be padded to the stride (a view into a larger image ends at its last pixel).
    let span = stride.checked_mul(h - 1).and_then(|b| b.checked_add(row));
    let Some(span) = span.filter(|&b| b <= isize::MAX as usize) else {
        return Err(invalid(format!("`{what}`: {h} rows of stride {stride} do not fit in memory")));
    };
    // SAFETY: non-null and `span` bytes, which the caller promises are readable.
    let bytes = unsafe { std::slice::from_raw_parts(img.data, span) };
    if stride == row {
        return Ok(bytes.to_vec());
    }
    let mut out = Vec::with_capacity(row * h);
    for y in 0..h {
        out.extend_from_slice(&bytes[y * stride..y * stride + row]);
    }
    Ok(out)
}

unsafe fn rgb(img: &ImitdiffImage, what: &str) -> Res<RgbImage> {
    let data = unsafe { pixels(img, 3, what) }?;
    RgbImage::from_raw(img.width, img.height, data).ok_or_else(|| invalid(format!("`{what}`: bad size")))
}

unsafe fn gray(img: &ImitdiffImage, what: &str) -> Res<GrayImage> {
    let data = unsafe { pixels(img, 1, what) }?;
    GrayImage::from_raw(img.width, img.height, data).ok_or_else(|| invalid(format!("`{what}`: bad size")))
}

/// The observation copied out of caller memory.
unsafe fn observation(obs: &ImitdiffObservation) -> Res<Observation> {
    let cams = unsafe { slice(obs.cameras, obs.cameras_len, "observation.cameras") }?;
    let mut cameras = Vec::with_capacity(cams.len());
    for (i, cam) in cams.iter().enumerate() {
        let what = format!("observation.cameras[{i}]");
        let frame = unsafe { rgb(&cam.frame, &format!("{what}.frame")) }?;
        let prompted = cam.boxes_len > 0 || cam.points_len > 0 || cam.track;
        let masks = if prompted && (cam.masks_len > 0 || !cam.mask_image.is_null()) {
            return Err(invalid(format!("{what}: give masks, a mask image, boxes, points or track, only one")));
        } else if cam.boxes_len > 0 && cam.points_len > 0 {
            return Err(invalid(format!("{what}: give boxes or points, not both")));
        } else if (cam.boxes_len > 0 || cam.points_len > 0) && cam.track {
            return Err(invalid(format!("{what}: boxes and points start tracking; give them or track, not both")));
        } else if cam.boxes_len > 0 {
            let n = cam.boxes_len.checked_mul(4).ok_or_else(|| invalid(format!("{what}.boxes_len overflows")))?;
            let coords = unsafe { slice(cam.boxes, n, &format!("{what}.boxes")) }?;
            Masks::Prompts(coords.chunks_exact(4).map(|b| Prompt::Box([b[0], b[1], b[2], b[3]])).collect())
        } else if cam.points_len > 0 {
            let n = cam.points_len.checked_mul(2).ok_or_else(|| invalid(format!("{what}.points_len overflows")))?;
            let coords = unsafe { slice(cam.points, n, &format!("{what}.points")) }?;
            Masks::Prompts(coords.chunks_exact(2).map(|p| Prompt::Point([p[0], p[1]])).collect())
        } else if cam.track {
            Masks::Track
        } else if cam.mask_image.is_null() {
            let planes = unsafe { slice(cam.masks, cam.masks_len, &format!("{what}.masks")) }?;
            let masks = planes.iter().enumerate().map(|(k, m)| unsafe { gray(m, &format!("{what}.masks[{k}]")) });
            Masks::Objects(masks.collect::<Res<_>>()?)
        } else if cam.masks_len > 0 {
            return Err(invalid(format!("{what}: give per-object masks or a mask image, not both")));
        } else {
            Masks::Image(unsafe { rgb(&*cam.mask_image, &format!("{what}.mask_image")) }?)
        };
        cameras.push(CameraObservation { frame, masks });
    }
    let state = unsafe { slice(obs.state, obs.state_len, "observation.state") }?.to_vec();
    Ok(Observation { cameras, state })
}

impl ImitdiffPolicy {
    /// Runs `f` on camera `camera`'s objects of the last successful act.
    fn with_objects(&self, camera: usize, f: impl FnOnce(&[TrackedObject]) -> Res<()>) -> Res<()> {
        let objects = self.objects.lock().unwrap_or_else(|e| e.into_inner());
        let found = objects
            .get(camera)
            .ok_or_else(|| invalid(format!("`camera` is {camera}, the policy has {} cameras", self.cameras.len())))?;
        f(found)
    }

    fn lock(&self) -> Res<MutexGuard<'_, Policy>> {
        self.policy.lock().map_err(|_| Failure {
            status: ImitdiffStatus::Panic,
            msg: "an earlier call on this policy failed with an internal error; free it and load it again".into(),
        })
    }
}

fn c_string(s: &str) -> CString {
    CString::new(s.replace('\0', " ")).unwrap_or_default()
}

/// The version of imitdiff, as "MAJOR.MINOR.PATCH"; a static string.
#[no_mangle]
pub extern "C" fn imitdiff_version() -> *const c_char {
    concat!(env!("CARGO_PKG_VERSION"), "\0").as_ptr().cast()
}

/// The SIMD tier the CPU backend's kernels run with: "avx512", "avx2", "neon" or "scalar"; a static string.
#[no_mangle]
pub extern "C" fn imitdiff_cpu_tier() -> *const c_char {
    let name: &'static CStr = match imitdiff::CpuTier::current() {
        imitdiff::CpuTier::Avx512 => c"avx512",
        imitdiff::CpuTier::Avx2 => c"avx2",
        imitdiff::CpuTier::Neon => c"neon",
        imitdiff::CpuTier::Scalar => c"scalar",
    };
    name.as_ptr()
}

/// Runs the CPU backend's kernels of the whole process on the tier `name` from now on (as the environment variable
/// IMITDIFF_CPU does), to benchmark or test a lower tier than the detected one. `IMITDIFF_STATUS_CONFIG` for a
/// name that is not a tier or a tier this CPU does not run.
///
/// Requires: `name` is a NUL-terminated string.
#[no_mangle]
pub unsafe extern "C" fn imitdiff_set_cpu_tier(name: *const c_char) -> ImitdiffStatus {
    guard(|| {
        let name = unsafe { text(name, "name") }?;
        name.parse::<imitdiff::CpuTier>()?.force()?;
        Ok(())
    })
}

/// The message of the most recent call on this thread that did not return `IMITDIFF_STATUS_OK` ("" when none
/// has failed). Never null. Valid until the next failing call on this thread; successful calls leave it alone.
#[no_mangle]
pub extern "C" fn imitdiff_last_error() -> *const c_char {
    // The CString lives in this thread's slot until a later failure replaces it.
    LAST_ERROR.with(|e| e.borrow().as_ptr())
}

/// Loads the policy directory `dir` (`config.json` and `model.safetensors`) onto `backend`: "auto" (a hardware
/// GPU, else the CPU), "cpu", "gpu" (any adapter, software ones included) or "gpu:NAME"; null means "auto".
/// On success `*out` is a new handle; on failure `*out` is set to null.
///
/// Requires: `dir` and a non-null `backend` are NUL-terminated strings; `out` points to writable storage for a pointer.
#[no_mangle]
pub unsafe extern "C" fn imitdiff_policy_load(
    dir: *const c_char,
    backend: *const c_char,
    out: *mut *mut ImitdiffPolicy,
) -> ImitdiffStatus {
    guard(|| {
        let out = unsafe { out_ref(out, "out") }?;
        *out = std::ptr::null_mut();
        let dir = unsafe { text(dir, "dir") }?;
        let backend = if backend.is_null() { "auto" } else { unsafe { text(backend, "backend") }? };
        let backend: BackendChoice = backend.parse()?;
        let policy = Policy::load(dir, backend)?;
        let c = policy.config();
        let h = &c.action_head;
        let execute = c.execute_rows();
        let handle = ImitdiffPolicy {
            cameras: c.cameras.iter().map(|n| c_string(n)).collect(),
            backend: c_string(&policy.backend_name()),
            info: ImitdiffChunkInfo {
                chunk_len: h.chunk_len,
                action_dim: h.action_dim,
                execute_start: execute.start,
                execute_end: execute.end,
            },
            state_dim: c.state_dim,
            has_segmenter: policy.has_segmenter(),
            objects: Mutex::new(vec![Vec::new(); c.cameras.len()]),
            policy: Mutex::new(policy),
        };
        *out = Box::into_raw(Box::new(handle));
        Ok(())
    })
}

/// Releases a handle and everything it holds; null is ignored. No other call may be using it.
///
/// Requires: `policy` is null or a handle from `imitdiff_policy_load` not freed before.
#[no_mangle]
pub unsafe extern "C" fn imitdiff_policy_free(policy: *mut ImitdiffPolicy) {
    if policy.is_null() {
        return;
    }
    // A panic while dropping has nowhere to go but the last error.
    guard(|| {
        // SAFETY: the caller hands back a pointer from Box::into_raw, once.
        drop(unsafe { Box::from_raw(policy) });
        Ok(())
    });
}

/// One control step: the predicted chunk, unnormalised, row-major [chunk_len][action_dim], written to `out`
/// (`out_len` floats, at least chunk_len * action_dim). `info`, if not null, receives the chunk's shape and the
/// rows to execute, also when the status is `IMITDIFF_STATUS_BUFFER_TOO_SMALL`. The observation is copied during
/// the call and not kept. A failed step leaves the policy as it was (history and noise), and `out` untouched.
///
/// Requires: `policy` is a live handle; `obs` and everything it points to are readable as described by its sizes; `out`
/// has `out_len` writable floats; `info` is null or writable.
#[no_mangle]
pub unsafe extern "C" fn imitdiff_policy_act(
    policy: *mut ImitdiffPolicy,
    obs: *const ImitdiffObservation,
    out: *mut f32,
    out_len: usize,
    info: *mut ImitdiffChunkInfo,
) -> ImitdiffStatus {
    guard(|| {
        let handle = unsafe { get(policy, "policy") }?;
        let obs = unsafe { get(obs, "obs") }?;
        if out.is_null() {
            return Err(invalid("`out` is null"));
        }
        if let Some(info) = unsafe { info.as_mut() } {
            *info = handle.info;
        }
        let needed = handle.info.chunk_len * handle.info.action_dim;
        if out_len < needed {
            return Err(Failure {
                status: ImitdiffStatus::BufferTooSmall,
                msg: format!(
                    "`out_len` is {out_len}, the chunk has {} x {} = {needed} floats",
                    handle.info.chunk_len, handle.info.action_dim
                ),
            });
        }
        // Copy the frames before taking the lock: another thread's step on this handle need not wait for it.
        let observation = unsafe { observation(obs) }?;
        let mut locked = handle.lock()?;
        let chunk = locked.act(&observation)?;
        // Still under the policy's lock, so the objects are those of this act, not of another thread's.
        *handle.objects.lock().unwrap_or_else(|e| e.into_inner()) = chunk.objects;
        drop(locked);
        // SAFETY: non-null, `out_len` >= needed writable floats by the caller's promise.
        let out = unsafe { std::slice::from_raw_parts_mut(out, needed) };
        out.copy_from_slice(&chunk.actions[..needed]);
        Ok(())
    })
}

/// Whether the policy's directory has a segmenter (`segmenter.json`), so that cameras may give boxes and track.
///
/// Requires: `policy` is a live handle; `out` is writable.
#[no_mangle]
pub unsafe extern "C" fn imitdiff_policy_has_segmenter(
    policy: *const ImitdiffPolicy,
    out: *mut bool,
) -> ImitdiffStatus {
    guard(|| {
        let handle = unsafe { get(policy, "policy") }?;
        *unsafe { out_ref(out, "out") }? = handle.has_segmenter;
        Ok(())
    })
}

/// How many objects the policy's segmenter found in camera `camera` at the last successful act: the camera's
/// boxes, tracked or not; 0 for a camera given masks, and before the first act.
///
/// Requires: `policy` is a live handle; `out` is writable.
#[no_mangle]
pub unsafe extern "C" fn imitdiff_policy_object_count(
    policy: *const ImitdiffPolicy,
    camera: usize,
    out: *mut usize,
) -> ImitdiffStatus {
    guard(|| {
        let handle = unsafe { get(policy, "policy") }?;
        let out = unsafe { out_ref(out, "out") }?;
        handle.with_objects(camera, |found| {
            *out = found.len();
            Ok(())
        })
    })
}

/// Object `index` of camera `camera` at the last successful act (in the order of that camera's boxes): its status,
/// IoU prediction, prompt and mask size into `info`, and, when `mask` is not null, its mask (255 = object, 0 =
/// background; rows packed) into `mask`, which must hold `mask_len` >= width * height bytes. A short `mask` is
/// `IMITDIFF_STATUS_BUFFER_TOO_SMALL`, with `info` filled in (to size the buffer).
///
/// Requires: `policy` is a live handle; `info` is writable; `mask` is null or has `mask_len` writable bytes.
#[no_mangle]
pub unsafe extern "C" fn imitdiff_policy_object(
    policy: *const ImitdiffPolicy,
    camera: usize,
    index: usize,
    info: *mut ImitdiffObject,
    mask: *mut u8,
    mask_len: usize,
) -> ImitdiffStatus {
    guard(|| {
        let handle = unsafe { get(policy, "policy") }?;
        let info = unsafe { out_ref(info, "info") }?;
        handle.with_objects(camera, |found| {
            let o = found.get(index).ok_or_else(|| {
                invalid(format!("`index` is {index}, camera {camera} had {} objects at the last act", found.len()))
            })?;
            unsafe { write_object(o, info, mask, mask_len) }
        })
    })
}

/// `o`'s info into `info`, and its mask into `mask` unless null.
///
/// Requires: `mask` is null or has `mask_len` writable bytes.
unsafe fn write_object(o: &TrackedObject, info: &mut ImitdiffObject, mask: *mut u8, mask_len: usize) -> Res<()> {
    let (width, height) = o.mask.dimensions();
    *info = ImitdiffObject {
        status: match o.status {
            TrackStatus::Tracked => ImitdiffTrackStatus::Tracked,
            TrackStatus::Held { .. } => ImitdiffTrackStatus::Held,
            TrackStatus::Lost => ImitdiffTrackStatus::Lost,
        },
        missed: o.status.missed() as u32,
        iou: o.iou,
        prompt: std::array::from_fn(|i| o.prompt.coords().get(i).copied().unwrap_or(0.0)),
        prompt_len: o.prompt.coords().len() as u32,
        width,
        height,
    };
    if mask.is_null() {
        return Ok(());
    }
    let pixels = o.mask.as_raw();
    if mask_len < pixels.len() {
        return Err(Failure {
            status: ImitdiffStatus::BufferTooSmall,
            msg: format!("`mask_len` is {mask_len}, the mask has {width} x {height} = {} bytes", pixels.len()),
        });
    }
    // SAFETY: non-null, `mask_len` >= pixels.len() writable bytes by the caller's promise.
    unsafe { std::slice::from_raw_parts_mut(mask, pixels.len()) }.copy_from_slice(pixels);
    Ok(())
}

/// The chunk's shape and the rows to execute, without acting (to size the output buffer).
///
/// Requires: `policy` is a live handle; `out` is writable.
#[no_mangle]
pub unsafe extern "C" fn imitdiff_policy_chunk_info(
    policy: *const ImitdiffPolicy,
    out: *mut ImitdiffChunkInfo,
) -> ImitdiffStatus {
    guard(|| {
        let handle = unsafe { get(policy, "policy") }?;
        *unsafe { out_ref(out, "out") }? = handle.info;
        Ok(())
    })
}

/// The number of state values an observation carries.
///
/// Requires: `policy` is a live handle; `out` is writable.
#[no_mangle]
pub unsafe extern "C" fn imitdiff_policy_state_dim(policy: *const ImitdiffPolicy, out: *mut usize) -> ImitdiffStatus {
    guard(|| {
        let handle = unsafe { get(policy, "policy") }?;
        *unsafe { out_ref(out, "out") }? = handle.state_dim;
        Ok(())
    })
}

/// The number of cameras an observation carries.
///
/// Requires: `policy` is a live handle; `out` is writable.
#[no_mangle]
pub unsafe extern "C" fn imitdiff_policy_camera_count(
    policy: *const ImitdiffPolicy,
    out: *mut usize,
) -> ImitdiffStatus {
    guard(|| {
        let handle = unsafe { get(policy, "policy") }?;
        *unsafe { out_ref(out, "out") }? = handle.cameras.len();
        Ok(())
    })
}

/// The name of camera `index` (the order an observation's cameras take). The string belongs to the handle and
/// stays valid until it is freed.
///
/// Requires: `policy` is a live handle; `out` is writable.
#[no_mangle]
pub unsafe extern "C" fn imitdiff_policy_camera_name(
    policy: *const ImitdiffPolicy,
    index: usize,
    out: *mut *const c_char,
) -> ImitdiffStatus {
    guard(|| {
        let handle = unsafe { get(policy, "policy") }?;
        let out = unsafe { out_ref(out, "out") }?;
        let name = handle.cameras.get(index).ok_or_else(|| {
            invalid(format!("camera index {index} is out of range: the policy has {} cameras", handle.cameras.len()))
        })?;
        *out = name.as_ptr();
        Ok(())
    })
}

/// "cpu" or "gpu (ADAPTER NAME)". The string belongs to the handle and stays valid until it is freed.
///
/// Requires: `policy` is a live handle; `out` is writable.
#[no_mangle]
pub unsafe extern "C" fn imitdiff_policy_backend_name(
    policy: *const ImitdiffPolicy,
    out: *mut *const c_char,
) -> ImitdiffStatus {
    guard(|| {
        let handle = unsafe { get(policy, "policy") }?;
        *unsafe { out_ref(out, "out") }? = handle.backend.as_ptr();
        Ok(())
    })
}

/// Switches the sampler: "ctm" (the CTM student; `gamma` in [0, 1]), "edm_heun", "edm_euler", "ddpm" or "ddim"
/// (the teacher's samplers, which need a teacher network in the weights). `steps` 0 takes the sampler's default
/// (ctm 1, edm 18, ddpm 100, ddim 8); `gamma` must be 0 for the samplers other than ctm.
///
/// Requires: `policy` is a live handle; `name` is a NUL-terminated string.
#[no_mangle]
pub unsafe extern "C" fn imitdiff_policy_set_sampler(
    policy: *mut ImitdiffPolicy,
    name: *const c_char,
    steps: usize,
    gamma: f64,
) -> ImitdiffStatus {
    guard(|| {
        let handle = unsafe { get(policy, "policy") }?;
        let name = unsafe { text(name, "name") }?;
        let or = |default: usize| if steps == 0 { default } else { steps };
        let config_err = |msg: String| Failure { status: ImitdiffStatus::Config, msg };
        if name != "ctm" && gamma != 0.0 {
            return Err(config_err(format!("gamma applies to the ctm sampler only, not `{name}`")));
        }
        // The names and defaults of the Python module's set_sampler.
        let sampler = match name {
            "ctm" => Sampler::ctm(or(1), gamma),
            "edm_heun" => Sampler::edm_heun(or(18)),
            "edm_euler" => {
                let mut s = Sampler::edm_heun(or(18));
                if let Sampler::Edm { solver, .. } = &mut s {
                    *solver = EdmSolver::Euler;
                }
                s
            }
            "ddpm" => Sampler::ddpm(or(100)),
            "ddim" => Sampler::ddim(or(8)),
            _ => {
                return Err(config_err(format!("sampler `{name}` is not one of ctm, edm_heun, edm_euler, ddpm, ddim")))
            }
        };
        sampler.validate()?;
        handle.lock()?.set_sampler(sampler)?;
        Ok(())
    })
}

/// Re-seeds the noise: the same seed and observations give the same actions, on every backend. A new handle
/// starts with seed 0.
///
/// Requires: `policy` is a live handle.
#[no_mangle]
pub unsafe extern "C" fn imitdiff_policy_set_seed(policy: *mut ImitdiffPolicy, seed: u64) -> ImitdiffStatus {
    guard(|| {
        unsafe { get(policy, "policy") }?.lock()?.set_seed(seed);
        Ok(())
    })
}

/// Forgets the observation history and the tracked objects: the next act starts an episode. The noise generator
/// goes on (set the seed too for a repeatable episode).
///
/// Requires: `policy` is a live handle.
#[no_mangle]
pub unsafe extern "C" fn imitdiff_policy_reset(policy: *mut ImitdiffPolicy) -> ImitdiffStatus {
    guard(|| {
        unsafe { get(policy, "policy") }?.lock()?.reset();
        Ok(())
    })
}

/// The stage times of the last successful act (zeros before the first).
///
/// Requires: `policy` is a live handle; `out` is writable.
#[no_mangle]
pub unsafe extern "C" fn imitdiff_policy_timings(
    policy: *const ImitdiffPolicy,
    out: *mut ImitdiffTimings,
) -> ImitdiffStatus {
    guard(|| {
        let handle = unsafe { get(policy, "policy") }?;
        let out = unsafe { out_ref(out, "out") }?;
        let t = handle.lock()?.timings();
        let ms = |d: std::time::Duration| d.as_secs_f64() * 1e3;
        *out = ImitdiffTimings {
            segment_ms: ms(t.segment),
            preprocess_ms: ms(t.preprocess),
            perception_ms: ms(t.perception),
            action_head_ms: ms(t.action_head),
        };
        Ok(())
    })
}
