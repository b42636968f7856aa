//! A policy: a directory (`config.json` + `model.safetensors`) loaded onto a backend, acting on observations.
//!
//! One control step ([`Policy::act`]):
//! 1. the input stage (one graph from the frames at their own sizes, on the policy's backend): per camera, the
//!    frame resized to the low and high resolutions and CLIP-normalised, and its RGB semantic-mask image
//!    ([`preprocess`]); where a camera brings prompts or asks for tracking, the segmenter, the tracker's choice and
//!    that camera's mask image too. The host checks the observation, makes each frame planar f32, composes the mask
//!    images of the masks given, and normalises the state to [-1, 1] with the dataset limits;
//! 2. perception (one graph, all cameras batched) -> F_sem of the current observation;
//! 3. the action head (one graph: memory K/V once, then the whole sampler loop) on the last `obs_horizon`
//!    observations, stacked oldest first (an episode's first step repeats its first observation, as Diffusion
//!    Policy pads) -> the normalised chunk, unnormalised with the action limits.
//!
//! The stages are three graphs, so the perception of an observation is computed once however many steps it stays in
//! the history. On the CPU backend they run one after the other, F_sem kept on the host. On a GPU a control step is
//! one submission: the input stage, perception reading its outputs, its F_sem copied into a ring of the last
//! observations on the device, the action head reading its memory from the ring, and only the chunk (and a
//! segmenter's masks) read back ([`FeatureRing`]).
//!
//! Weights: `perception.*` (src/model/perception.rs keys), `action_head.*` (the network the configured sampler
//! runs) and optionally `teacher.*` (an EDM teacher beside a CTM student, same config with `student = false`),
//! which [`Policy::set_sampler`] uses for the teacher samplers.

pub mod config;
pub mod preprocess;

pub use config::{EndEffector, Limits, MaskStyle, Normalization, PolicyConfig};
pub use preprocess::Masks;

use crate::backend::cpu::{CpuExecutable, Precision as CpuPrecision};
use crate::backend::gpu::{
    AdapterChoice, AutoChoice, FeatureRing, Gpu, GpuExecutable, GpuOptions, Precision, StepStats,
};
use crate::backend::{DispatchTime, Executable};
use crate::budget::{read_capped, Budget};
use crate::diffusion::Sampler;
use crate::error::{Error, Result};
use crate::graph::{Graph, TensorId};
use crate::model::action_head::ActionHead;
use crate::model::dit::{DitConfig, MemoryForm};
use crate::model::perception::Perception;
use crate::model::weights::WeightFile;
use crate::segment::insert_bounded;
use crate::segment::track::declare_choice;
use crate::segment::{
    frame_shapes, frame_tensor, FramePrompts, FrameShape, Prompt, Segmenter, SegmenterConfig, TrackedObject, Tracker,
    MAX_OBJECTS,
};
use crate::tensor::{Rng, Tensor};
use image::{GrayImage, RgbImage};
use std::collections::HashMap;
use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// Where a policy runs.
#[derive(Clone, Debug, Default, PartialEq)]
pub enum BackendChoice {
    /// The adapter `IMITDIFF_ADAPTER` names, else the best hardware GPU that opens, else the CPU backend (with a
    /// logged note saying why). Never a software adapter such as lavapipe unless one is named.
    #[default]
    Auto,
    Cpu,
    /// A GPU adapter, software ones included (`gpu` takes the best available, lavapipe where it is the only one);
    /// no fallback.
    Gpu(AdapterChoice),
}

impl std::str::FromStr for BackendChoice {
    type Err = Error;
    /// `auto`, `cpu`, `gpu`, or `gpu:NAME` (a substring of the adapter's name or its index in `imitdiff info`).
    fn from_str(s: &str) -> Result<BackendChoice> {
        match s {
            "auto" => Ok(BackendChoice::Auto),
            "cpu" => Ok(BackendChoice::Cpu),
            "gpu" => Ok(BackendChoice::Gpu(AdapterChoice::Auto)),
            _ => match s.strip_prefix("gpu:") {
                Some(name) if !name.is_empty() => Ok(BackendChoice::Gpu(AdapterChoice::Named(name.to_string()))),
                _ => Err(Error::Config {
                    field: "backend".into(),
                    msg: format!("`{s}` is not one of auto, cpu, gpu, gpu:NAME"),
                }),
            },
        }
    }
}

/// One camera's part of an observation.
#[derive(Clone, Debug)]
pub struct CameraObservation {
    /// The RGB frame, any size (resized to the policy's low and high resolutions).
    pub frame: RgbImage,
    pub masks: Masks,
}

/// What the robot sees at one control step.
#[derive(Clone, Debug)]
pub struct Observation {
    /// One entry per camera, in the order of the config's `cameras`.
    pub cameras: Vec<CameraObservation>,
    /// Proprio state, `state_dim` values, in the units of the dataset (normalised by the policy).
    pub state: Vec<f32>,
}

/// The predicted chunk, unnormalised.
#[derive(Clone, Debug, PartialEq)]
pub struct ActionChunk {
    /// [chunk_len, action_dim], row-major.
    pub actions: Vec<f32>,
    pub chunk_len: usize,
    pub action_dim: usize,
    /// The rows meant to be executed before the next control step (Diffusion Policy's To - 1 .. To - 1 + Ta).
    pub execute: std::ops::Range<usize>,
    /// Per camera, the objects the policy's segmenter found this step (masks, IoU predictions, tracking status),
    /// in the order of the camera's boxes; empty for a camera whose masks came with the observation.
    pub objects: Vec<Vec<TrackedObject>>,
}

