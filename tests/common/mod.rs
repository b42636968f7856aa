//! Shared by the integration tests: the one GPU device, and the CI rule that a missing adapter fails.
#![allow(dead_code)]

use imitdiff::backend::gpu::AdapterChoice;
use imitdiff::Gpu;
use std::io::Write;
use std::sync::OnceLock;

/// The GPU every test shares, or None when there is no adapter (outside CI). Under CI=true a missing adapter
/// fails the test instead of skipping it. The adapter's name goes straight to stderr, past the test harness's
/// output capture, so the test log always says what the GPU tests ran on.
pub fn gpu() -> Option<&'static Gpu> {
    static GPU: OnceLock<Option<Gpu>> = OnceLock::new();
    GPU.get_or_init(|| match Gpu::new(AdapterChoice::Auto) {
        Ok(gpu) => {
            let _ = writeln!(std::io::stderr(), "GPU tests run on adapter: {}", gpu.describe());
            Some(gpu)
        }
        Err(e) if std::env::var("CI").as_deref() == Ok("true") => {
            panic!("CI=true but no GPU adapter could be opened: {e}")
        }
        Err(e) => {
            let _ = writeln!(std::io::stderr(), "skipping GPU tests: {e}");
            None
        }
    })
    .as_ref()
}

/// Relative L2 bound of a whole model's outputs with the GPU's f16 storage against the f32 reference: every weight
/// and activation rounded to 11 significant bits, arithmetic in f32.
pub const F16_MODEL: f64 = 5e-3;

/// Relative L2 bound of a whole model's outputs with the CPU's bf16 GEMMs against the f32 reference: the GEMMs'
/// operands rounded to 8 significant bits, sums in f32. Measured: F_sem, the FPN and the action head 1.5e-4 to
/// 2.6e-3, single ops up to 2.2e-3, TinyViT 8.7e-3, the mask decoder 7.0e-3 to 9.0e-3.
pub const BF16_MODEL: f64 = 2e-2;

/// Runs `g` on the CPU backend at f32 and with bf16 GEMMs and, when there is an adapter, on the GPU (arena poisoned
/// with NaN) at f32 and, where the adapter has SHADER_F16, f16 storage, and checks every output against the
/// reference implementation's: relative L2 at most `cpu_limit`, [`BF16_MODEL`], `gpu_limit` and [`F16_MODEL`].
pub fn check_against_reference(
    name: &str,
    g: imitdiff::Graph,
    inputs: &[imitdiff::Tensor],
    want: &[&imitdiff::Tensor],
    cpu_limit: f64,
    gpu_limit: f64,
) {
    use imitdiff::Executable;
    let compare = |backend: &str, got: &[imitdiff::Tensor], limit: f64| {
        assert_eq!(got.len(), want.len(), "{name}: output count");
        for (i, (g, w)) in got.iter().zip(want).enumerate() {
            assert_eq!(g.shape, w.shape, "{name} output {i}: shape");
            let e = imitdiff::tensor::nmse(&g.data, &w.data).sqrt();
            println!("{name} output {i}: {backend} rel L2 {e:.2e}");
            assert!(e <= limit, "{name} output {i}: {backend} relative L2 {e:.3e} > {limit:.0e} against the reference");
        }
    };
    let cpu = imitdiff::CpuExecutable::new(g.clone()).unwrap().run(inputs).unwrap();
    compare("cpu", &cpu, cpu_limit);
    // The bf16 GEMMs run everywhere (as plain Rust where the CPU lacks AVX512-BF16).
    let bf16 = imitdiff::CpuExecutable::with_precision(g.clone(), imitdiff::CpuPrecision::Bf16);
    compare("cpu bf16", &bf16.unwrap().run(inputs).unwrap(), BF16_MODEL);
    if let Some(gpu) = gpu() {
        let options = imitdiff::GpuOptions { poison: true, ..Default::default() };
        let got = gpu.load(g.clone(), options.clone()).unwrap().run(inputs).unwrap();
        compare("gpu", &got, gpu_limit);
        if gpu.supports(imitdiff::backend::gpu::Precision::F16) {
            let options = imitdiff::GpuOptions { precision: imitdiff::backend::gpu::Precision::F16, ..options };
            let got = gpu.load(g, options).unwrap().run(inputs).unwrap();
            compare("gpu f16", &got, F16_MODEL);
        }
    }
}
