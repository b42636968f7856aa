//! The wgpu backend: adapter selection, the device and its limits. Kernels are in shaders/*.wgsl; how each op
//! becomes dispatches is in `kernels.rs`, and the load-once / run-many executor in `executor.rs`.

mod executor;
mod kernels;
mod precision;
pub mod probe;
mod step;

pub use executor::{GpuExecutable, GpuOptions, Input};
pub use kernels::{
    has_subgroup_variant, is_part, shader_source, KeySplits, MatmulRule, MatmulTiles, SubgroupSizes, BARRIER_FREE_ENV,
    KEY_SPLITS_ENV, LARGE_TILE_GROUPS, PREPENDED, REDUCED, REDUCTIONS, SHADER_FILES, SUBGROUP_EXTENSIONS,
};
pub use precision::{Precision, PRECISION_ENV};
pub use step::{FeatureRing, InputStage, StepOutput, StepStats};

use crate::error::{Error, Result};
use crate::graph::planner::PlanLimits;
use crate::graph::Graph;
use kernels::Kernel;
use std::collections::HashMap;
use std::sync::{Arc, Mutex};

/// Environment variable that overrides adapter selection: a case-insensitive substring of the adapter name
/// (for example `llvmpipe` or `nvidia`), or the index shown by `imitdiff info`.
pub const ADAPTER_ENV: &str = "IMITDIFF_ADAPTER";

/// Which adapter to use.
#[derive(Clone, Debug, Default, PartialEq)]
pub enum AdapterChoice {
    /// The best one, software adapters included: discrete, then integrated, then virtual, then software;
    /// `IMITDIFF_ADAPTER` overrides this. (`BackendChoice::Auto` uses [`Gpu::auto`], which skips software ones.)
    #[default]
    Auto,
    /// The adapter at this index (a number below the adapter count), else the first whose name contains this
    /// (case-insensitive).
    Named(String),
}

/// What the kernels need of a device. Everything else uses WebGPU's defaults, except the storage binding size and
/// buffer size, where the adapter's own maximum is requested so that the planner can use all of it.
pub const REQUIRED: [(&str, u64); 5] = [
    // attention binds q, k, v, mask, out and a second key / value segment
    ("max_storage_buffers_per_shader_stage", 7),
    // attention's two key/value tiles of 16 x 128 floats; the matmul tiles are 8 KiB
    ("max_compute_workgroup_storage_size", 16384),
    ("max_compute_invocations_per_workgroup", 256),
    ("max_compute_workgroup_size_x", 256),
    // the smallest binding the planner can work with (one 2048 x 2048 f32 map)
    ("max_storage_buffer_binding_size", 16 << 20),
];

fn limit_value(l: &wgpu::Limits, name: &str) -> u64 {
    match name {
        "max_storage_buffers_per_shader_stage" => l.max_storage_buffers_per_shader_stage as u64,
        "max_compute_workgroup_storage_size" => l.max_compute_workgroup_storage_size as u64,
        "max_compute_invocations_per_workgroup" => l.max_compute_invocations_per_workgroup as u64,
        "max_compute_workgroup_size_x" => l.max_compute_workgroup_size_x as u64,
        "max_storage_buffer_binding_size" => l.max_storage_buffer_binding_size,
        _ => unreachable!("unknown limit {name}"),
    }
}

/// The limits to request from an adapter that offers `offered`, or the first limit it lacks.
pub fn required_limits(adapter: &str, offered: &wgpu::Limits) -> Result<wgpu::Limits> {
    for (name, needed) in REQUIRED {
        let available = limit_value(offered, name);
        if available < needed {
            return Err(Error::AdapterLimit { adapter: adapter.to_string(), limit: name, needed, available });
        }
    }
    Ok(wgpu::Limits {
        max_storage_buffer_binding_size: offered.max_storage_buffer_binding_size,
        max_buffer_size: offered.max_buffer_size,
        max_storage_buffers_per_shader_stage: offered.max_storage_buffers_per_shader_stage.min(8),
        ..wgpu::Limits::default()
    })
}