impl ActionChunk {
    pub fn row(&self, i: usize) -> &[f32] {
        &self.actions[i * self.action_dim..(i + 1) * self.action_dim]
    }
    pub fn rows(&self) -> impl Iterator<Item = &[f32]> {
        self.actions.chunks_exact(self.action_dim)
    }
    /// The rows of `execute`.
    pub fn to_execute(&self) -> impl Iterator<Item = &[f32]> {
        self.rows().skip(self.execute.start).take(self.execute.len())
    }
}

/// Wall time of each stage of the last [`Policy::act`]. On a GPU, where the stages are one submission, the input
/// stage and `perception` are their device times (from timestamp queries; zero on an adapter without them) and
/// `action_head` the rest of the step: the action head, the transfers and the wait.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct StageTimings {
    /// The input stage where it segments (some camera's observation carries prompts or asks for tracking): the
    /// segmenter, the trackers' choice and the frames' resizing and mask images, one graph. Zero where every camera
    /// brings its masks. The host's last part of tracking (each mask's box, after the networks) is in no stage.
    pub segment: Duration,
    /// The host's checks and conversions (and its mask images of masks given), plus the input stage where it does
    /// not segment: the frames resized and CLIP-normalised on the backend.
    pub preprocess: Duration,
    pub perception: Duration,
    pub action_head: Duration,
}

impl StageTimings {
    pub fn total(&self) -> Duration {
        self.segment + self.preprocess + self.perception + self.action_head
    }
}

/// The stages on their backend. On the GPU a control step is one submission ([`FeatureRing::step`]): F_sem stays
/// on the device, in the ring, and only the chunk comes back.
/// Each keeps the F_sem of the history's observations, oldest first: on the host, or as slots of the GPU's ring.
/// Each also keeps an input stage per [`InputKey`] a step has needed (the graph's shapes are static), at most
/// `segment::MAX_BUILT`.
enum Engine {
    Cpu {
        perception: CpuExecutable,
        action_head: CpuExecutable,
        features: VecDeque<Vec<f32>>,
        inputs: HashMap<InputKey, CpuExecutable>,
    },
    Gpu {
        gpu: Gpu,
        perception: GpuExecutable,
        action_head: GpuExecutable,
        ring: FeatureRing,
        slots: VecDeque<usize>,
        inputs: HashMap<InputKey, GpuExecutable>,
    },
}

/// The history's entries one step sees, oldest first, once `new` joins it: an episode's first step (an empty
/// history) repeats `new`, as Diffusion Policy pads.
fn window<'a, T>(history: &'a VecDeque<T>, new: &'a T, horizon: usize) -> Vec<&'a T> {
    match history.len() {
        0 => vec![new; horizon],
        n => history.iter().skip(n + 1 - horizon).chain([new]).collect(),
    }
}

/// Adds `new` to the history once its step has succeeded.
fn advance<T: Clone>(history: &mut VecDeque<T>, new: T, horizon: usize) {
    if history.is_empty() {
        history.extend(std::iter::repeat_n(new, horizon));
    } else {
        history.push_back(new);
        history.pop_front();
    }
}

/// What an input stage's graph is built for: every camera's frame size, in the config's order, and the cameras
/// it segments with their objects.
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
struct InputKey {
    /// Per camera, (width, height).
    frames: Vec<(usize, usize)>,
    segmented: Vec<(usize, FrameShape)>,
}

/// A checked observation as a step's inputs: the input stage's key and inputs ([`input_graph`]).
struct PreparedStep {
    key: InputKey,
    inputs: Vec<Tensor>,
    /// The segmented cameras.
    segmented: Vec<usize>,
}

pub struct Policy {
    config: PolicyConfig,
    dir: PathBuf,
    weights: WeightFile,
    engine: Engine,
    sampler: Sampler,
    budget: Budget,
    /// The normalised states of the last `obs_horizon` observations (their F_sem is the engine's).
    states: VecDeque<Vec<f32>>,
    rng: Rng,
    timings: StageTimings,
    stats: StepStats,
    /// The segmenter, when the directory has one, and its tracker of each camera's objects.
    segmenter: Option<Segmenter>,
    trackers: Vec<Tracker>,
}

/// Largest magnitude a normalised state feature may have: the network was trained on [-1, 1], and a state ten
/// thousand ranges away from its limits is a unit or sensor error, not an observation.
pub const MAX_NORMALIZED_STATE: f32 = 1e4;

pub const CONFIG_FILE: &str = "config.json";
pub const WEIGHTS_FILE: &str = "model.safetensors";
/// An optional segmenter: its config (`SegmenterConfig`) and MobileSAM's tensors (tools/train/convert_mobile_sam.py).
pub const SEGMENTER_CONFIG_FILE: &str = "segmenter.json";
pub const SEGMENTER_WEIGHTS_FILE: &str = "segmenter.safetensors";
const PREFIXES: [&str; 3] = ["perception.", "action_head.", "teacher."];

impl Policy {
    /// Loads `dir/config.json` and `dir/model.safetensors` onto `backend`, within the default [`Budget`]. The
    /// config, then every weight, is checked before any graph is built; each check reports all of its problems in
    /// one error.
    pub fn load(dir: impl AsRef<Path>, backend: BackendChoice) -> Result<Policy> {
        Self::load_with(dir, backend, Budget::default())
    }

