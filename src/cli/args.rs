//! The command line's grammar (clap derive): every subcommand, its options, their types and defaults. Each command's
//! `--help` is generated from the doc comments here.

use clap::{Args, Parser, Subcommand};
use imitdiff::BackendChoice;
use std::path::{Path, PathBuf};

const BACKENDS: &str =
    "Backends: auto (the best hardware GPU, else the CPU; never a software adapter such as lavapipe \
                        unless IMITDIFF_ADAPTER names it), cpu, gpu (the best adapter, software ones included), \
                        gpu:NAME (a substring of an adapter's name, or its index in `imitdiff info`).";

#[derive(Parser)]
#[command(
    name = "imitdiff",
    version,
    about = "Run the ImitDiff visuomotor diffusion policy on any GPU (wgpu/WGSL) or on the CPU",
    after_help = "Environment:\n  IMITDIFF_POLICY   the policy directory when --policy is not given\n  \
                  IMITDIFF_ADAPTER  the GPU adapter to use: a substring of its name (llvmpipe, nvidia) or its index\n  \
                  WGPU_BACKEND      the wgpu backends to open adapters through: vulkan, metal, dx12 or gl"
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand)]
pub enum Command {
    /// The shipped policy on its sample observation: prints the action chunk and the stage timings, writes a picture.
    Demo(DemoArgs),
    /// One observation in, the action chunk out as JSON on stdout.
    Run(RunArgs),
    /// Per-stage and per-sampler timings on each backend, as a table or (--json) one JSON object.
    Bench(BenchArgs),
    /// List the GPU adapters, what `auto` and `gpu` pick and why, and the limits requested.
    Info,
    /// Run a small graph on the CPU and the GPU and compare every op.
    Selftest,
    /// Print a shell completion script (for example `imitdiff completions bash > ~/.local/share/bash-completion/completions/imitdiff`).
    Completions {
        #[arg(value_enum)]
        shell: clap_complete::Shell,
    },
}

/// Options every command that loads a policy shares.
#[derive(Args)]
pub struct PolicyArgs {
    /// Policy directory (config.json + model.safetensors); defaults to the shipped demo policy.
    #[arg(long, value_name = "DIR", env = "IMITDIFF_POLICY")]
    pub policy: Option<PathBuf>,
    /// Where the policy runs.
    #[arg(long, value_name = "BACKEND", default_value = "auto", value_parser = parse_backend, long_help = BACKENDS)]
    pub backend: BackendChoice,
    /// Seed of the sampler's noise (the same seed gives the same chunk on the same backend).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

#[derive(Args)]
pub struct DemoArgs {
    #[command(flatten)]
    pub policy: PolicyArgs,
    /// Observation JSON (as weights/demo/sample/observation.json); defaults to the policy's sample.
    #[arg(long, value_name = "FILE.json")]
    pub obs: Option<PathBuf>,
    /// The picture to write: the views with their masks, the predicted path and the timings.
    #[arg(long, value_name = "FILE.png", default_value = "demo.png")]
    pub out: PathBuf,
    /// Segment this camera's task objects from boxes instead of the observation's masks (a policy directory with
    /// segmenter.json); repeat per object. The picture shows the masks the segmenter found.
    #[arg(long = "box", value_name = "CAMERA=X0,Y0,X1,Y1", allow_hyphen_values = true)]
    pub boxes: Vec<String>,
    /// As --box, with one point on each object (its pixel's column and row) instead of a box.
    #[arg(long = "point", value_name = "CAMERA=X,Y", allow_hyphen_values = true)]
    pub points: Vec<String>,
}

#[derive(Args)]
#[command(
    after_help = "Give either --obs, or --image for every camera (with --mask, --mask-image or --box) and --state."
)]
pub struct RunArgs {
    #[command(flatten)]
    pub policy: PolicyArgs,
    /// Observation JSON (as weights/demo/sample/observation.json; paths in it are relative to the file).
    #[arg(long, value_name = "FILE.json", conflicts_with_all = ["image", "mask", "mask_image", "boxes", "points", "state"])]
    pub obs: Option<PathBuf>,
    /// A camera's frame (PNG), once per camera.
    #[arg(long, value_name = "CAMERA=FILE", required_unless_present = "obs")]
    pub image: Vec<String>,
    /// One task object's mask (any non-zero pixel is the object); repeat per object, in the policy's order.
    #[arg(long, value_name = "CAMERA=FILE")]
    pub mask: Vec<String>,
    /// A prepared RGB mask image (objects in the palette's colours) instead of per-object masks.
    #[arg(long, value_name = "CAMERA=FILE")]
    pub mask_image: Vec<String>,
    /// Instead of masks: one task object's box in the frame's pixels, segmented by the policy's segmenter (a
    /// policy directory with segmenter.json); repeat per object, in the policy's order.
    #[arg(long = "box", value_name = "CAMERA=X0,Y0,X1,Y1", allow_hyphen_values = true)]
    pub boxes: Vec<String>,
    /// As --box, with one point on each object (its pixel's column and row) instead of a box.
    #[arg(long = "point", value_name = "CAMERA=X,Y", allow_hyphen_values = true)]
    pub points: Vec<String>,
    /// Write the masks the segmenter found to DIR/CAMERA-K.png.
    #[arg(long, value_name = "DIR")]
    pub save_masks: Option<PathBuf>,
    /// The proprioceptive state, comma-separated.
    #[arg(long, value_name = "V1,V2,...", required_unless_present = "obs", allow_hyphen_values = true)]
    pub state: Option<String>,
}