fn type_rank(t: wgpu::DeviceType) -> u8 {
    match t {
        wgpu::DeviceType::DiscreteGpu => 0,
        wgpu::DeviceType::IntegratedGpu => 1,
        wgpu::DeviceType::VirtualGpu => 2,
        wgpu::DeviceType::Cpu => 3,
        wgpu::DeviceType::Other => 4,
    }
}

fn backend_rank(b: wgpu::Backend) -> u8 {
    // GL last: its shader compiles are slow and its compute support the narrowest.
    match b {
        wgpu::Backend::Vulkan | wgpu::Backend::Metal | wgpu::Backend::Dx12 => 0,
        _ => 1,
    }
}

fn instance() -> wgpu::Instance {
    wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle_from_env())
}

/// Every adapter wgpu can see, in the order `Auto` ranks them.
pub fn adapters() -> Vec<wgpu::AdapterInfo> {
    ranked_adapters(&instance()).iter().map(|a| a.get_info()).collect()
}

/// Which of the ranked adapters' `names` an `AdapterChoice::Named` picks. A number that is an index is that index,
/// though names hold digits ("LLVM 15.0.6", "RTX 3060"): index 1 must not pick adapter 0 for its "15". Anything
/// else (a number past the last index too) is a case-insensitive part of a name.
fn pick_adapter(names: &[String], want: &str) -> Option<usize> {
    let want = want.trim().to_lowercase();
    match want.parse::<usize>() {
        Ok(index) if index < names.len() => Some(index),
        _ => names.iter().position(|n| n.to_lowercase().contains(&want)),
    }
}

fn ranked_adapters(instance: &wgpu::Instance) -> Vec<wgpu::Adapter> {
    let mut all = pollster::block_on(instance.enumerate_adapters(wgpu::Backends::all()));
    all.sort_by_key(|a| {
        let i = a.get_info();
        (type_rank(i.device_type), backend_rank(i.backend))
    });
    all
}

/// Whether an adapter is a software rasteriser running on the CPU (lavapipe, SwiftShader, WARP): correct, and the
/// way CI runs the kernels, but slower than the CPU backend on the same cores, so `Auto` never picks one.
pub fn is_software(info: &wgpu::AdapterInfo) -> bool {
    info.device_type == wgpu::DeviceType::Cpu
}

/// The adapter named by `IMITDIFF_ADAPTER`, if the variable is set and not blank.
fn adapter_from_env() -> Option<String> {
    std::env::var(ADAPTER_ENV).ok().map(|v| v.trim().to_string()).filter(|v| !v.is_empty())
}

/// What `Auto` settled on: a real GPU, or the CPU backend and why.
pub enum AutoChoice {
    Gpu(Gpu),
    Cpu { reason: String },
}

/// A GPU device, shared by every graph loaded on it.
#[derive(Clone)]
pub struct Gpu {
    pub(crate) device: wgpu::Device,
    pub(crate) queue: wgpu::Queue,
    info: wgpu::AdapterInfo,
    limits: wgpu::Limits,
    features: wgpu::Features,
    /// The optional features the device was opened with.
    enabled: wgpu::Features,
    /// Set by the device-lost callback or an uncaptured error; every later call reports it.
    pub(crate) failure: Arc<Mutex<Option<String>>>,
    /// Every pipeline built on this device, shared by all graphs loaded on it.
    pipelines: Arc<Mutex<PipelineCache>>,
    /// Whether wgpu bounds the kernels' loops ([`LOOP_BOUNDS_ENV`]).
    loop_bounds: bool,
}