    /// [`Policy::load`] within `budget`: every size the config, the weights and later the observations ask for is
    /// checked against it before it is allocated.
    pub fn load_with(dir: impl AsRef<Path>, backend: BackendChoice, budget: Budget) -> Result<Policy> {
        let dir = dir.as_ref().to_path_buf();
        let config_path = dir.join(CONFIG_FILE);
        let policy_err = |problems: Vec<String>| Error::Policy { path: config_path.display().to_string(), problems };
        let bytes = read_capped(&config_path, budget.max_config_bytes).map_err(|e| policy_err(vec![e]))?;
        let text = String::from_utf8(bytes).map_err(|e| policy_err(vec![format!("is not UTF-8: {e}")]))?;
        let config = PolicyConfig::from_json(&text).map_err(|e| policy_err(vec![e]))?;
        let problems = config.budget_problems(&budget);
        let problems = if problems.is_empty() { config.problems() } else { problems };
        if !problems.is_empty() {
            return Err(policy_err(problems));
        }
        let weights = WeightFile::open_with(dir.join(WEIGHTS_FILE), &budget)?;
        let sampler = config.sampler.clone();
        let (perception, action_head) = build_checked(&config, &weights, &sampler)?;
        for (name, graph) in [("perception", &perception), ("action_head", &action_head)] {
            check_activations(name, graph, &budget)?;
        }
        let engine = open_engine(&config, backend, perception, action_head)?;
        let segmenter = load_segmenter(&dir, &engine, &budget)?;
        let tracking = segmenter.as_ref().map(|s| s.config().tracking.clone()).unwrap_or_default();
        let trackers = vec![Tracker::new(tracking)?; config.cameras.len()];
        Ok(Policy {
            config,
            dir,
            weights,
            engine,
            sampler,
            budget,
            states: VecDeque::new(),
            rng: Rng::new(0),
            timings: StageTimings::default(),
            stats: StepStats::default(),
            segmenter,
            trackers,
        })
    }

    /// Whether the directory has a segmenter, so that observations may carry prompts ([`Masks::Prompts`]) and then
    /// [`Masks::Track`] instead of masks.
    pub fn has_segmenter(&self) -> bool {
        self.segmenter.is_some()
    }

    pub fn config(&self) -> &PolicyConfig {
        &self.config
    }
    pub fn dir(&self) -> &Path {
        &self.dir
    }
    pub fn sampler(&self) -> &Sampler {
        &self.sampler
    }
    /// The GPU device the policy runs on; `None` on the CPU backend.
    pub fn gpu(&self) -> Option<&Gpu> {
        match &self.engine {
            Engine::Gpu { gpu, .. } => Some(gpu),
            Engine::Cpu { .. } => None,
        }
    }
    /// `cpu` or `gpu (<adapter name>)`.
    pub fn backend_name(&self) -> String {
        match &self.engine {
            Engine::Cpu { perception, .. } => perception.backend_name(),
            Engine::Gpu { perception, .. } => perception.backend_name(),
        }
    }
    /// Stage times of the last successful `act`.
    pub fn timings(&self) -> StageTimings {
        self.timings
    }
    /// Submissions, dispatches and bytes between host and device of the last successful `act`, the segmenter's
    /// included when it ran (in the same submission); zeros on the CPU backend.
    pub fn step_stats(&self) -> StepStats {
        self.stats
    }
    /// Whether the weights hold an EDM teacher beside the configured network.
    pub fn has_teacher(&self) -> bool {
        self.weights.keys().any(|k| k.starts_with("teacher."))
    }

    /// Re-seeds the noise generator: the same seed and observations give the same actions, on every backend.
    pub fn set_seed(&mut self, seed: u64) {
        self.rng = Rng::new(seed);
    }

    /// Forgets the observation history: the next `act` starts an episode.
    pub fn reset(&mut self) {
        self.states.clear();
        self.trackers.iter_mut().for_each(Tracker::reset);
        match &mut self.engine {
            Engine::Cpu { features, .. } => features.clear(),
            Engine::Gpu { slots, .. } => slots.clear(),
        }
    }

    /// Switches the sampler (and so the action-head graph). A CTM sampler runs the student; EDM, DDPM and DDIM run
    /// the teacher, which is `action_head.*` when the config's network is one, else `teacher.*`.
    pub fn set_sampler(&mut self, sampler: Sampler) -> Result<()> {
        sampler.validate()?;
        let probe = PolicyConfig { sampler: sampler.clone(), ..self.config.clone() };
        if let Some(problem) = probe.budget_problems(&self.budget).into_iter().next() {
            return Err(Error::Config { field: "sampler".into(), msg: problem });
        }
        let graph = action_head_graph(&self.config, &self.weights, &sampler)?;
        check_activations("action_head", &graph, &self.budget)?;
        match &mut self.engine {
            Engine::Cpu { action_head, .. } => {
                *action_head = CpuExecutable::with_precision(graph, action_head.precision())?
            }
            Engine::Gpu { gpu, action_head, .. } => {
                let options = GpuOptions { precision: action_head.precision(), ..Default::default() };
                *action_head = gpu.load(graph, options)?
            }
        }
        self.sampler = sampler;
        Ok(())
    }

    /// One control step with noise from the policy's seeded generator (which advances only when the step
    /// succeeds, so a rejected observation does not shift the noise of the steps after it).
    pub fn act(&mut self, obs: &Observation) -> Result<ActionChunk> {
        let h = &self.config.action_head;
        let mut rng = self.rng.clone();
        let noise = Tensor::randn([self.sampler.noise_slices(), 1, h.chunk_len, h.action_dim], 1.0, &mut rng);
        let chunk = self.act_with_noise(obs, &noise)?;
        self.rng = rng;
        Ok(chunk)
    }