#[derive(Args)]
pub struct BenchArgs {
    /// Policy directory; defaults to the shipped demo policy.
    #[arg(long, value_name = "DIR", env = "IMITDIFF_POLICY")]
    pub policy: Option<PathBuf>,
    /// Observation JSON; defaults to the policy's sample, else random frames of its sizes.
    #[arg(long, value_name = "FILE.json")]
    pub obs: Option<PathBuf>,
    /// `all` (the CPU and the best GPU adapter, software ones included), or backends separated by commas: auto,
    /// cpu, gpu, gpu:NAME (see `imitdiff run --help`).
    #[arg(long, value_name = "all|BACKEND[,BACKEND]", default_value = "all", value_parser = parse_backends)]
    pub backend: Backends,
    /// Timed control steps per figure (the median is reported).
    #[arg(long, default_value_t = 10, value_parser = clap::value_parser!(u64).range(1..))]
    pub iters: u64,
    /// Untimed control steps before the timed ones.
    #[arg(long, default_value_t = 2)]
    pub warmup: u64,
    /// One JSON object on stdout instead of tables.
    #[arg(long)]
    pub json: bool,
    /// One control step's device time per kernel and stage on each backend, instead of the stage timings.
    #[arg(long, conflicts_with = "kernels")]
    pub profile: bool,
    /// Per kernel and shape: GFLOP/s, GB/s and their share of the device's probed peaks (the roofline).
    #[arg(long)]
    pub kernels: bool,
    /// Measure the CPU backend once per SIMD tier, the tiers taking turns in this run: `all` (every tier this CPU
    /// runs) or tiers separated by commas (avx512, avx2, neon, scalar). Without it, the tier in use (IMITDIFF_CPU's
    /// or the detected one).
    #[arg(long, value_name = "all|TIER[,TIER]", value_parser = parse_tiers)]
    #[arg(conflicts_with_all = ["profile", "kernels"])]
    pub cpu_tiers: Option<CpuTiers>,
    /// Measure each GPU backend once per storage precision, taking turns in this run: f32, f16 or f32,f16. Without
    /// it, the policy config's gpu_precision (or IMITDIFF_GPU_PRECISION's, which also applies to --profile and
    /// --kernels).
    #[arg(long, value_name = "PRECISION[,PRECISION]", value_parser = parse_precisions)]
    #[arg(conflicts_with_all = ["profile", "kernels"])]
    pub gpu_precisions: Option<GpuPrecisions>,
    /// Measure the CPU backend once per GEMM precision (at each tier of --cpu-tiers), taking turns in this run: f32,
    /// bf16 or f32,bf16; bf16 needs a CPU with AVX512-BF16. Without it, the policy config's cpu_precision (or
    /// IMITDIFF_CPU_PRECISION's).
    #[arg(long, value_name = "PRECISION[,PRECISION]", value_parser = parse_cpu_precisions)]
    #[arg(conflicts_with_all = ["profile", "kernels"])]
    pub cpu_precisions: Option<CpuPrecisions>,
}

