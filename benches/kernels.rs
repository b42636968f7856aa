//! Kernel benchmarks on both backends, over the cases of benches/cases. Throughput is reported by criterion as
//! "elem/s", where one element is one floating-point operation (GFLOP/s = Gelem/s), or as bytes/s for layer norm
//! (bytes read + written).
//!
//! CPU numbers time the kernel functions directly. GPU numbers time a whole run of a one-op graph (input upload,
//! dispatch, readback), on whatever adapter `IMITDIFF_ADAPTER` / auto-selection picks; on lavapipe they say little
//! about a real GPU. Run: `cargo bench --bench kernels` (add a filter such as `cpu/matmul` to pick some).
//! tools/bench/compare_kernels.py times the CPU cases side by side with PyTorch.

mod cases;

use cases::Work;
use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use imitdiff::backend::gpu::AdapterChoice;
use imitdiff::{Executable, Gpu, GpuOptions};
use std::time::Duration;

fn gpu() -> Option<Gpu> {
    match Gpu::new(AdapterChoice::Auto) {
        Ok(g) => {
            eprintln!("GPU benchmarks on {}", g.describe());
            Some(g)
        }
        Err(e) => {
            eprintln!("no GPU benchmarks: {e}");
            None
        }
    }
}

fn throughput(work: Work) -> Throughput {
    match work {
        Work::Flops(n) => Throughput::Elements(n),
        Work::Bytes(n) => Throughput::Bytes(n),
    }
}

fn benches(c: &mut Criterion) {
    let gpu = gpu();
    for mut case in cases::cases() {
        let mut grp = c.benchmark_group(format!("cpu/{}", case.family));
        grp.throughput(throughput(case.work));
        grp.bench_function(BenchmarkId::from_parameter(&case.id), |b| b.iter(&mut case.run));
        grp.finish();
        // The GPU times a whole run of the one-op graph.
        let Some(gpu) = &gpu else { continue };
        let (g, inputs) = (case.graph)();
        let mut exe = gpu.load(g, GpuOptions::default()).expect("load");
        let mut grp = c.benchmark_group(format!("gpu/{}", case.family));
        grp.sample_size(10).measurement_time(Duration::from_secs(5)).warm_up_time(Duration::from_secs(1));
        grp.throughput(throughput(case.work));
        grp.bench_function(BenchmarkId::from_parameter(&case.id), |b| b.iter(|| exe.run(&inputs).unwrap()));
        grp.finish();
    }
}

criterion_group!(kernels, benches);
criterion_main!(kernels);