    /// One control step with the caller's noise, [sampler.noise_slices(), 1, chunk_len, action_dim] (parity tests
    /// inject the noise of a PyTorch run this way).
    pub fn act_with_noise(&mut self, obs: &Observation, noise: &Tensor) -> Result<ActionChunk> {
        let horizon = self.config.obs_horizon;
        let t0 = Instant::now();
        let mut trackers = self.trackers.clone();
        let step = self.prepare(obs, &mut trackers)?;
        self.input_executable(&step.key)?;
        let state = self.normalized_state(obs)?;
        let t1 = Instant::now();
        let states: Vec<&[f32]> = window(&self.states, &state, horizon).into_iter().map(|s| &s[..]).collect();
        let proprio = Tensor::new([1, self.config.action_head.proprio_dim], states.concat())?;
        let cameras = step.segmented.clone();
        // The input stage's time is the segmenter's where it segments, else preprocessing's.
        let split = |stage: Duration, host: Duration| {
            if cameras.is_empty() {
                (Duration::ZERO, host + stage)
            } else {
                (stage, host)
            }
        };
        let (out, segmented, timings, stats) = match &mut self.engine {
            Engine::Cpu { perception, action_head, features, inputs } => {
                let mut out = inputs.get_mut(&step.key).expect("built above").run(&step.inputs)?;
                let segmented = out.split_off(3);
                let t2 = Instant::now();
                let (segment, preprocess) = split(t2 - t1, t1 - t0);
                let f_sem = perception.run(&out)?.remove(0).data;
                check_finite("perception", &f_sem)?;
                let t3 = Instant::now();
                let memory: Vec<&[f32]> = window(features, &f_sem, horizon).into_iter().map(|f| &f[..]).collect();
                let h = &self.config.action_head;
                let memory = Tensor::new([1, h.cameras * h.tokens_per_camera, h.feature_dim], memory.concat())?;
                let out = action_head.run(&[memory, proprio, noise.clone()])?.remove(0);
                check_finite("action_head", &out.data)?;
                let t4 = Instant::now();
                advance(features, f_sem, horizon);
                let timings = StageTimings { segment, preprocess, perception: t3 - t2, action_head: t4 - t3 };
                (out.data, segmented, timings, StepStats::default())
            }
            Engine::Gpu { perception, action_head, ring, slots, inputs, .. } => {
                let slot = ring.free_slot(slots.make_contiguous());
                let memory: Vec<usize> = window(slots, &slot, horizon).into_iter().copied().collect();
                let head_inputs = [proprio, noise.clone()];
                let stage = (&inputs[&step.key], &step.inputs[..]);
                let out = ring.step(stage, perception, action_head, slot, &memory, &head_inputs)?;
                // Perception's F_sem is not read back: a non-finite value there shows in the chunk.
                check_finite("input stage, perception and action_head (one GPU submission)", &out.chunk)?;
                advance(slots, slot, horizon);
                let wall = t1.elapsed();
                let [stage, perception, _] = out.device_times.unwrap_or_default().map(|t| t.min(wall));
                let head = wall.saturating_sub(stage + perception);
                let (segment, preprocess) = split(stage, t1 - t0);
                let timings = StageTimings { segment, preprocess, perception, action_head: head };
                (out.chunk, out.segmented, timings, out.stats)
            }
        };
        // A finite network output can still overflow when unnormalised (an output of 1e35 times a range of 2).
        let actions = self.config.normalization.action.unnormalize(&out);
        check_finite("unnormalised actions", &actions)?;
        let objects = record_choices(obs, &cameras, segmented, &mut trackers)?;
        // Nothing below can fail: the history and the trackers take the new step only once it has succeeded.
        advance(&mut self.states, state, horizon);
        self.trackers = trackers;
        self.timings = timings;
        self.stats = stats;
        let c = &self.config;
        let h = &c.action_head;
        let (chunk_len, action_dim, execute) = (h.chunk_len, h.action_dim, c.execute_rows());
        Ok(ActionChunk { actions, chunk_len, action_dim, execute, objects })
    }

    /// Checks an observation and makes its input stage's key and inputs ([`input_graph`]): the frames, the mask
    /// images composed on the host of the masks given, and for the cameras whose observation carries prompts or
    /// asks for tracking the segmenter's (their trackers, started on prompts, in `trackers`).
    fn prepare(&self, obs: &Observation, trackers: &mut [Tracker]) -> Result<PreparedStep> {
        let c = &self.config;
        if obs.cameras.len() != c.cameras.len() {
            return Err(Error::Input {
                name: "observation.cameras".into(),
                msg: format!(
                    "{} cameras given, the policy takes {} ({:?})",
                    obs.cameras.len(),
                    c.cameras.len(),
                    c.cameras
                ),
            });
        }
        if obs.state.len() != c.state_dim {
            return Err(Error::Input {
                name: "observation.state".into(),
                msg: format!("{} values given, the policy takes state_dim = {}", obs.state.len(), c.state_dim),
            });
        }
        if let Some(i) = obs.state.iter().position(|v| !v.is_finite()) {
            return Err(Error::Input {
                name: "observation.state".into(),
                msg: format!("element {i} is {}", obs.state[i]),
            });
        }
        let segmented = self.start_tracking(obs, trackers)?;
        let lr = c.perception.vit.image_size;
        let (mut frames, mut given_data) = (Vec::new(), Vec::new());
        for (i, (name, cam)) in c.cameras.iter().zip(&obs.cameras).enumerate() {
            preprocess::check_frame(name, &cam.frame, &self.budget)?;
            frames.push(frame_tensor(&cam.frame));
            if composed_on_device(c, &segmented, i) {
                continue;
            }
            let masks = if segmented.contains(&i) { &Masks::Objects(Vec::new()) } else { &cam.masks };
            if let Masks::Objects(objects) = masks {
                if objects.len() > self.budget.max_masks {
                    return Err(Error::Input {
                        name: format!("{name}.masks"),
                        msg: format!(
                            "{} masks given, more than max_masks {} (Budget)",
                            objects.len(),
                            self.budget.max_masks
                        ),
                    });
                }
            }
            let mask = preprocess::compose_mask(name, &cam.frame, masks, c.mask_style)?;
            preprocess::push_clip_tensor(&mask, lr, &mut given_data);
        }
        let sizes = obs.cameras.iter().map(|cam| (cam.frame.width() as usize, cam.frame.height() as usize)).collect();
        let given = given_data.len() / (3 * lr * lr);
        let given = (given > 0).then(|| Tensor::new([given, 3, lr, lr], given_data)).transpose()?;
        let mut inputs = Vec::new();
        let mut key = InputKey { frames: sizes, segmented: Vec::new() };
        if let Some(segmenter) = self.segmenter.as_ref().filter(|_| !segmented.is_empty()) {
            let prompts: Vec<Vec<Prompt>> = segmented.iter().map(|&i| trackers[i].next_prompts()).collect();
            let framed: Vec<FramePrompts> =
                segmented.iter().zip(&prompts).map(|(&i, p)| (&obs.cameras[i].frame, &p[..])).collect();
            key.segmented = segmented.iter().copied().zip(frame_shapes(&framed)).collect();
            inputs.push(segmenter.prompt_tokens(&framed)?);
        }
        for (i, frame) in frames.into_iter().enumerate() {
            inputs.push(frame);
            if segmented.contains(&i) {
                let frame = &obs.cameras[i].frame;
                let (w, h) = frame.dimensions();
                let thresholds = trackers[i].thresholds();
                let fallbacks = trackers[i].fallbacks(w, h);
                let fallback_data = fallbacks.iter().flat_map(|m| m.as_raw().iter().map(|&v| (v > 0) as u8 as f32));
                let objects = thresholds.len();
                inputs.push(Tensor::new([objects, 1], thresholds)?);
                inputs.push(Tensor::new([objects, 1, h as usize, w as usize], fallback_data.collect())?);
            }
        }
        inputs.extend(given);
        Ok(PreparedStep { key, inputs, segmented })
    }