/// The environment variable that builds the kernels without wgpu's loop bounding (`off`; `on`, the default, keeps
/// it). wgpu gives every loop a 64-bit counter, so that no loop can run forever (undefined behaviour in the
/// driver's compiler); the counter can also keep a driver from unrolling a kernel's fixed loops (gfx-rs/wgpu#7698).
/// Every loop in shaders/ ends by construction: each is a `for` whose counter runs to a constant, or rises by at
/// most 256 a step to a count the lowering computed from checked shapes (under 2^30 elements, a binding's most), so
/// none wraps. The counters can go; bounds checks stay either way. `off` is for measuring on a GPU
/// (tools/bench/gpu_check.sh) until a card shows which should be the default; on lavapipe the two are level.
pub const LOOP_BOUNDS_ENV: &str = "IMITDIFF_LOOP_BOUNDS";

/// [`LOOP_BOUNDS_ENV`]'s value (unset or empty: on); anything but on or off is an error naming the variable.
fn loop_bounds_from_env() -> Result<bool> {
    match std::env::var(LOOP_BOUNDS_ENV).unwrap_or_default().trim() {
        "" | "on" => Ok(true),
        "off" => Ok(false),
        other => Err(Error::Config { field: LOOP_BOUNDS_ENV.into(), msg: format!("must be on or off, got {other:?}") }),
    }
}

/// Pipelines by kernel, storage precision and reduction (true: by subgroups): each compiles once.
type PipelineCache = HashMap<(Kernel, Precision, bool), wgpu::ComputePipeline>;

impl Gpu {
    /// Picks an adapter (`Auto` honours `IMITDIFF_ADAPTER`) and opens a device with the limits the kernels need.
    pub fn new(choice: AdapterChoice) -> Result<Gpu> {
        let choice = match (choice, adapter_from_env()) {
            (AdapterChoice::Auto, Some(v)) => AdapterChoice::Named(v),
            (c, _) => c,
        };
        let instance = instance();
        let ranked = ranked_adapters(&instance);
        let infos: Vec<wgpu::AdapterInfo> = ranked.iter().map(|a| a.get_info()).collect();
        let names: Vec<String> = infos.iter().map(|i| i.name.clone()).collect();
        let listed: Vec<String> =
            infos.iter().enumerate().map(|(n, i)| format!("[{n}] {} ({:?})", i.name, i.backend)).collect();
        let adapter = match &choice {
            AdapterChoice::Auto => ranked.into_iter().next(),
            AdapterChoice::Named(want) => pick_adapter(&names, want).and_then(|i| ranked.into_iter().nth(i)),
        };
        let adapter = adapter.ok_or_else(|| {
            Error::NoAdapter(match &choice {
                AdapterChoice::Auto => "wgpu found no adapter (on Linux without a GPU, install Mesa's lavapipe: apt-get install mesa-vulkan-drivers libvulkan1)".to_string(),
                AdapterChoice::Named(n) => format!("none matches `{n}`; available: {}", listed.join(", ")),
            })
        })?;
        Self::open(adapter)
    }

    /// What `BackendChoice::Auto` runs on: the adapter `IMITDIFF_ADAPTER` names (software or not; an error if it
    /// cannot be opened, since it was asked for), else the best real GPU that opens (discrete, integrated,
    /// virtual), else the CPU backend with the reason.
    pub fn auto() -> Result<AutoChoice> {
        loop_bounds_from_env()?; // a bad value is the caller's error, not a reason to fall back to the CPU
        if let Some(name) = adapter_from_env() {
            return Gpu::new(AdapterChoice::Named(name)).map(AutoChoice::Gpu);
        }
        let (mut software, mut failed) = (Vec::new(), Vec::new());
        for adapter in ranked_adapters(&instance()) {
            let info = adapter.get_info();
            if is_software(&info) {
                software.push(format!("{} ({:?})", info.name, info.backend));
                continue;
            }
            match Self::open(adapter) {
                Ok(gpu) => return Ok(AutoChoice::Gpu(gpu)),
                Err(e) => failed.push(e.to_string()),
            }
        }
        let mut why = failed;
        if !software.is_empty() {
            why.push(format!(
                "software adapters are not chosen automatically: {} (`--backend gpu` or {ADAPTER_ENV}=NAME uses one)",
                software.join(", ")
            ));
        }
        let reason = if why.is_empty() { "wgpu found no GPU adapter".to_string() } else { why.join("; ") };
        Ok(AutoChoice::Cpu { reason })
    }

