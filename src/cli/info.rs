//! `imitdiff info` (the adapters and what each backend choice takes) and `imitdiff selftest`.

use imitdiff::backend::cpu::precision::PRECISION_ENV as CPU_PRECISION_ENV;
use imitdiff::backend::gpu::{
    adapters, is_software, AdapterChoice, AutoChoice, MatmulTiles, Precision, ADAPTER_ENV, BARRIER_FREE_ENV,
    PRECISION_ENV,
};
use imitdiff::graph::{Activation, Graph};
use imitdiff::{CpuExecutable, CpuPrecision, Executable, Gpu, GpuOptions, Rng, Tensor};

pub fn info() -> imitdiff::Result<()> {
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
            let f16 = if gpu.supports(Precision::F16) { "f32, f16" } else { "f32 (no SHADER_F16)" };
            println!("storage precisions: {f16}");
            let info = gpu.info();
            let env = std::env::var(BARRIER_FREE_ENV).ok();
            let subgroups = gpu.subgroup_kernel_sizes();
            let rule = MatmulTiles::Auto.rule(is_software(info), subgroups, env.as_deref())?;
            let why = match env.as_deref().map(str::trim) {
                Some(v) if !v.is_empty() && v != "auto" => format!("{BARRIER_FREE_ENV}={v}"),
                _ if rule.barrier_free => "a software adapter".to_string(),
                _ => format!("a hardware GPU; {BARRIER_FREE_ENV}=on to try the barrier-free ones"),
            };
            let subgroup = match (rule.barrier_free, subgroups) {
                (false, _) => String::new(),
                (true, Some(s)) if s.min == s.max => format!(", the subgroup ones in subgroups of {}", s.min),
                (true, Some(s)) => format!(", the subgroup ones in subgroups of {}-{}", s.min, s.max),
                (true, None) if !gpu.has_subgroups() => ", no subgroup ones (the adapter has no SUBGROUP)".to_string(),
                (true, None) => ", no subgroup ones (they need subgroups of 8 threads or more)".to_string(),
            };
            let kernels =
                if rule.barrier_free { "barrier-free where they suit the work" } else { "workgroup-memory tiles" };
            println!("kernels: {kernels}{subgroup} ({why})");
        }
        Err(e) => println!("gpu: none ({e})"),
    }
    match Precision::forced()? {
        Some(p) => println!("gpu precision: {p} ({PRECISION_ENV}), whatever the policy config says"),
        None => println!("gpu precision: each policy config's gpu_precision (f32 unless it says f16)"),
    }
    imitdiff::backend::cpu::simd::from_env()?;
    let (tier, detected) = (imitdiff::CpuTier::current(), imitdiff::CpuTier::detected());
    let forced = if tier == detected { String::new() } else { format!(" (IMITDIFF_CPU; the CPU runs {detected})") };
    println!("cpu backend: {} threads, SIMD tier {tier}{forced}", rayon::current_num_threads());
    let bf16 = if CpuPrecision::Bf16.runs_here() { "f32, bf16" } else { "f32 (no AVX512-BF16)" };
    println!("cpu gemm precisions: {bf16}");
    match CpuPrecision::forced()? {
        Some(p) => println!("cpu precision: {p} ({}), whatever the policy config says", CPU_PRECISION_ENV),
        None => println!("cpu precision: each policy config's cpu_precision (f32 unless it says bf16)"),
    }
    Ok(())
}

pub fn selftest() -> imitdiff::Result<()> {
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