    /// Builds the input stage's executable for `key` on the policy's backend, once.
    fn input_executable(&mut self, key: &InputKey) -> Result<()> {
        let built = match &self.engine {
            Engine::Cpu { inputs, .. } => inputs.contains_key(key),
            Engine::Gpu { inputs, .. } => inputs.contains_key(key),
        };
        if built {
            return Ok(());
        }
        let graph = input_graph(&self.config, self.segmenter.as_ref(), key)?;
        check_activations("input stage", &graph, &self.budget)?;
        match &mut self.engine {
            Engine::Cpu { inputs, perception, .. } => {
                // The segmenter's GEMMs at the policy's precision, as on the GPU.
                let exe = CpuExecutable::with_precision(graph, perception.precision())?;
                insert_bounded(inputs, key.clone(), exe)
            }
            Engine::Gpu { gpu, inputs, perception, .. } => {
                let options = GpuOptions { precision: perception.precision(), ..Default::default() };
                insert_bounded(inputs, key.clone(), gpu.load(graph, options)?);
            }
        }
        Ok(())
    }

    /// The cameras whose observation carries prompts or asks for tracking, after checking them; a camera with
    /// prompts starts its tracker in `trackers`.
    fn start_tracking(&self, obs: &Observation, trackers: &mut [Tracker]) -> Result<Vec<usize>> {
        let mut segmented = Vec::new();
        for (i, (cam, name)) in obs.cameras.iter().zip(&self.config.cameras).enumerate() {
            let prompts = match &cam.masks {
                Masks::Prompts(p) => Some(p),
                Masks::Track => None,
                Masks::Objects(_) | Masks::Image(_) => continue,
            };
            let input = |msg: String| Error::Input { name: format!("{name}.masks"), msg };
            if self.segmenter.is_none() {
                return Err(input(format!(
                    "prompts and tracking need a segmenter ({SEGMENTER_CONFIG_FILE} in the policy's directory), and \
                     this policy has none: give masks"
                )));
            }
            preprocess::check_frame(name, &cam.frame, &self.budget)?;
            let tracker = &mut trackers[i];
            match prompts {
                Some(p) if p.is_empty() || p.len() > self.budget.max_masks.min(MAX_OBJECTS) => {
                    return Err(input(format!(
                        "give 1 to {} prompts, got {}",
                        self.budget.max_masks.min(MAX_OBJECTS),
                        p.len()
                    )))
                }
                Some(p) => {
                    for (k, prompt) in p.iter().enumerate() {
                        prompt
                            .check(cam.frame.width(), cam.frame.height())
                            .map_err(|msg| Error::Input { name: format!("{name}.prompts[{k}]"), msg })?;
                    }
                    tracker.start(p)
                }
                None if tracker.objects() == 0 => {
                    return Err(input(
                        "nothing is tracked in this camera: give its prompts at the episode's first step".into(),
                    ))
                }
                None => {}
            }
            segmented.push(i);
        }
        Ok(segmented)
    }

    /// Where one control step's time goes: every dispatch (GPU) or op (CPU) of the input stage (with the
    /// segmenter when a camera brings prompts or asks for tracking), of perception, then of the action head (on a
    /// history of this observation alone), with its time. The policy's history, trackers and noise generator are
    /// left as they were.
    pub fn profile(&mut self, obs: &Observation) -> Result<[Vec<DispatchTime>; 3]> {
        let step = self.prepare(obs, &mut self.trackers.clone())?;
        self.input_executable(&step.key)?;
        let state = self.normalized_state(obs)?;
        let horizon = self.config.obs_horizon;
        let h = &self.config.action_head;
        let proprio = Tensor::new([1, h.proprio_dim], state.repeat(horizon))?;
        let noise = Tensor::randn([self.sampler.noise_slices(), 1, h.chunk_len, h.action_dim], 1.0, &mut Rng::new(0));
        let (stage, perception, action_head): (&mut dyn Executable, &mut dyn Executable, &mut dyn Executable) =
            match &mut self.engine {
                Engine::Cpu { perception, action_head, inputs, .. } => {
                    (inputs.get_mut(&step.key).expect("built"), perception, action_head)
                }
                Engine::Gpu { perception, action_head, inputs, .. } => {
                    (inputs.get_mut(&step.key).expect("built"), perception, action_head)
                }
            };
        let stage_times = stage.profile(&step.inputs)?;
        let mut inputs = stage.run(&step.inputs)?;
        inputs.truncate(3);
        let times = perception.profile(&inputs)?;
        let f_sem = perception.run(&inputs)?.remove(0);
        check_finite("perception", &f_sem.data)?;
        let memory = Tensor::new([1, h.cameras * h.tokens_per_camera, h.feature_dim], f_sem.data.repeat(horizon))?;
        let head = action_head.profile(&[memory, proprio, noise])?;
        Ok([stage_times, times, head])
    }