    fn open(adapter: wgpu::Adapter) -> Result<Gpu> {
        let loop_bounds = loop_bounds_from_env()?;
        let info = adapter.get_info();
        let limits = required_limits(&info.name, &adapter.limits())?;
        // Optional features, requested where offered: timestamps for `GpuExecutable::profile`, f16 for the f16
        // storage tier, subgroups for the reductions of `kernels::REDUCED` kernels and the subgroup kernels.
        let wanted = wgpu::Features::TIMESTAMP_QUERY | wgpu::Features::SHADER_F16 | wgpu::Features::SUBGROUP;
        let features = adapter.features() & wanted;
        let desc = wgpu::DeviceDescriptor {
            label: Some("imitdiff"),
            required_limits: limits.clone(),
            required_features: features,
            ..Default::default()
        };
        let (device, queue) = pollster::block_on(adapter.request_device(&desc))
            .map_err(|e| Error::Device(format!("{}: request_device failed: {e}", info.name)))?;
        let failure = Arc::new(Mutex::new(None));
        let f = failure.clone();
        device.set_device_lost_callback(move |reason, msg| {
            *f.lock().unwrap_or_else(|p| p.into_inner()) = Some(format!("device lost ({reason:?}): {msg}"));
        });
        // wgpu's default handler panics; errors are caught by error scopes instead, and anything that escapes
        // them is recorded here.
        let f = failure.clone();
        device.on_uncaptured_error(Arc::new(move |e| {
            *f.lock().unwrap_or_else(|p| p.into_inner()) = Some(format!("uncaptured error: {e}"));
        }));
        let features = adapter.features();
        let enabled = device.features();
        Ok(Gpu { device, queue, info, limits, features, enabled, failure, pipelines: Default::default(), loop_bounds })
    }

    pub fn info(&self) -> &wgpu::AdapterInfo {
        &self.info
    }

    /// The adapter's name and wgpu backend, as reports name it: one machine can show the same adapter through
    /// several backends (lavapipe through Vulkan and llvmpipe through OpenGL are both "llvmpipe").
    pub fn label(&self) -> String {
        format!("{}, {:?}", self.info.name, self.info.backend)
    }

    /// The limits requested for (and granted to) the device.
    pub fn limits(&self) -> &wgpu::Limits {
        &self.limits
    }

    /// What the adapter offers; the runtime requires none of these (SHADER_F16 enables the f16 tier, SUBGROUP the
    /// subgroup reductions and kernels).
    pub fn adapter_features(&self) -> wgpu::Features {
        self.features
    }

    /// Whether graphs can be loaded at `precision` on this device (f16 needs SHADER_F16).
    pub fn supports(&self, precision: Precision) -> bool {
        precision == Precision::F32 || self.enabled.contains(wgpu::Features::SHADER_F16)
    }

    /// Whether the device runs subgroup operations (the few-row linear's reduction uses them where it does).
    pub fn has_subgroups(&self) -> bool {
        self.enabled.contains(wgpu::Features::SUBGROUP)
    }

    /// The device's subgroup sizes where it runs the subgroup kernels (matmul_subgroup.wgsl,
    /// attention_subgroup.wgsl, norm_subgroup.wgsl: subgroup operations, in subgroups of 8 threads or more).
    pub fn subgroup_kernel_sizes(&self) -> Option<kernels::SubgroupSizes> {
        let sizes = kernels::SubgroupSizes { min: self.info.subgroup_min_size, max: self.info.subgroup_max_size };
        (self.has_subgroups() && sizes.min >= 8).then_some(sizes)
    }

    /// Whether the device can time dispatches with timestamp queries.
    pub fn has_timestamps(&self) -> bool {
        self.enabled.contains(wgpu::Features::TIMESTAMP_QUERY)
    }

