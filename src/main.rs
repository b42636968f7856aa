//! The `imitdiff` command line: `info`, `selftest`, `run`, `bench`, `demo` (see USAGE).

mod cli;

use imitdiff::backend::gpu::{adapters, AdapterChoice, AutoChoice, ADAPTER_ENV};
use imitdiff::graph::{Activation, Graph};
use imitdiff::{CpuExecutable, Executable, Gpu, GpuOptions, Rng, Tensor};
use std::process::ExitCode;

const USAGE: &str = "usage: imitdiff <command> [options]

commands:
  demo       the shipped policy on its sample observation: prints the action chunk and stage timings, writes a PNG
             options: --policy DIR (weights/demo) --obs FILE.json (DIR/sample/observation.json) --out FILE.png
                      (demo.png) --backend B --seed N
  run        one observation in, the action chunk out as JSON
             options: --policy DIR --backend B --seed N, and either --obs FILE.json or
                      --image CAM=FILE (each camera) [--mask CAM=FILE ... | --mask-image CAM=FILE] --state V1,V2,...
             (--mask: an 8-bit mask of one task object, repeat per object; --mask-image: a prepared RGB mask image)
  bench      per-stage and per-sampler timings on each backend, as a table or (--json) one JSON object
             options: --policy DIR --obs FILE.json --backend all|B[,B] (all) --iters N (10) --warmup N (2) --json
             --profile: instead, one control step's time per kernel and stage on each backend
             --kernels: instead, per kernel and shape: GFLOP/s, GB/s and their share of the device's probed peaks
  info       list the GPU adapters, what `auto` and `gpu` pick and why, and the limits requested
  selftest   run a small graph on the CPU and the GPU and compare every op (debug mode)

backends (B): auto (the best hardware GPU, else the CPU; never a software adapter unless IMITDIFF_ADAPTER names it),
              cpu, gpu (the best adapter, software ones included), gpu:NAME

environment:
  IMITDIFF_ADAPTER   adapter to use: a substring of its name (e.g. llvmpipe, nvidia) or its index in `info`";

fn main() -> ExitCode {
    log::set_logger(&LOGGER).map(|()| log::set_max_level(log::LevelFilter::Warn)).ok();
    let args: Vec<String> = std::env::args().skip(1).collect();
    // `imitdiff bench --help` and the like: the usage, not an option missing its value.
    if args.iter().skip(1).any(|a| a == "--help" || a == "-h") {
        println!("{USAGE}");
        return ExitCode::SUCCESS;
    }
    let rest = || cli::args::Args::parse(args.get(1..).unwrap_or_default(), &["json", "profile", "kernels"]);
    let result = match args.first().map(String::as_str) {
        Some("info") => info(),
        Some("selftest") => selftest(),
        Some("demo") => rest().and_then(cli::demo::run),
        Some("run") => rest().and_then(cli::run::run),
        Some("bench") => rest().and_then(cli::bench::run),
        Some("-h" | "--help" | "help") => {
            println!("{USAGE}");
            Ok(())
        }
        _ => {
            eprintln!("{USAGE}");
            return ExitCode::from(2);
        }
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}

/// Warnings (such as the CPU fallback) to stderr.
struct StderrLogger;
static LOGGER: StderrLogger = StderrLogger;

impl log::Log for StderrLogger {
    fn enabled(&self, m: &log::Metadata) -> bool {
        m.level() <= log::Level::Warn
    }
    fn log(&self, r: &log::Record) {
        // wgpu logs its own warnings through the same facade; only the runtime's are for the user.
        if self.enabled(r.metadata()) && r.target().starts_with("imitdiff") {
            eprintln!("{}: {}", r.level().as_str().to_lowercase(), r.args());
        }
    }
    fn flush(&self) {}
}

fn info() -> imitdiff::Result<()> {
    let all = adapters();
    println!("adapters ({}):", all.len());
    for (i, a) in all.iter().enumerate() {
        println!("  [{i}] {} ({:?}, {:?}, driver {} {})", a.name, a.backend, a.device_type, a.driver, a.driver_info);
    }
    if let Ok(v) = std::env::var(ADAPTER_ENV) {
        println!("{ADAPTER_ENV}={v}");
    }
    match Gpu::auto() {
        Ok(AutoChoice::Gpu(gpu)) => println!("auto: gpu, {}", gpu.describe()),
        Ok(AutoChoice::Cpu { reason }) => println!("auto: cpu ({reason})"),
        Err(e) => println!("auto: fails ({e})"),
    }
    match Gpu::new(AdapterChoice::Auto) {
        Ok(gpu) => {
            println!("gpu: {}", gpu.describe());
            let l = gpu.limits();
            println!("limits requested:");
            println!("  max_storage_buffer_binding_size     {}", l.max_storage_buffer_binding_size);
            println!("  max_buffer_size                     {}", l.max_buffer_size);
            println!("  max_storage_buffers_per_shader_stage {}", l.max_storage_buffers_per_shader_stage);
            println!("  max_compute_workgroup_storage_size  {}", l.max_compute_workgroup_storage_size);
            println!("  max_compute_invocations_per_workgroup {}", l.max_compute_invocations_per_workgroup);
            println!("  min_storage_buffer_offset_alignment {}", l.min_storage_buffer_offset_alignment);
            println!("adapter features: {:?}", gpu.adapter_features());
        }
        Err(e) => println!("gpu: none ({e})"),
    }
    println!("cpu backend: {} threads", rayon::current_num_threads());
    Ok(())
}

fn selftest() -> imitdiff::Result<()> {
    let mut rng = Rng::new(0);
    let mut g = Graph::new();
    g.set_scope("selftest");
    let x = g.input("x", [2, 3, 32, 32])?;
    let w = g.weight("patch.weight", Tensor::randn([48, 3, 8, 8], 0.1, &mut rng))?;
    let p = g.conv2d(x, w, None, [8, 8], [0, 0], 1)?;
    let t = g.reshape(p, [2, 48, 16])?;
    let t = g.permute(t, &[0, 2, 1])?;
    let t = g.layer_norm(t, None, None, 1e-5)?;
    let fc = g.weight("fc.weight", Tensor::randn([96, 48], 0.1, &mut rng))?;
    let h = g.linear(t, fc, None, Some(Activation::GeluErf))?;
    let q = g.slice(h, 2, 0, 48)?;
    let a = g.attention(q, t, t, None, 4, 0.25)?;
    let y = g.add(a, t)?;
    g.output(y);
    let input = Tensor::randn([2, 3, 32, 32], 1.0, &mut rng);
    let cpu = CpuExecutable::new(g.clone())?.run(std::slice::from_ref(&input))?;
    println!("cpu: ok ({} outputs)", cpu.len());
    let gpu = Gpu::new(AdapterChoice::Auto)?;
    println!("gpu: {}", gpu.describe());
    let mut exe = gpu.load(g, GpuOptions { poison: true, ..Default::default() })?;
    for (op, nmse) in exe.run_debug(&[input], 1e-6)? {
        println!("  {op:<32} nmse {nmse:.2e}");
    }
    println!("selftest passed");
    Ok(())
}