    /// The state mapped to [-1, 1] by the policy's limits. A state that lands past [`MAX_NORMALIZED_STATE`]
    /// there (1e38 against a range of 1) is refused as the input it is, instead of surfacing as the network's NaN.
    fn normalized_state(&self, obs: &Observation) -> Result<Vec<f32>> {
        let state = self.config.normalization.state.normalize(&obs.state);
        match state.iter().position(|v| !(v.abs() <= MAX_NORMALIZED_STATE)) {
            None => Ok(state),
            Some(i) => Err(Error::Input {
                name: "observation.state".into(),
                msg: format!(
                    "element {i} is {}, which the policy's limits [{}, {}] map to {}",
                    obs.state[i],
                    self.config.normalization.state.min[i],
                    self.config.normalization.state.max[i],
                    state[i]
                ),
            }),
        }
    }

    /// The perception graph's inputs for one observation whose cameras all bring their masks, after checking it:
    /// low-res frames, mask images and high-res frames, each [cameras, 3, side, side], CLIP-normalised; the input
    /// stage's graph run on the CPU backend, whatever the policy's backend.
    pub fn preprocess(&self, obs: &Observation) -> Result<(Tensor, Tensor, Tensor)> {
        if let Some(cam) = obs
            .cameras
            .iter()
            .zip(&self.config.cameras)
            .find_map(|(c, name)| matches!(c.masks, Masks::Prompts(_) | Masks::Track).then_some(name))
        {
            return Err(Error::Input {
                name: format!("{cam}.masks"),
                msg: "prompts and tracking are resolved by a step (act), not by preprocess".into(),
            });
        }
        let step = self.prepare(obs, &mut self.trackers.clone())?;
        let mut out = CpuExecutable::new(input_graph(&self.config, None, &step.key)?)?.run(&step.inputs)?.into_iter();
        let mut next = || out.next().expect("the input stage's first three outputs");
        Ok((next(), next(), next()))
    }

    /// Destroys the GPU device under the policy, as a driver reset would; for tests of device loss.
    #[doc(hidden)]
    pub fn simulate_device_loss(&self) {
        if let Engine::Gpu { gpu, .. } = &self.engine {
            gpu.device.destroy();
        }
    }
}

/// Whether a camera's mask image is composed in the input stage: a segmented camera's, unless the style ignores the
/// masks. The host composes the others.
fn composed_on_device(config: &PolicyConfig, segmented: &[usize], camera: usize) -> bool {
    segmented.contains(&camera) && config.mask_style != MaskStyle::None
}

/// A step's input stage: from the frames as they come to perception's three inputs, and for the cameras it segments
/// the segmenter, the tracker's choice for each ([`declare_choice`]) and their mask images. Inputs: the segmenter's
/// prompt tokens where it segments; per camera its frame [3, h, w] (0..1), and for a segmented camera then its
/// thresholds [objects, 1] and fallbacks [objects, 1, h, w] ([`Tracker::thresholds`], [`Tracker::fallbacks`]);
/// then the mask images composed on the host, if any. Outputs: every camera's frame at the low resolution, its mask
/// image, its frame at the high resolution (each [cameras, 3, side, side], CLIP-normalised), then per segmented
/// camera its grown masks, choices and IoUs.
fn input_graph(config: &PolicyConfig, segmenter: Option<&Segmenter>, key: &InputKey) -> Result<Graph> {
    let mut g = Graph::new();
    let objects = key.segmented.iter().map(|c| c.1.objects).sum::<usize>();
    let segmenter = match (segmenter, objects) {
        (_, 0) => None,
        (Some(s), _) => Some(s),
        (None, _) => {
            let msg = "a camera to segment, and no segmenter".into();
            return Err(Error::Config { field: "segmenter".into(), msg });
        }
    };
    let prompts = segmenter.map(|s| g.input("prompts", [objects, 2, s.config().decoder.embed_dim])).transpose()?;
    let (mut frames, mut segmented) = (Vec::new(), Vec::new());
    for (cam, &(width, height)) in key.frames.iter().enumerate() {
        let name = &config.cameras[cam];
        let frame = g.input(&format!("{name}.frame"), [3, height, width])?;
        frames.push(frame);
        if let Some(&(_, f)) = key.segmented.iter().find(|s| s.0 == cam) {
            let thresholds = g.input(&format!("{name}.thresholds"), [f.objects, 1])?;
            let fallbacks = g.input(&format!("{name}.fallbacks"), [f.objects, 1, f.height, f.width])?;
            segmented.push((cam, (frame, f), thresholds, fallbacks));
        }
    }
    let side = config.perception.vit.image_size;
    let mut composed = vec![None; config.cameras.len()];
    let mut results = Vec::new();
    if let (Some(segmenter), Some(prompts)) = (segmenter, prompts) {
        let framed: Vec<(TensorId, FrameShape)> = segmented.iter().map(|c| c.1).collect();
        let found = segmenter.declare(&mut g, &framed, prompts)?;
        let grow = segmenter.config().tracking.grow_masks;
        for ((cam, (frame, _), thresholds, fallbacks), (logits, iou)) in segmented.into_iter().zip(found) {
            let (grown, taken, shown) = declare_choice(&mut g, logits, iou, thresholds, fallbacks, grow)?;
            results.extend([grown, taken, iou]);
            // None where the style ignores the masks: then the host composes (black) images, as for the others.
            composed[cam] = preprocess::declare_mask_image(&mut g, config.mask_style, frame, shown, side)?;
        }
    }
    let given = composed.iter().filter(|c| c.is_none()).count();
    let given = (given > 0).then(|| g.input("given_mask_images", [given, 3, side, side])).transpose()?;
    g.set_scope("frames");
    let [lr, hr] = preprocess::declare_clip_images(&mut g, &frames, [side, config.perception.hr_image_size])?;
    let mut next = 0; // the next camera's image among those given
    let mut images = Vec::with_capacity(composed.len());
    for c in composed {
        let image = match (c, given) {
            (Some(image), _) => image,
            (None, Some(given)) => {
                next += 1;
                g.slice(given, 0, next - 1, next)?
            }
            (None, None) => {
                let msg = "a camera's mask image is neither composed nor given".into();
                return Err(Error::Config { field: "input stage".into(), msg });
            }
        };
        images.push(image);
    }
    let images = match given {
        Some(given) if next == images.len() => given, // every mask image given: passed through, no copy
        _ => g.concat(&images, 0)?,
    };
    for out in [lr, images, hr].into_iter().chain(results) {
        g.output(out);
    }
    Ok(g)
}