    /// One line naming the adapter, for logs and test output.
    pub fn describe(&self) -> String {
        format!(
            "{} ({:?}, {:?}, driver {} {})",
            self.info.name, self.info.backend, self.info.device_type, self.info.driver, self.info.driver_info
        )
    }

    pub fn plan_limits(&self) -> PlanLimits {
        PlanLimits {
            max_binding_bytes: self.limits.max_storage_buffer_binding_size.min(self.limits.max_buffer_size),
            offset_alignment: self.limits.min_storage_buffer_offset_alignment as u64,
            elem_bytes: 4,
        }
    }

    pub(crate) fn check_alive(&self) -> Result<()> {
        match &*self.failure.lock().unwrap_or_else(|p| p.into_inner()) {
            Some(msg) => Err(Error::Device(format!("{}: {msg}; load the graph again", self.info.name))),
            None => Ok(()),
        }
    }

    /// The pipeline of a kernel at a storage precision, compiled on first use ([`shader_source`]); `subgroups`
    /// picks the subgroup reduction of a `kernels::REDUCED` kernel and adds a file's `SUBGROUP_EXTENSIONS` (the
    /// device must have them).
    pub(crate) fn pipeline(&self, kernel: Kernel, precision: Precision, subgroups: bool) -> wgpu::ComputePipeline {
        let subgroups = subgroups && kernels::has_subgroup_variant(kernel.file);
        let mut cache = self.pipelines.lock().unwrap_or_else(|p| p.into_inner());
        cache
            .entry((kernel, precision, subgroups))
            .or_insert_with(|| {
                let desc = wgpu::ShaderModuleDescriptor {
                    label: Some(kernel.file),
                    source: wgpu::ShaderSource::Wgsl(kernels::shader_source(kernel.file, precision, subgroups).into()),
                };
                let module = if self.loop_bounds {
                    self.device.create_shader_module(desc)
                } else {
                    let checks = wgpu::ShaderRuntimeChecks {
                        force_loop_bounding: false,
                        ..wgpu::ShaderRuntimeChecks::checked()
                    };
                    // SAFETY: every loop in shaders/ ends (LOOP_BOUNDS_ENV); bounds checks are kept.
                    unsafe { self.device.create_shader_module_trusted(desc, checks) }
                };
                self.device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                    label: Some(kernel.entry),
                    layout: None,
                    module: &module,
                    entry_point: Some(kernel.entry),
                    compilation_options: Default::default(),
                    cache: None,
                })
            })
            .clone()
    }

    /// Number of pipelines compiled on this device so far.
    pub fn pipeline_count(&self) -> usize {
        self.pipelines.lock().unwrap_or_else(|p| p.into_inner()).len()
    }

    /// Plans the graph for this device, uploads its weights and builds every pipeline and bind group.
    pub fn load(&self, graph: Graph, options: GpuOptions) -> Result<GpuExecutable> {
        GpuExecutable::new(self, graph, options)
    }
}

#[cfg(test)]
mod tests {
    use super::pick_adapter;

    #[test]
    fn a_number_picks_by_index_and_anything_else_by_name() {
        let names = ["llvmpipe (LLVM 15.0.6, 256 bits)", "llvmpipe (LLVM 15.0.6, 256 bits)", "NVIDIA RTX 3060"]
            .map(String::from);
        assert_eq!(pick_adapter(&names, "1"), Some(1), "not adapter 0 for the 1 in its name");
        assert_eq!(pick_adapter(&names, " 2 "), Some(2));
        assert_eq!(pick_adapter(&names, "7"), None, "past the last index and in no name");
        assert_eq!(pick_adapter(&names, "3060"), Some(2), "past the last index: a part of a name");
        assert_eq!(pick_adapter(&names, "nvidia"), Some(2));
        assert_eq!(pick_adapter(&names, "LLVMpipe"), Some(0));
        assert_eq!(pick_adapter(&names, "gtx"), None);
    }
}
