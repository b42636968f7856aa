//! Kernel benchmarks on both backends. Throughput is reported by criterion as "elem/s", where one element is one
//! floating-point operation (GFLOP/s = Gelem/s), or as bytes/s for layer norm (bytes read + written).
//!
//! CPU numbers time the kernel functions directly. GPU numbers time a whole run of a one-op graph (input upload,
//! dispatch, readback), on whatever adapter `IMITDIFF_ADAPTER` / auto-selection picks; on lavapipe they say little
//! about a real GPU. Run: `cargo bench --bench kernels` (add a filter such as `cpu/matmul` to pick some).
//! tools/bench/bench_torch.py times the same shapes in PyTorch.

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use imitdiff::backend::cpu::{attention, conv, matmul, norm};
use imitdiff::backend::gpu::AdapterChoice;
use imitdiff::graph::{Graph, TensorId};
use imitdiff::{Executable, Gpu, GpuOptions, Rng, Tensor};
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

fn randn(dims: &[usize], rng: &mut Rng) -> Tensor {
    Tensor::randn(dims, 1.0, rng)
}

/// Benchmarks a one-op graph on the GPU: `build` gets the graph and returns the output; inputs are the tensors
/// declared with `g.input` in order.
fn bench_gpu(c: &mut Criterion, gpu: &Option<Gpu>, group: &str, id: &str, flops: u64, g: Graph, inputs: Vec<Tensor>) {
    let Some(gpu) = gpu else { return };
    let mut exe = gpu.load(g, GpuOptions::default()).expect("load");
    let mut grp = c.benchmark_group(format!("gpu/{group}"));
    grp.sample_size(10).measurement_time(Duration::from_secs(5)).warm_up_time(Duration::from_secs(1));
    grp.throughput(Throughput::Elements(flops));
    grp.bench_function(BenchmarkId::from_parameter(id), |b| b.iter(|| exe.run(&inputs).unwrap()));
    grp.finish();
}

fn one_op(
    inputs: &[(&str, &[usize])],
    build: impl FnOnce(&mut Graph, &[TensorId]) -> TensorId,
) -> (Graph, Vec<Tensor>) {
    let mut rng = Rng::new(1);
    let mut g = Graph::new();
    let ids: Vec<TensorId> = inputs.iter().map(|(n, d)| g.input(n, *d).unwrap()).collect();
    let out = build(&mut g, &ids);
    g.output(out);
    (g, inputs.iter().map(|(_, d)| randn(d, &mut rng)).collect())
}