/// The trackers' part of a step once it has succeeded: each of the segmented `cameras`' objects from the stage's
/// outputs (grown masks, choices and IoUs by camera), recorded in `trackers`; empty for the other cameras.
fn record_choices(
    obs: &Observation,
    cameras: &[usize],
    outputs: Vec<Tensor>,
    trackers: &mut [Tracker],
) -> Result<Vec<Vec<TrackedObject>>> {
    let mut objects = vec![Vec::new(); obs.cameras.len()];
    for (&i, out) in cameras.iter().zip(outputs.chunks_exact(3)) {
        let frame = &obs.cameras[i].frame;
        let (w, h) = frame.dimensions();
        let (grown, taken, iou) = (&out[0], &out[1], &out[2]);
        let pixels = (w * h) as usize;
        let found = (0..taken.data.len())
            .map(|k| {
                let on = grown.data[k * pixels..][..pixels].iter().map(|&v| if v > 0.5 { 255 } else { 0 }).collect();
                let mask = GrayImage::from_raw(w, h, on).expect("the frame's size");
                (mask, iou.data[k], taken.data[k] > 0.5)
            })
            .collect();
        objects[i] = trackers[i].record(frame, found)?;
    }
    Ok(objects)
}

/// The graph's intermediates, after the planner's reuse, against `budget.max_activation_bytes`.
fn check_activations(name: &str, graph: &Graph, budget: &Budget) -> Result<()> {
    let limits = crate::graph::planner::PlanLimits { max_binding_bytes: u64::MAX, offset_alignment: 4, elem_bytes: 4 };
    let plan = crate::graph::planner::plan(graph, limits)?;
    if plan.arena_bytes > budget.max_activation_bytes {
        return Err(Error::Config {
            field: name.into(),
            msg: format!(
                "one run needs {} bytes of activations, more than max_activation_bytes {} (Budget)",
                plan.arena_bytes, budget.max_activation_bytes
            ),
        });
    }
    Ok(())
}

fn check_finite(stage: &str, data: &[f32]) -> Result<()> {
    match data.iter().position(|v| !v.is_finite()) {
        None => Ok(()),
        Some(i) => Err(Error::NonFinite { stage: stage.to_string(), index: i, value: data[i] }),
    }
}

/// The directory's segmenter, if it has one, on the engine's device.
fn load_segmenter(dir: &Path, engine: &Engine, budget: &Budget) -> Result<Option<Segmenter>> {
    let config_path = dir.join(SEGMENTER_CONFIG_FILE);
    if !config_path.exists() {
        return Ok(None);
    }
    let policy_err = |msg: String| Error::Policy { path: config_path.display().to_string(), problems: vec![msg] };
    let bytes = read_capped(&config_path, budget.max_config_bytes).map_err(policy_err)?;
    let cfg: SegmenterConfig = serde_json::from_slice(&bytes).map_err(|e| policy_err(e.to_string()))?;
    let weights = WeightFile::open_with(dir.join(SEGMENTER_WEIGHTS_FILE), budget)?;
    // On the policy's device, at its precision.
    let (gpu, precision) = match engine {
        Engine::Gpu { gpu, perception, .. } => (Some(gpu.clone()), perception.precision()),
        Engine::Cpu { .. } => (None, Precision::F32),
    };
    Segmenter::on(cfg, weights, gpu, precision).map(Some)
}

/// The GPU `backend` asks for, or None for the CPU backend (what `Auto` chose, with a logged note saying why).
pub(crate) fn open_gpu(backend: BackendChoice) -> Result<Option<Gpu>> {
    Ok(match backend {
        BackendChoice::Cpu => None,
        BackendChoice::Gpu(choice) => Some(Gpu::new(choice)?),
        BackendChoice::Auto => match Gpu::auto()? {
            AutoChoice::Gpu(gpu) => Some(gpu),
            AutoChoice::Cpu { reason } => {
                log::info!("{reason}; running on the CPU backend");
                None
            }
        },
    })
}