/// `--cpu-precisions`, one value.
#[derive(Clone)]
pub struct CpuPrecisions(pub Vec<imitdiff::CpuPrecision>);

fn parse_cpu_precisions(s: &str) -> Result<CpuPrecisions, String> {
    let precisions: Vec<imitdiff::CpuPrecision> =
        s.split(',').map(|p| p.parse().map_err(|e: imitdiff::Error| e.to_string())).collect::<Result<_, _>>()?;
    match precisions.iter().find(|p| !p.runs_here()) {
        Some(p) => Err(format!("{p} needs a CPU with AVX512-BF16, which this one lacks")),
        None => Ok(CpuPrecisions(precisions)),
    }
}

/// `--gpu-precisions`, one value.
#[derive(Clone)]
pub struct GpuPrecisions(pub Vec<imitdiff::backend::gpu::Precision>);

fn parse_precisions(s: &str) -> Result<GpuPrecisions, String> {
    s.split(',')
        .map(|p| p.parse().map_err(|e: imitdiff::Error| e.to_string()))
        .collect::<Result<_, _>>()
        .map(GpuPrecisions)
}

/// `--cpu-tiers`, one value (a Vec would make clap take the option many times).
#[derive(Clone)]
pub struct CpuTiers(pub Vec<imitdiff::CpuTier>);

fn parse_tiers(s: &str) -> Result<CpuTiers, String> {
    if s == "all" {
        return Ok(CpuTiers(imitdiff::CpuTier::available()));
    }
    s.split(',').map(|t| t.parse().map_err(|e: imitdiff::Error| e.to_string())).collect::<Result<_, _>>().map(CpuTiers)
}

#[derive(Clone)]
pub enum Backends {
    All,
    These(Vec<BackendChoice>),
}

fn parse_backend(s: &str) -> Result<BackendChoice, String> {
    s.parse().map_err(|e: imitdiff::Error| e.to_string())
}

fn parse_backends(s: &str) -> Result<Backends, String> {
    if s == "all" {
        return Ok(Backends::All);
    }
    s.split(',').map(parse_backend).collect::<Result<_, _>>().map(Backends::These)
}

/// The policy directory a command runs: `--policy` (or IMITDIFF_POLICY), else the shipped demo policy wherever this
/// binary can find it: under the working directory, in the checkout this binary was built in (`cargo run`,
/// `cargo install --path .`), or beside the binary in a checkout's target/.
pub fn policy_dir(given: Option<&Path>) -> imitdiff::Result<PathBuf> {
    if let Some(dir) = given {
        return Ok(dir.to_path_buf());
    }
    let mut tried = vec![PathBuf::from("weights/demo"), Path::new(env!("CARGO_MANIFEST_DIR")).join("weights/demo")];
    if let Some(exe_dir) = std::env::current_exe().ok().and_then(|e| e.parent().map(Path::to_path_buf)) {
        tried.extend(exe_dir.ancestors().take(4).map(|d| d.join("weights/demo")));
    }
    if let Some(found) = tried.iter().find(|d| d.join("config.json").is_file()) {
        return Ok(found.clone());
    }
    let list: Vec<String> = tried.iter().map(|d| d.display().to_string()).collect();
    Err(imitdiff::Error::Config {
        field: "--policy".into(),
        msg: format!(
            "no policy given and the shipped demo policy is not in any of {}; pass --policy DIR or set \
             IMITDIFF_POLICY=DIR (the demo policy is weights/demo in the imitdiff checkout)",
            list.join(", ")
        ),
    })
}