fn benches(c: &mut Criterion) {
    let gpu = gpu();
    let mut rng = Rng::new(0);

    // Matmul: the square reference size, and the ViT-B MLP shape (197 tokens x 768 -> 3072).
    for &(m, k, n) in &[(1024usize, 1024usize, 1024usize), (197, 768, 3072)] {
        let (a, b) = (randn(&[m, k], &mut rng), randn(&[k, n], &mut rng));
        let mut out = vec![0.0; m * n];
        let flops = 2 * (m * k * n) as u64;
        let id = format!("{m}x{k}x{n}");
        let mut grp = c.benchmark_group("cpu/matmul");
        grp.throughput(Throughput::Elements(flops));
        grp.bench_function(BenchmarkId::from_parameter(&id), |bch| {
            bch.iter(|| matmul::matmul(&a.data, &b.data, 1, m, k, n, false, false, &mut out))
        });
        grp.finish();
        let (g, inputs) = one_op(&[("a", &[m, k]), ("b", &[k, n])], |g, i| g.matmul(i[0], i[1], false).unwrap());
        bench_gpu(c, &gpu, "matmul", &id, flops, g, inputs);
    }

    // Convolutions of the perception stack (ConvNeXt depthwise 7x7, an FPN 3x3, the ViT patchify) and the segmenter
    // (TinyViT's MBConv depthwise 3x3 at 1024 px).
    let convs: [(&str, [usize; 4], [usize; 4], usize, usize, usize); 5] = [
        ("depthwise7x7_128x56x56", [1, 128, 56, 56], [128, 1, 7, 7], 1, 3, 128),
        ("depthwise7x7_512x16x16", [1, 512, 16, 16], [512, 1, 7, 7], 1, 3, 512),
        ("depthwise3x3_256x256x256", [1, 256, 256, 256], [256, 1, 3, 3], 1, 1, 256),
        ("3x3_64to64_56x56", [1, 64, 56, 56], [64, 64, 3, 3], 1, 1, 1),
        ("patchify16_3x224x224", [1, 3, 224, 224], [768, 3, 16, 16], 16, 0, 1),
    ];
    for (name, xs, ws, s, p, groups) in convs {
        let (x, w) = (randn(&xs, &mut rng), randn(&ws, &mut rng));
        let shape = conv::ConvShape::new(&xs, &ws, [s, s], [p, p], groups);
        let (ho, wo) = (shape.ho, shape.wo);
        let mut out = vec![0.0; xs[0] * ws[0] * ho * wo];
        let flops = 2 * (xs[0] * ws[0] * ho * wo * ws[1] * ws[2] * ws[3]) as u64;
        let mut grp = c.benchmark_group("cpu/conv2d");
        grp.throughput(Throughput::Elements(flops));
        grp.bench_function(BenchmarkId::from_parameter(name), |b| {
            b.iter(|| conv::conv2d(&x.data, &w.data, None, &shape, &mut out))
        });
        grp.finish();
        let (g, inputs) =
            one_op(&[("x", &xs), ("w", &ws)], |g, i| g.conv2d(i[0], i[1], None, [s, s], [p, p], groups).unwrap());
        bench_gpu(c, &gpu, "conv2d", name, flops, g, inputs);
    }

    // Attention: ViT-B self-attention (197 tokens, 12 heads of 64), a decoder cross-attention over memory, and the
    // demo policy's (16 queries over 129 keys, 4 heads of 16).
    for &(lq, lk, d, heads) in &[(197usize, 197usize, 768usize, 12usize), (16, 394, 512, 8), (16, 129, 64, 4)] {
        let (q, k, v) = (randn(&[1, lq, d], &mut rng), randn(&[1, lk, d], &mut rng), randn(&[1, lk, d], &mut rng));
        let shape = attention::AttentionShape { lq, lk, d, heads, scale: 0.125, mask_strides: [0, 0] };
        let mut out = vec![0.0; lq * d];
        let flops = 4 * (lq * lk * d) as u64;
        let id = format!("q{lq}_k{lk}_d{d}_h{heads}");
        let mut grp = c.benchmark_group("cpu/attention");
        grp.throughput(Throughput::Elements(flops));
        grp.bench_function(BenchmarkId::from_parameter(&id), |b| {
            b.iter(|| {
                attention::attention(
                    &q.data,
                    &[attention::KeySegment { k: &k.data, v: &v.data, len: lk }],
                    None,
                    &shape,
                    &mut out,
                )
            })
        });
        grp.finish();
        let (g, inputs) = one_op(&[("q", &[1, lq, d]), ("k", &[1, lk, d]), ("v", &[1, lk, d])], |g, i| {
            g.attention(i[0], i[1], i[2], None, heads, 0.125).unwrap()
        });
        bench_gpu(c, &gpu, "attention", &id, flops, g, inputs);
    }

    // Layer norm over 768 channels of 8 x 197 tokens; throughput in bytes read and written.
    let (rows, n) = (8 * 197, 768);
    let x = randn(&[rows, n], &mut rng);
    let mut out = vec![0.0; rows * n];
    let mut grp = c.benchmark_group("cpu/layer_norm");
    grp.throughput(Throughput::Bytes(2 * 4 * (rows * n) as u64));
    grp.bench_function(BenchmarkId::from_parameter(format!("{rows}x{n}")), |b| {
        b.iter(|| norm::layer_norm(&x.data, None, None, n, 1e-5, &mut out))
    });
    grp.finish();
    if let Some(gpu) = &gpu {
        let (g, inputs) = one_op(&[("x", &[rows, n])], |g, i| g.layer_norm(i[0], None, None, 1e-5).unwrap());
        let mut exe = gpu.load(g, GpuOptions::default()).unwrap();
        let mut grp = c.benchmark_group("gpu/layer_norm");
        grp.sample_size(10).throughput(Throughput::Bytes(2 * 4 * (rows * n) as u64));
        grp.bench_function(BenchmarkId::from_parameter(format!("{rows}x{n}")), |b| {
            b.iter(|| exe.run(&inputs).unwrap())
        });
        grp.finish();
    }
}

criterion_group!(kernels, benches);
criterion_main!(kernels);