/// The storage precision of the policy's graphs on `gpu`: a forced one ([`Precision::forced`]), which the device
/// must support, else the config's `gpu_precision` where the device supports it, else f32 with a logged note (so a
/// config asking for f16 still runs on an adapter without SHADER_F16).
fn gpu_precision(config: &PolicyConfig, gpu: &Gpu) -> Result<Precision> {
    if let Some(forced) = Precision::forced()? {
        return Ok(forced); // the load names the missing feature, if any
    }
    let wanted = config.gpu_precision;
    if gpu.supports(wanted) {
        return Ok(wanted);
    }
    log::warn!("{} lacks SHADER_F16: the policy's gpu_precision {wanted} falls back to f32", gpu.info().name);
    Ok(Precision::F32)
}

/// The precision of the policy's GEMMs on the CPU backend: a forced one ([`CpuPrecision::forced`], which fails on a
/// CPU that cannot run it), else the config's `cpu_precision` where this CPU runs it, else f32 with a logged note.
fn cpu_precision(config: &PolicyConfig) -> Result<CpuPrecision> {
    if let Some(forced) = CpuPrecision::forced()? {
        return Ok(forced);
    }
    let wanted = config.cpu_precision;
    if wanted.runs_here() {
        return Ok(wanted);
    }
    log::warn!("this CPU lacks AVX512-BF16: the policy's cpu_precision {wanted} falls back to f32");
    Ok(CpuPrecision::F32)
}

fn open_engine(config: &PolicyConfig, backend: BackendChoice, perception: Graph, action_head: Graph) -> Result<Engine> {
    let Some(gpu) = open_gpu(backend)? else {
        let precision = cpu_precision(config)?;
        let perception = CpuExecutable::with_precision(perception, precision)?;
        let action_head = CpuExecutable::with_precision(action_head, precision)?;
        return Ok(Engine::Cpu { perception, action_head, features: VecDeque::new(), inputs: HashMap::new() });
    };
    let options = GpuOptions { precision: gpu_precision(config, &gpu)?, ..Default::default() };
    let perception = gpu.load(perception, options.clone())?;
    let action_head = gpu.load(action_head, options)?;
    let slot_bytes = perception.output_range(0).2;
    let chunk_bytes = action_head.output_range(0).2;
    let ring = FeatureRing::new(&gpu, slot_bytes, config.obs_horizon, chunk_bytes)?;
    Ok(Engine::Gpu { gpu, perception, action_head, ring, slots: VecDeque::new(), inputs: HashMap::new() })
}

fn perception_graph(config: &PolicyConfig, weights: &WeightFile) -> Result<Graph> {
    let p = &config.perception;
    let cams = config.cameras.len();
    let mut g = Graph::new();
    let lr = g.input("lr_frames", [cams, 3, p.vit.image_size, p.vit.image_size])?;
    let masks = g.input("mask_images", [cams, 3, p.vit.image_size, p.vit.image_size])?;
    let hr = g.input("hr_frames", [cams, 3, p.hr_image_size, p.hr_image_size])?;
    let model = weights.read("perception.", |r| Perception::declare(&mut g, p, r))?;
    let f_sem = model.forward(&mut g, lr, masks, hr)?;
    g.output(f_sem);
    Ok(g)
}

/// The network a sampler runs: its weight prefix and config.
fn network_for(config: &PolicyConfig, weights: &WeightFile, sampler: &Sampler) -> Result<(&'static str, DitConfig)> {
    let main = &config.action_head;
    if sampler.needs_student() == main.student {
        return Ok(("action_head.", main.clone()));
    }
    if !sampler.needs_student() && weights.keys().any(|k| k.starts_with("teacher.")) {
        return Ok(("teacher.", DitConfig { student: false, ..main.clone() }));
    }
    Err(Error::Config {
        field: "sampler".into(),
        msg: format!(
            "sampler `{}` needs {}, and {} has none",
            sampler.name(),
            if sampler.needs_student() { "a CTM student network" } else { "a teacher network (`teacher.*`)" },
            weights.name
        ),
    })
}

fn action_head_graph(config: &PolicyConfig, weights: &WeightFile, sampler: &Sampler) -> Result<Graph> {
    let (prefix, cfg) = network_for(config, weights, sampler)?;
    ActionHead::build(&cfg, sampler, 1, weights, prefix)
}

/// Both graphs, or every weight problem of the directory at once: each network's missing, mis-shaped or
/// unexpected tensors, and keys that belong to no network.
fn build_checked(config: &PolicyConfig, weights: &WeightFile, sampler: &Sampler) -> Result<(Graph, Graph)> {
    // Weight problems of every network are gathered into one error; any other error (a size past the budget, a
    // config the builders refuse) is the config's and is returned as it is.
    let mut problems = Vec::new();
    let mut collect = |r: Result<Graph>| match r {
        Ok(g) => Ok(Some(g)),
        Err(Error::Weights { problems: p, .. }) => {
            problems.extend(p);
            Ok(None)
        }
        Err(e) => Err(e),
    };
    let perception = collect(perception_graph(config, weights))?;
    let action_head = collect(action_head_graph(config, weights, sampler))?;
    // A teacher beside the configured network is checked now, not when a benchmark first asks for it.
    if config.action_head.student && weights.keys().any(|k| k.starts_with("teacher.")) {
        let teacher = DitConfig { student: false, ..config.action_head.clone() };
        collect(ActionHead::build_single_eval(&teacher, 1, weights, "teacher.", 1.0, None, MemoryForm::Projected))?;
    }
    for key in weights.keys().filter(|k| !PREFIXES.iter().any(|p| k.starts_with(p))) {
        problems.push(format!("unexpected `{key}`: keys start with one of {PREFIXES:?}"));
    }
    match (perception, action_head) {
        (Some(p), Some(a)) if problems.is_empty() => Ok((p, a)),
        _ => Err(Error::Weights { file: weights.name.clone(), problems }),
    }
}
