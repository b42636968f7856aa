//! Backend parity in the spirit of ggml's test-backend-ops: every op, on seeded random inputs (never zeros) and
//! shapes that are not multiples of the tile sizes, runs on the CPU reference and on the GPU, and the outputs must
//! agree within a per-op NMSE threshold. The GPU arena is filled with NaN before every run and the CPU backend
//! starts each output as NaN, so an element that no kernel wrote fails the comparison, as does any NaN or inf.

mod common;

use imitdiff::backend::gpu::{KeySplits, MatmulTiles, Precision};
use imitdiff::graph::{Activation, Graph, Sinusoidal, TensorId};
use imitdiff::tensor::{nmse, Rng, Tensor};
use imitdiff::{CpuExecutable, Executable, GpuOptions, Result};

/// NMSE bound for ops that only add and multiply (accumulation order differs between backends).
const ARITH: f64 = 1e-9;
/// NMSE bound for ops with transcendental functions (exp, erf, tanh, sin differ by a few ulps per backend).
const TRANSCENDENTAL: f64 = 1e-8;
/// NMSE bound for every op with f16 storage: inputs, weights and the output each rounded to 11 significant bits
/// (relative error up to 2^-11 = 4.9e-4 each), arithmetic in f32.
const F16: f64 = 1e-5;

struct Case {
    name: String,
    threshold: f64,
    /// The bound with f16 storage.
    f16_threshold: f64,
    graph: Graph,
    inputs: Vec<Tensor>,
}

/// Builds one case: `build` declares inputs through `input` and weights through `weight`, both seeded normal.
fn case(name: &str, threshold: f64, build: impl FnOnce(&mut Builder) -> Result<TensorId>) -> Case {
    let mut seed = 0u64;
    for b in name.bytes() {
        seed = seed.wrapping_mul(31).wrapping_add(b as u64);
    }
    let mut b = Builder { g: Graph::new(), rng: Rng::new(seed), inputs: Vec::new() };
    let out = build(&mut b).unwrap_or_else(|e| panic!("{name}: building failed: {e}"));
    b.g.output(out);
    Case { name: name.to_string(), threshold, f16_threshold: F16, graph: b.g, inputs: b.inputs }
}

impl Case {
    /// A case whose f16 bound differs from `F16`, for the reason given beside the call.
    fn f16_limit(self, f16_threshold: f64) -> Case {
        Case { f16_threshold, ..self }
    }
}

struct Builder {
    g: Graph,
    rng: Rng,
    inputs: Vec<Tensor>,
}

impl Builder {
    fn input(&mut self, dims: &[usize], std: f32) -> TensorId {
        let t = Tensor::randn(dims, std, &mut self.rng);
        let id = self.g.input(&format!("in{}", self.inputs.len()), dims).unwrap();
        self.inputs.push(t);
        id
    }
    /// An input of seeded values on a grid of `step`, within +-`range`: every one exact in f16 (for ops that compare).
    fn grid_input(&mut self, dims: &[usize], step: f32, range: f32) -> TensorId {
        let t = Tensor::randn(dims, range / 2.0, &mut self.rng);
        let data = t.data.iter().map(|v| ((v / step).round() * step).clamp(-range, range)).collect();
        let id = self.g.input(&format!("in{}", self.inputs.len()), dims).unwrap();
        self.inputs.push(Tensor::new(dims, data).unwrap());
        id
    }
    fn weight(&mut self, dims: &[usize], std: f32) -> TensorId {
        let t = Tensor::randn(dims, std, &mut self.rng);
        let n = self.g.tensors.len();
        self.g.weight(&format!("w{n}"), t).unwrap()
    }
}

fn check(cases: Vec<Case>) {
    check_runs(cases, false)
}

/// [`check`], and again (at f32 and f16) with the matmuls and dense convolutions forced onto their 128 x 128 tiles and
/// every few-query attention's keys split, which the device's own rules give only to work too big for these cases,
/// and with the barrier-free kernels wherever they run (the subgroup ones where the device has them).
fn check_forced(cases: Vec<Case>) {
    check_runs(cases, true)
}

fn check_runs(cases: Vec<Case>, forced: bool) {
    let gpu = common::gpu();
    let mut failures = Vec::new();
    for c in cases {
        let mut cpu = CpuExecutable::new(c.graph.clone()).unwrap();
        let want = cpu.run(&c.inputs).unwrap();
        for w in &want {
            assert!(w.data.iter().all(|v| v.is_finite()), "{}: the CPU reference has non-finite values", c.name);
        }
        let Some(gpu) = gpu else { continue };
        // f32, f16, and f32 with no subgroup operations where the adapter would take them; then both precisions
        // on the large tiles and on the barrier-free kernels where asked.
        let (auto, large, barrier_free) = (MatmulTiles::Auto, MatmulTiles::Large, MatmulTiles::BarrierFree);
        let mut runs = vec![
            (Precision::F32, c.threshold, false, auto),
            (Precision::F16, c.f16_threshold, false, auto),
            (Precision::F32, c.threshold, true, auto),
        ];
        if forced {
            runs.extend([(Precision::F32, c.threshold, false, large), (Precision::F16, c.f16_threshold, false, large)]);
            runs.extend([
                (Precision::F32, c.threshold, false, barrier_free),
                (Precision::F16, c.f16_threshold, false, barrier_free),
            ]);
        }
        for (precision, threshold, workgroup_reductions, matmul_tiles) in runs {
            if !gpu.supports(precision) {
                println!("{:<44} {precision}: the adapter lacks SHADER_F16, not run", c.name);
                continue;
            }
            if workgroup_reductions && !gpu.has_subgroups() {
                continue; // the first run took them
            }
            let forced = matmul_tiles == large;
            let options = GpuOptions {
                poison: true,
                precision,
                workgroup_reductions,
                matmul_tiles,
                key_splits: if forced { KeySplits::Always } else { KeySplits::Auto },
                ..Default::default()
            };
            let mut precision = precision.to_string();
            if workgroup_reductions {
                precision += ", no subgroup operations";
            }
            if matmul_tiles == barrier_free {
                precision += ", barrier-free";
            }
            if forced {
                precision += ", 128 x 128 tiles, split keys";
            }
            let mut exe = gpu.load(c.graph.clone(), options).unwrap_or_else(|e| panic!("{}: {e}", c.name));
            // Twice: the second run must not depend on what the first left behind.
            for run in 0..2 {
                let got = exe.run(&c.inputs).unwrap_or_else(|e| panic!("{}: {e}", c.name));
                for (g, w) in got.iter().zip(&want) {
                    let e = nmse(&g.data, &w.data);
                    let nonfinite = g.data.iter().filter(|v| !v.is_finite()).count();
                    println!(
                        "{:<44} {precision} run {run} nmse {e:.2e} (limit {threshold:.0e}, {nonfinite} unwritten/non-finite)",
                        c.name
                    );
                    if !(e <= threshold) {
                        failures.push(format!(
                            "{} ({precision}): nmse {e:.3e} > {threshold:.0e}, {nonfinite} non-finite of {}",
                            c.name,
                            g.data.len()
                        ));
                    }
                }
            }
        }
    }
    assert!(failures.is_empty(), "GPU departs from CPU:\n{}", failures.join("\n"));
}

#[test]
fn matmul_family() {
    let mut cases = Vec::new();
    for (k, act) in [
        (45, None),
        (44, Some(Activation::QuickGelu)),
        (45, Some(Activation::GeluErf)),
        (128, Some(Activation::GeluTanh)),
    ] {
        cases.push(case(&format!("linear x[3,37,{k}] w[67,{k}] act {act:?}"), TRANSCENDENTAL, |b| {
            let x = b.input(&[3, 37, k], 1.0);
            let w = b.weight(&[67, k], 0.2);
            let bias = b.weight(&[67], 0.5);
            b.g.linear(x, w, Some(bias), act)
        }));
    }
    // Weights only ever applied to 4-16 rows take the CPU's weight-streaming kernel (few_rows) where AVX-512 is.
    cases.push(case("few-row linear x[1,16,45] w[67,45] act GeluErf", TRANSCENDENTAL, |b| {
        let x = b.input(&[1, 16, 45], 1.0);
        let (w, bias) = (b.weight(&[67, 45], 0.2), b.weight(&[67], 0.5));
        b.g.linear(x, w, Some(bias), Some(Activation::GeluErf))
    }));
    cases.push(case("few-row linear no bias x[2,3,130] w[33,130]", ARITH, |b| {
        let x = b.input(&[2, 3, 130], 1.0);
        let w = b.weight(&[33, 130], 0.2);
        b.g.linear(x, w, None, None)
    }));
    // Folded into the linear at load (the residual first and second, on the gemm and the few-row paths).
    cases.push(case("linear + residual x[3,37,45] w[67,45] GeluErf", TRANSCENDENTAL, |b| {
        let (x, r) = (b.input(&[3, 37, 45], 1.0), b.input(&[3, 37, 67], 1.0));
        let (w, bias) = (b.weight(&[67, 45], 0.2), b.weight(&[67], 0.5));
        let y = b.g.linear(x, w, Some(bias), Some(Activation::GeluErf))?;
        b.g.add(r, y)
    }));
    cases.push(case("few-row linear no bias + residual x[1,16,44] w[33,44]", ARITH, |b| {
        let (x, r) = (b.input(&[1, 16, 44], 1.0), b.input(&[1, 16, 33], 1.0));
        let w = b.weight(&[33, 44], 0.2);
        let y = b.g.linear(x, w, None, None)?;
        b.g.add(y, r)
    }));
    // The GPU's few-row kernel (at most 16 rows, K % 4 == 0): every row count of its four row groups, an odd N
    // (the second column of the last workgroup is past the end), bias, activation, residual.
    for (rows, n, act) in
        [(1, 67, None), (5, 33, Some(Activation::GeluErf)), (12, 130, None), (16, 513, Some(Activation::Silu))]
    {
        cases.push(case(&format!("few-row linear x[{rows},132] w[{n},132] act {act:?}"), TRANSCENDENTAL, |b| {
            let x = b.input(&[1, rows, 132], 1.0);
            let (w, bias) = (b.weight(&[n, 132], 0.2), b.weight(&[n], 0.5));
            b.g.linear(x, w, Some(bias), act)
        }));
    }
    // The CPU streams a constant batched b to few rows (the action head's per-head products).
    cases.push(case("few-row matmul [3,9,64] x weight [3,64,33]", ARITH, |b| {
        let (a, w) = (b.input(&[3, 9, 64], 1.0), b.weight(&[3, 64, 33], 0.3));
        b.g.matmul(a, w, false)
    }));
    cases.push(case("few-row matmul [2,16,40] x weight [2,37,40]^T", ARITH, |b| {
        let (a, w) = (b.input(&[2, 16, 40], 1.0), b.weight(&[2, 37, 40], 0.3));
        b.g.matmul(a, w, true)
    }));
    cases.push(case("few-row matmul [1,9,64] x [33,64]^T", ARITH, |b| {
        let (a, w) = (b.input(&[1, 9, 64], 1.0), b.input(&[33, 64], 1.0));
        b.g.matmul(a, w, true)
    }));
    cases.push(case("linear no bias x[1,7] w[130,7]", ARITH, |b| {
        let x = b.input(&[1, 7], 1.0);
        let w = b.weight(&[130, 7], 1.0);
        b.g.linear(x, w, None, None)
    }));
    for (m, k, n, trans) in
        [(70, 33, 29, false), (70, 33, 29, true), (65, 36, 20, false), (17, 36, 130, true), (1, 1, 1, false)]
    {
        cases.push(case(&format!("matmul [2,3,{m},{k}] x {n} trans_b {trans}"), ARITH, |b| {
            let a = b.input(&[2, 3, m, k], 1.0);
            let bb = if trans { b.input(&[2, 3, n, k], 1.0) } else { b.input(&[2, 3, k, n], 1.0) };
            b.g.matmul(a, bb, trans)
        }));
    }
    cases.push(case("matmul shared b [4,50,36] x [36,44]", ARITH, |b| {
        let a = b.input(&[4, 50, 36], 1.0);
        let w = b.weight(&[36, 44], 1.0);
        b.g.matmul(a, w, false)
    }));
    // Past one 128 x 128 tile both ways with ragged edges, K not a multiple of the 16-deep steps, both layouts of
    // B; and a linear with everything the epilogue adds.
    for trans in [false, true] {
        cases.push(case(&format!("matmul [2,130,36] x 204 trans_b {trans}"), ARITH, |b| {
            let a = b.input(&[2, 130, 36], 1.0);
            let bb = if trans { b.input(&[2, 204, 36], 1.0) } else { b.input(&[2, 36, 204], 1.0) };
            b.g.matmul(a, bb, trans)
        }));
    }
    cases.push(case("linear + residual x[1,150,68] w[260,68] Silu", TRANSCENDENTAL, |b| {
        let (x, r) = (b.input(&[1, 150, 68], 1.0), b.input(&[1, 150, 260], 1.0));
        let (w, bias) = (b.weight(&[260, 68], 0.2), b.weight(&[260], 0.5));
        let y = b.g.linear(x, w, Some(bias), Some(Activation::Silu))?;
        b.g.add(y, r)
    }));
    check_forced(cases);
}

#[test]
fn conv_family() {
    // (name, x, w, stride, padding, groups, bias)
    let shapes: [(&str, [usize; 4], [usize; 4], usize, usize, usize, bool); 20] = [
        // The CPU's GEMM split by blocks of 2048 output pixels, the last block ragged.
        ("1x1 over 4900 pixels", [1, 5, 70, 70], [7, 5, 1, 1], 1, 0, 1, true),
        ("3x3 pad 1 over 4160 pixels", [1, 3, 65, 64], [6, 3, 3, 3], 1, 1, 1, false),
        ("patchify 16x16/16", [2, 3, 48, 40], [16, 3, 16, 16], 16, 0, 1, false),
        // The implicit GEMM past one 64 x 64 tile in both directions, K not a multiple of its 16-deep steps.
        ("3x3 pad 1, 70 outputs over 380 pixels", [2, 7, 20, 19], [70, 7, 3, 3], 1, 1, 1, true),
        // And past one 128 x 128 tile (forced onto them below), K = 45 not a multiple of four.
        ("3x3 pad 1, 140 outputs over 300 pixels", [2, 5, 15, 20], [140, 5, 3, 3], 1, 1, 1, true),
        // The depthwise tile: several 16 x 16 tiles with ragged edges, a stride, the largest window it holds
        // (15 + 33 = 48) and one past it (the direct kernel), and a channel multiplier (the direct kernel).
        ("depthwise 7x7 over 3 x 3 tiles", [1, 5, 37, 35], [5, 1, 7, 7], 1, 3, 5, true),
        ("depthwise 3x3 stride 2", [2, 3, 21, 18], [3, 1, 3, 3], 2, 1, 3, false),
        ("depthwise 33x33 (largest tiled window)", [1, 2, 40, 20], [2, 1, 33, 33], 1, 16, 2, true),
        ("depthwise 35x35 (direct)", [1, 2, 20, 20], [2, 1, 35, 35], 1, 17, 2, true),
        ("depthwise multiplier 2 (direct)", [1, 3, 9, 9], [6, 1, 3, 3], 1, 1, 3, true),
        ("stem 4x4/4", [1, 3, 36, 28], [12, 3, 4, 4], 4, 0, 1, true),
        ("downsample 2x2/2 odd", [2, 12, 9, 9], [20, 12, 2, 2], 2, 0, 1, true),
        ("depthwise 7x7", [2, 10, 13, 11], [10, 1, 7, 7], 1, 3, 10, true),
        ("1x1 (matmul path)", [2, 13, 9, 7], [17, 13, 1, 1], 1, 0, 1, true),
        ("1x1 vec4", [1, 16, 8, 8], [12, 16, 1, 1], 1, 0, 1, false),
        ("3x3 pad 1", [1, 6, 10, 12], [5, 6, 3, 3], 1, 1, 1, true),
        ("grouped 3x3", [1, 8, 7, 7], [6, 4, 3, 3], 1, 1, 2, true),
        ("3x3 stride 2 pad 1", [2, 5, 11, 10], [7, 5, 3, 3], 2, 1, 1, false),
        // The CPU's Winograd F(2x2, 3x3): an odd output width (a half tile at the edge), and no padding.
        ("3x3 pad 1 (Winograd) odd width", [1, 64, 18, 17], [70, 64, 3, 3], 1, 1, 1, true),
        ("3x3 pad 0 (Winograd) odd height", [2, 64, 19, 20], [64, 64, 3, 3], 1, 0, 1, false),
    ];
    let mut cases: Vec<Case> = shapes
        .iter()
        .map(|&(name, xs, ws, s, p, g, has_bias)| {
            case(&format!("conv2d {name} x{xs:?} w{ws:?}"), ARITH, |b| {
                let x = b.input(&xs, 1.0);
                let w = b.weight(&ws, 0.3);
                let bias = has_bias.then(|| b.weight(&[ws[0]], 1.0));
                b.g.conv2d(x, w, bias, [s, s], [p, p], g)
            })
        })
        .collect();
    // The epilogues fused at load (an activation, then a residual): on the implicit GEMM and on the 1x1 matmul,
    // element by element (6 channels, 143 pixels) and, on the subgroup kernels, a vec4 a run (8 channels, 120
    // pixels; 68 outputs: whole runs of per-row bias for the 1x1).
    let fused = [(3, 70, 6, [11, 13]), (1, 70, 6, [11, 13]), (3, 70, 8, [12, 10]), (1, 68, 8, [12, 10])];
    for (kernel, o, c, [h, w]) in fused {
        cases.push(case(
            &format!("conv2d {kernel}x{kernel} {c} to {o} over {h} x {w}, GELU, + r (fused)"),
            TRANSCENDENTAL,
            |b| {
                let x = b.input(&[2, c, h, w], 1.0);
                let r = b.input(&[2, o, h, w], 1.0);
                let (w, bias) = (b.weight(&[o, c, kernel, kernel], 0.3), b.weight(&[o], 1.0));
                let p = kernel / 2;
                let y = b.g.conv2d(x, w, Some(bias), [1, 1], [p, p], 1)?;
                let y = b.g.unary(y, Activation::GeluErf)?;
                b.g.add(y, r)
            },
        ));
    }
    check_forced(cases);
}

#[test]
fn conv_transpose_family() {
    // (name, x, w [C_in, C_out, kh, kw], stride, padding, bias)
    // Kernel = stride, unpadded, is a GEMM on the GPU: SAM's shape, one past 64 x 64 tiles in rows (O * 4 = 80)
    // and pixels (117), with K = 70 ragged against the 16-deep steps, and a 3x3/3.
    let shapes: [(&str, [usize; 4], [usize; 4], [usize; 2], [usize; 2], bool); 6] = [
        ("SAM's 2x2/2 upscaling", [1, 32, 16, 16], [32, 8, 2, 2], [2, 2], [0, 0], true),
        ("2x2/2 past one tile", [2, 70, 9, 13], [70, 20, 2, 2], [2, 2], [0, 0], true),
        ("3x3/3", [1, 5, 4, 5], [5, 6, 3, 3], [3, 3], [0, 0], false),
        ("3x3/2 pad 1", [2, 5, 7, 6], [5, 3, 3, 3], [2, 2], [1, 1], false),
        ("4x3 stride 3x1 pad 1x2", [1, 6, 5, 7], [6, 5, 4, 3], [3, 1], [1, 2], true),
        ("1x1 stride 1 (a matmul)", [2, 7, 9, 11], [7, 13, 1, 1], [1, 1], [0, 0], true),
    ];
    let cases = shapes
        .iter()
        .map(|&(name, xs, ws, s, p, has_bias)| {
            case(&format!("conv_transpose2d {name} x{xs:?} w{ws:?}"), ARITH, |b| {
                let x = b.input(&xs, 1.0);
                let w = b.weight(&ws, 0.3);
                let bias = has_bias.then(|| b.weight(&[ws[1]], 1.0));
                b.g.conv_transpose2d(x, w, bias, s, p)
            })
        })
        .collect();
    check(cases);
}

#[test]
fn norm_and_elementwise_family() {
    let mut cases = vec![
        case("layer_norm [5,7,129] affine", ARITH, |b| {
            let x = b.input(&[5, 7, 129], 2.0);
            let (w, bb) = (b.weight(&[129], 1.0), b.weight(&[129], 1.0));
            b.g.layer_norm(x, Some(w), Some(bb), 1e-5)
        }),
        // Rows shorter than a workgroup share it: 2 threads a row (128 rows a group), 1, and 256 threads a row.
        case("layer_norm [301,16] affine", ARITH, |b| {
            let x = b.input(&[301, 16], 2.0);
            let (w, bb) = (b.weight(&[16], 1.0), b.weight(&[16], 1.0));
            b.g.layer_norm(x, Some(w), Some(bb), 1e-6)
        }),
        case("layer_norm [9,3] plain", ARITH, |b| {
            let x = b.input(&[9, 3], 1.0);
            b.g.layer_norm(x, None, None, 1e-5)
        }),
        case("layer_norm [3,2100] affine", ARITH, |b| {
            let x = b.input(&[3, 2100], 1.0);
            let (w, bb) = (b.weight(&[2100], 1.0), b.weight(&[2100], 1.0));
            b.g.layer_norm(x, Some(w), Some(bb), 1e-5)
        }),
        case("layer_norm [33,1000] plain eps 1e-6", ARITH, |b| {
            let x = b.input(&[33, 1000], 3.0);
            b.g.layer_norm(x, None, None, 1e-6)
        }),
        case("layer_norm2d [2,19,7,9]", ARITH, |b| {
            let x = b.input(&[2, 19, 7, 9], 1.5);
            let (w, bb) = (b.weight(&[19], 1.0), b.weight(&[19], 1.0));
            b.g.layer_norm2d(x, Some(w), Some(bb), 1e-6)
        }),
        case("add broadcast [2,3,5,7] + [5,1]", ARITH, |b| {
            let (x, y) = (b.input(&[2, 3, 5, 7], 1.0), b.input(&[5, 1], 1.0));
            b.g.add(x, y)
        }),
        case("mul broadcast [4,1,6] * [1,5,1]", ARITH, |b| {
            let (x, y) = (b.input(&[4, 1, 6], 1.0), b.input(&[1, 5, 1], 1.0));
            b.g.mul(x, y)
        }),
        case("layer scale [2,9,4,4] * [9,1,1]", ARITH, |b| {
            let x = b.input(&[2, 9, 4, 4], 1.0);
            let g = b.weight(&[9, 1, 1], 1.0);
            b.g.mul(x, g)
        }),
        case("axpby 0.7 a - 1.3 b, broadcast [3,8,5] and [8,1]", ARITH, |b| {
            let (x, y) = (b.input(&[3, 8, 5], 1.0), b.input(&[8, 1], 1.0));
            b.g.axpby(0.7, x, -1.3, y)
        }),
        case("clamp [2,999] to [-1, 1]", ARITH, |b| {
            let x = b.input(&[2, 999], 2.0);
            b.g.clamp(x, -1.0, 1.0)
        }),
        // Values on a grid of 1/8, many exactly at the threshold, so equality is tested and f16 rounds nothing.
        case("step [3,517] x > 0.25", ARITH, |b| {
            let x = b.grid_input(&[3, 517], 0.125, 2.0);
            b.g.step(x, 0.25, false)
        }),
        case("step [3,517] x >= 0.25", ARITH, |b| {
            let x = b.grid_input(&[3, 517], 0.125, 2.0);
            b.g.step(x, 0.25, true)
        }),
        case("scale [1001] x -0.37", ARITH, |b| {
            let x = b.input(&[1001], 1.0);
            b.g.scale(x, -0.37)
        }),
        case("softmax [7,300]", TRANSCENDENTAL, |b| {
            let x = b.input(&[7, 300], 3.0);
            b.g.softmax(x)
        }),
        case("softmax [3,5]", TRANSCENDENTAL, |b| {
            let x = b.input(&[3, 5], 3.0);
            b.g.softmax(x)
        }),
        case("mean [3,50,17] axis 1", ARITH, |b| {
            let x = b.input(&[3, 50, 17], 1.0);
            b.g.mean(x, 1)
        }),
        case("mean [6,11] axis 0", ARITH, |b| {
            let x = b.input(&[6, 11], 1.0);
            b.g.mean(x, 0)
        }),
    ];
    use Activation::*;
    for act in [GeluErf, GeluTanh, QuickGelu, Silu, Mish, Relu] {
        cases.push(case(&format!("unary {act:?} [3,1000] std 8"), TRANSCENDENTAL, |b| {
            let x = b.input(&[3, 1000], 8.0);
            b.g.unary(x, act)
        }));
    }
    for (cos_first, shift, scale) in [(true, 0, 1.0), (false, 1, 250.0)] {
        let c = case(&format!("sinusoidal dim 64 cos_first {cos_first} shift {shift}"), TRANSCENDENTAL, |b| {
            let t = b.input(&[5], 1.0);
            b.g.sinusoidal(t, Sinusoidal { dim: 64, max_period: 10000.0, cos_first, denominator_shift: shift, scale })
        });
        // The timestep itself is stored in f16: its rounding (2^-11 relative) times the scale 250 moves the
        // fastest frequencies' phase by up to 0.1 rad. (The action head folds its embeddings at load, in f32.)
        cases.push(c.f16_limit(if scale > 1.0 { 2e-4 } else { F16 }));
    }
    check(cases);
}

#[test]
fn attention_family() {
    let mut cases = vec![
        case("self attention [2,37,48] 3 heads", TRANSCENDENTAL, |b| {
            let (q, k, v) = (b.input(&[2, 37, 48], 1.0), b.input(&[2, 37, 48], 1.0), b.input(&[2, 37, 48], 1.0));
            b.g.attention(q, k, v, None, 3, 0.25)
        }),
        case("cross attention [2,19,64] over 70 keys, shared mask", TRANSCENDENTAL, |b| {
            let (q, k, v) = (b.input(&[2, 19, 64], 1.0), b.input(&[2, 70, 64], 1.0), b.input(&[2, 70, 64], 1.0));
            let mut m = Tensor::randn([19, 70], 1.0, &mut b.rng);
            // A causal-style band of -inf, and one fully masked row.
            for i in 0..19 {
                for j in 0..70 {
                    if j > i + 40 || i == 5 {
                        m.data[i * 70 + j] = f32::NEG_INFINITY;
                    }
                }
            }
            let mask = b.g.weight("mask", m)?;
            b.g.attention(q, k, v, Some(mask), 2, 1.0 / 32f32.sqrt())
        }),
        case("cross attention batched mask [2,5,16] x 3 keys", TRANSCENDENTAL, |b| {
            let (q, k, v) = (b.input(&[2, 5, 16], 1.0), b.input(&[2, 3, 16], 1.0), b.input(&[2, 3, 16], 1.0));
            let mask = b.input(&[2, 5, 3], 1.0);
            b.g.attention(q, k, v, Some(mask), 4, 0.5)
        }),
        // TinyViT's windows: a learned bias per head, shared by every window (batch), and one per batch and head.
        case("window attention [6,49,80] per-head bias [1,5,49,49]", TRANSCENDENTAL, |b| {
            let (q, k, v) = (b.input(&[6, 49, 80], 1.0), b.input(&[6, 49, 80], 1.0), b.input(&[6, 49, 80], 1.0));
            let bias = b.weight(&[1, 5, 49, 49], 1.0);
            b.g.attention(q, k, v, Some(bias), 5, 0.25)
        }),
        case("attention mask [2,3,7,9] per batch and head", TRANSCENDENTAL, |b| {
            let (q, k, v) = (b.input(&[2, 7, 24], 1.0), b.input(&[2, 9, 24], 1.0), b.input(&[2, 9, 24], 1.0));
            let mask = b.input(&[2, 3, 7, 9], 1.0);
            b.g.attention(q, k, v, Some(mask), 3, 0.4)
        }),
        case("attention head_dim 128 [1,20,256] one key", TRANSCENDENTAL, |b| {
            let (q, k, v) = (b.input(&[1, 20, 256], 1.0), b.input(&[1, 1, 256], 1.0), b.input(&[1, 1, 256], 1.0));
            b.g.attention(q, k, v, None, 2, 0.1)
        }),
        // Key tiles of 16 keys (head dims up to 64) and several of them, with a mask per head.
        case("attention head_dim 48 [1,21,96] over 75 keys, mask per head", TRANSCENDENTAL, |b| {
            let (q, k, v) = (b.input(&[1, 21, 96], 1.0), b.input(&[1, 75, 96], 1.0), b.input(&[1, 75, 96], 1.0));
            let mask = b.weight(&[1, 2, 21, 75], 1.0);
            b.g.attention(q, k, v, Some(mask), 2, 0.2)
        }),
        case("attention 130 queries over 17 keys", TRANSCENDENTAL, |b| {
            let (q, k, v) = (b.input(&[1, 130, 24], 1.0), b.input(&[1, 17, 24], 1.0), b.input(&[1, 17, 24], 1.0));
            b.g.attention(q, k, v, None, 1, 0.2)
        }),
        // Past the edge of one query tile at each tile size (32, 16 and 8 queries for head dims up to 32, 64 and
        // 128), with head dims that leave part of the last vec4 of a row empty.
        case("attention head_dim 6 [2,33,12] over 45 keys, 2 heads", TRANSCENDENTAL, |b| {
            let (q, k, v) = (b.input(&[2, 33, 12], 1.0), b.input(&[2, 45, 12], 1.0), b.input(&[2, 45, 12], 1.0));
            b.g.attention(q, k, v, None, 2, 0.4)
        }),
        case("attention head_dim 62 [1,17,124] over 40 keys, 2 heads", TRANSCENDENTAL, |b| {
            let (q, k, v) = (b.input(&[1, 17, 124], 1.0), b.input(&[1, 40, 124], 1.0), b.input(&[1, 40, 124], 1.0));
            b.g.attention(q, k, v, None, 2, 0.13)
        }),
        case("attention head_dim 97 [2,9,194] over 20 keys, shared mask", TRANSCENDENTAL, |b| {
            let (q, k, v) = (b.input(&[2, 9, 194], 1.0), b.input(&[2, 20, 194], 1.0), b.input(&[2, 20, 194], 1.0));
            let mask = b.weight(&[9, 20], 1.0);
            b.g.attention(q, k, v, Some(mask), 2, 0.1)
        }),
    ];
    // ViT-B's heads of 64 (the subgroup attention's wide form on 8-thread subgroups: 8 queries a subgroup, two
    // column runs a thread) past several query blocks, over two key segments.
    cases.push(case("attention head_dim 64 [2,27,128] over 40 + 3 keys, 2 heads", TRANSCENDENTAL, |b| {
        let q = b.input(&[2, 27, 128], 1.0);
        let (k, v) = (b.input(&[2, 40, 128], 1.0), b.input(&[2, 40, 128], 1.0));
        let (k2, v2) = (b.weight(&[2, 3, 128], 1.0), b.weight(&[2, 3, 128], 1.0));
        b.g.attention_split(q, (k, v), (k2, v2), 2, 0.125)
    }));
    cases.push(case("attention over two key segments (70 + 2 keys), 4 heads", TRANSCENDENTAL, |b| {
        let q = b.input(&[2, 19, 64], 1.0);
        let (k, v) = (b.input(&[2, 70, 64], 1.0), b.input(&[2, 70, 64], 1.0));
        let (k2, v2) = (b.weight(&[2, 2, 64], 1.0), b.weight(&[2, 2, 64], 1.0));
        b.g.attention_split(q, (k, v), (k2, v2), 4, 0.25)
    }));
    // The CPU's few-query path (at most 16 queries, head widths of whole 16-lane registers, no mask): key counts
    // that are not multiples of its 8-key blocks, one query, two segments.
    cases.push(case("few-query attention [2,16,128] over 37 keys, 2 heads", TRANSCENDENTAL, |b| {
        let (q, k, v) = (b.input(&[2, 16, 128], 1.0), b.input(&[2, 37, 128], 1.0), b.input(&[2, 37, 128], 1.0));
        b.g.attention(q, k, v, None, 2, 1.0 / 8.0)
    }));
    cases.push(case("few-query attention [1,1,64] over 9 keys, 4 heads", TRANSCENDENTAL, |b| {
        let (q, k, v) = (b.input(&[1, 1, 64], 1.0), b.input(&[1, 9, 64], 1.0), b.input(&[1, 9, 64], 1.0));
        b.g.attention(q, k, v, None, 4, 0.25)
    }));
    // On the 128 x 128 tiles' run the few-query cases also split their keys (a key tile a split) and merge the
    // splits: here a split's keys all masked for one query, and one query masked everywhere.
    cases.push(case("few-query attention [1,4,32] over 50 keys, a split masked out", TRANSCENDENTAL, |b| {
        let (q, k, v) = (b.input(&[1, 4, 32], 1.0), b.input(&[1, 50, 32], 1.0), b.input(&[1, 50, 32], 1.0));
        let mut m = Tensor::randn([4, 50], 1.0, &mut b.rng);
        for j in 0..50 {
            if j < 20 {
                m.data[50 + j] = f32::NEG_INFINITY;
            }
            m.data[3 * 50 + j] = f32::NEG_INFINITY;
        }
        let mask = b.g.weight("mask", m)?;
        b.g.attention(q, k, v, Some(mask), 2, 0.25)
    }));
    cases.push(case("few-query attention [3,13,96] over 29 + 2 keys, 3 heads", TRANSCENDENTAL, |b| {
        let q = b.input(&[3, 13, 96], 1.0);
        let (k, v) = (b.input(&[3, 29, 96], 1.0), b.input(&[3, 29, 96], 1.0));
        let (k2, v2) = (b.weight(&[3, 2, 96], 1.0), b.weight(&[3, 2, 96], 1.0));
        b.g.attention_split(q, (k, v), (k2, v2), 3, 0.2)
    }));
    // One linear's packed output read in place (graph::AttentionCols): q | k | v, k | v, a per-head bias, a head
    // dim of 6 (runs of four across heads), the few-query path, both key segments, the wide form.
    cases.push(case("packed qkv attention [2,37,3x48] 3 heads", TRANSCENDENTAL, |b| {
        let qkv = b.input(&[2, 37, 144], 1.0);
        b.g.attention_qkv(qkv, None, 3, 0.25)
    }));
    cases.push(case("packed qkv window attention [6,49,3x80] per-head bias", TRANSCENDENTAL, |b| {
        let qkv = b.input(&[6, 49, 240], 1.0);
        let bias = b.weight(&[1, 5, 49, 49], 1.0);
        b.g.attention_qkv(qkv, Some(bias), 5, 0.25)
    }));
    cases.push(case("packed qkv attention head_dim 6 [2,33,3x12] 2 heads", TRANSCENDENTAL, |b| {
        let qkv = b.input(&[2, 33, 36], 1.0);
        b.g.attention_qkv(qkv, None, 2, 0.4)
    }));
    cases.push(case("packed kv attention [2,19,64] over [2,70,2x64], shared mask", TRANSCENDENTAL, |b| {
        let (q, kv) = (b.input(&[2, 19, 64], 1.0), b.input(&[2, 70, 128], 1.0));
        let mask = b.weight(&[19, 70], 1.0);
        b.g.attention_kv(q, kv, Some(mask), 2, 1.0 / 32f32.sqrt())
    }));
    cases.push(case("packed few-query attention [1,16,128] over [1,37,2x128]", TRANSCENDENTAL, |b| {
        let (q, kv) = (b.input(&[1, 16, 128], 1.0), b.input(&[1, 37, 256], 1.0));
        b.g.attention_kv(q, kv, None, 2, 1.0 / 8.0)
    }));
    cases.push(case("packed qkv few-query attention [2,16,3x64] 4 heads", TRANSCENDENTAL, |b| {
        let qkv = b.input(&[2, 16, 192], 1.0);
        b.g.attention_qkv(qkv, None, 4, 0.25)
    }));
    cases.push(case("packed kv segments [2,16,64] over 129 + 2 keys, 2 heads", TRANSCENDENTAL, |b| {
        let q = b.input(&[2, 16, 64], 1.0);
        let (kv, kv2) = (b.weight(&[2, 129, 128], 1.0), b.input(&[2, 2, 128], 1.0));
        b.g.attention_split_kv(q, kv, kv2, 2, 0.125)
    }));
    cases.push(case("packed kv segments head_dim 64 [2,27,128] over 40 + 3 keys", TRANSCENDENTAL, |b| {
        let q = b.input(&[2, 27, 128], 1.0);
        let (kv, kv2) = (b.input(&[2, 40, 256], 1.0), b.weight(&[2, 3, 256], 1.0));
        b.g.attention_split_kv(q, kv, kv2, 2, 0.125)
    }));
    // Key counts past one 64-key chunk (70, 130) and head dims past one 64-thread workgroup (128).
    for (bsz, g, s, d, heads) in
        [(2, 12, 9, 32, 4), (1, 5, 16, 64, 1), (3, 7, 4, 12, 3), (1, 3, 70, 128, 1), (2, 4, 130, 96, 2)]
    {
        cases.push(case(
            &format!("grouped attention q[{bsz},{g},{d}] k[..,{s},{d}] {heads} heads"),
            TRANSCENDENTAL,
            |b| {
                let q = b.input(&[bsz, g, d], 1.0);
                let (k, v) = (b.input(&[bsz, g, s, d], 1.0), b.input(&[bsz, g, s, d], 1.0));
                b.g.grouped_attention(q, k, v, heads, 1.0 / ((d / heads) as f32).sqrt())
            },
        ));
    }
    check_forced(cases);
}

#[test]
fn layout_family() {
    let cases = vec![
        case("upsample [2,3,5,7] -> [10,14]", ARITH, |b| {
            let x = b.input(&[2, 3, 5, 7], 1.0);
            b.g.upsample_nearest(x, [10, 14])
        }),
        case("upsample [1,2,5,7] -> [12,9] (non-integer)", ARITH, |b| {
            let x = b.input(&[1, 2, 5, 7], 1.0);
            b.g.upsample_nearest(x, [12, 9])
        }),
        case("resize_bilinear [2,3,5,7] -> [12,9] (up, non-integer)", ARITH, |b| {
            let x = b.input(&[2, 3, 5, 7], 1.0);
            b.g.resize_bilinear(x, [12, 9])
        }),
        case("resize_bilinear [1,4,33,17] -> [8,5] (down)", ARITH, |b| {
            let x = b.input(&[1, 4, 33, 17], 1.0);
            b.g.resize_bilinear(x, [8, 5])
        }),
        case("resize_bilinear [1,2,64,48] -> [256,192] (SAM's 4x)", ARITH, |b| {
            let x = b.input(&[1, 2, 64, 48], 1.0);
            b.g.resize_bilinear(x, [256, 192])
        }),
        case("dilate [2,3,13,11] radius 2", ARITH, |b| {
            let x = b.input(&[2, 3, 13, 11], 1.0);
            b.g.dilate(x, 2)
        }),
        case("dilate a mask [1,2,40,37] radius 3 (the tracker's growth)", ARITH, |b| {
            let x = b.input(&[1, 2, 40, 37], 1.0);
            let mask = b.g.step(x, 1.5, false)?;
            b.g.dilate(mask, 3)
        }),
        case("dilate [1,1,5,7] radius 9 (past the map)", ARITH, |b| {
            let x = b.input(&[1, 1, 5, 7], 1.0);
            b.g.dilate(x, 9)
        }),
        case("dilate [1,2,6,6] radius 0 (a copy)", ARITH, |b| {
            let x = b.input(&[1, 2, 6, 6], 1.0);
            b.g.dilate(x, 0)
        }),
        case("resize_antialiased [2,3,37,23] -> [16,9] (down, non-integer)", ARITH, |b| {
            let x = b.input(&[2, 3, 37, 23], 1.0);
            b.g.resize_antialiased(x, [16, 9])
        }),
        case("resize_antialiased [1,3,13,7] -> [40,21] (up)", ARITH, |b| {
            let x = b.input(&[1, 3, 13, 7], 1.0);
            b.g.resize_antialiased(x, [40, 21])
        }),
        case("resize_antialiased [1,3,480,64] -> [64,64] (7.5x down, rows only)", ARITH, |b| {
            let x = b.input(&[1, 3, 480, 64], 1.0);
            b.g.resize_antialiased(x, [64, 64])
        }),
        case("resample [1,2,9,31] axis 3 -> 1", ARITH, |b| {
            let x = b.input(&[1, 2, 9, 31], 1.0);
            b.g.resample(x, 3, 1)
        }),
        case("permute [2,3,4,5] -> [0,2,3,1]", ARITH, |b| {
            let x = b.input(&[2, 3, 4, 5], 1.0);
            b.g.permute(x, &[0, 2, 3, 1])
        }),
        case("permute rank 6 patch grouping", ARITH, |b| {
            let x = b.input(&[2, 3, 2, 3, 2, 4], 1.0);
            b.g.permute(x, &[0, 1, 3, 2, 4, 5])
        }),
        case("concat axis 1 of three", ARITH, |b| {
            let (x, y, z) = (b.input(&[2, 3, 5], 1.0), b.input(&[2, 4, 5], 1.0), b.input(&[2, 1, 5], 1.0));
            b.g.concat(&[x, y, z], 1)
        }),
        case("concat axis 0", ARITH, |b| {
            let (x, y) = (b.input(&[1, 7], 1.0), b.input(&[3, 7], 1.0));
            b.g.concat(&[x, y], 0)
        }),
        case("slice [3,20,7] axis 1 [4,17)", ARITH, |b| {
            let x = b.input(&[3, 20, 7], 1.0);
            b.g.slice(x, 1, 4, 17)
        }),
        case("reshape views feed a linear", ARITH, |b| {
            let x = b.input(&[6, 20], 1.0);
            let r = b.g.reshape(x, [2, 3, 20])?;
            let w = b.weight(&[20, 20], 0.3);
            let w = b.g.reshape(w, [20, 20])?;
            let y = b.g.linear(r, w, None, None)?;
            b.g.reshape(y, [60, 2])
        }),
    ];
    check(cases);
}

#[test]
fn dispatch_beyond_65535_workgroups_folds_into_2d() {
    // 65535 * 256 + 1000 elements need more than 65535 workgroups of 256 threads.
    let n = 65535 * 256 + 1000;
    let mut g = Graph::new();
    let x = g.input("x", [n]).unwrap();
    let y = g.scale(x, 2.0).unwrap();
    g.output(y);
    let input = Tensor::uniform([n], 1.0, 2.0, &mut Rng::new(7));
    let Some(gpu) = common::gpu() else { return };
    let mut exe = gpu.load(g, GpuOptions { poison: true, ..Default::default() }).unwrap();
    let out = exe.run(std::slice::from_ref(&input)).unwrap();
    let bad = out[0].data.iter().zip(&input.data).filter(|(o, i)| **o != 2.0 * **i).count();
    assert_eq!(bad, 0, "{bad} of {n} elements wrong");
}

#[test]
fn split_attention_equals_attention_over_the_concatenation() {
    let mut rng = Rng::new(5);
    let mut g = Graph::new();
    let q = g.input("q", [2, 9, 32]).unwrap();
    let (k, v) = (g.input("k", [2, 30, 32]).unwrap(), g.input("v", [2, 30, 32]).unwrap());
    let (k2, v2) = (g.input("k2", [2, 3, 32]).unwrap(), g.input("v2", [2, 3, 32]).unwrap());
    let split = g.attention_split(q, (k, v), (k2, v2), 2, 0.3).unwrap();
    let (kc, vc) = (g.concat(&[k, k2], 1).unwrap(), g.concat(&[v, v2], 1).unwrap());
    let joined = g.attention(q, kc, vc, None, 2, 0.3).unwrap();
    g.output(split);
    g.output(joined);
    let inputs: Vec<Tensor> = [[2, 9, 32], [2, 30, 32], [2, 30, 32], [2, 3, 32], [2, 3, 32]]
        .iter()
        .map(|d| Tensor::randn(*d, 1.0, &mut rng))
        .collect();
    let out = CpuExecutable::new(g).unwrap().run(&inputs).unwrap();
    assert!(nmse(&out[0].data, &out[1].data) < 1e-12, "nmse {}", nmse(&out[0].data, &out[1].data));
}

/// Packed attention against dense attention over the packed columns, sliced out: q | k | v, k | v with a mask,
/// two packed key segments. On the CPU and, where there is one, the GPU adapter.
#[test]
fn packed_attention_equals_attention_over_the_sliced_columns() {
    let mut g = Graph::new();
    let d = 24;
    let qkv = g.input("qkv", [2, 11, 3 * d]).unwrap();
    let kv = g.input("kv", [2, 7, 2 * d]).unwrap();
    let kv2 = g.input("kv2", [2, 3, 2 * d]).unwrap();
    let mask = g.input("mask", [11, 7]).unwrap();
    let cols = |g: &mut Graph, t, axis, i: usize| g.slice(t, axis, i * d, (i + 1) * d).unwrap();
    let (q, k, v) = (cols(&mut g, qkv, 2, 0), cols(&mut g, qkv, 2, 1), cols(&mut g, qkv, 2, 2));
    let (k1, v1) = (cols(&mut g, kv, 2, 0), cols(&mut g, kv, 2, 1));
    let (k2, v2) = (cols(&mut g, kv2, 2, 0), cols(&mut g, kv2, 2, 1));
    let pairs = [
        (g.attention_qkv(qkv, None, 3, 0.3).unwrap(), g.attention(q, k, v, None, 3, 0.3).unwrap()),
        (g.attention_kv(q, kv, Some(mask), 2, 0.3).unwrap(), g.attention(q, k1, v1, Some(mask), 2, 0.3).unwrap()),
        (g.attention_split_kv(q, kv, kv2, 2, 0.3).unwrap(), g.attention_split(q, (k1, v1), (k2, v2), 2, 0.3).unwrap()),
    ];
    for (packed, sliced) in pairs {
        g.output(packed);
        g.output(sliced);
    }
    let mut rng = Rng::new(6);
    let inputs: Vec<Tensor> = g.inputs.iter().map(|&i| Tensor::randn(g.shape(i).dims(), 1.0, &mut rng)).collect();
    let compare = |backend: &str, out: &[Tensor]| {
        for (i, pair) in out.chunks(2).enumerate() {
            assert!(pair[0].data.iter().all(|x| x.is_finite()), "{backend} pair {i}: not finite");
            let e = nmse(&pair[0].data, &pair[1].data);
            assert!(e < 1e-12, "{backend} pair {i}: packed against sliced nmse {e}");
        }
    };
    compare("cpu", &CpuExecutable::new(g.clone()).unwrap().run(&inputs).unwrap());
    if let Some(gpu) = common::gpu() {
        let out = gpu.load(g, GpuOptions { poison: true, ..Default::default() }).unwrap().run(&inputs).unwrap();
        compare("gpu", &out);
    }
}

#[test]
fn constant_subgraphs_are_folded_at_load_and_still_correct() {
    // scale(w) depends only on a weight: folded at load; the output itself is such a constant, and x + it is not.
    let mut rng = Rng::new(11);
    let mut g = Graph::new();
    let x = g.input("x", [3, 5]).unwrap();
    let w = g.weight("w", Tensor::randn([3, 5], 1.0, &mut rng)).unwrap();
    let c = g.scale(w, 2.0).unwrap();
    let y = g.add(x, c).unwrap();
    g.output(c);
    g.output(y);
    let xin = Tensor::randn([3, 5], 1.0, &mut rng);
    let wv = match &g.info(w).kind {
        imitdiff::graph::TensorKind::Weight(t) => t.data.clone(),
        _ => unreachable!(),
    };
    let want_c: Vec<f32> = wv.iter().map(|v| 2.0 * v).collect();
    let want_y: Vec<f32> = xin.data.iter().zip(&want_c).map(|(a, b)| a + b).collect();
    let cpu = CpuExecutable::new(g.clone()).unwrap();
    assert_eq!(cpu.graph().nodes.len(), 1, "only the add is left to run");
    let mut cpu = cpu;
    let out = cpu.run(std::slice::from_ref(&xin)).unwrap();
    assert_eq!((out[0].data.clone(), out[1].data.clone()), (want_c.clone(), want_y.clone()));
    if let Some(gpu) = common::gpu() {
        let out = gpu.load(g, GpuOptions { poison: true, ..Default::default() }).unwrap().run(&[xin]).unwrap();
        assert_eq!(out[0].data, want_c);
        assert!(nmse(&out[1].data, &want_y) < 1e-12);
    }
}

#[test]
fn residual_adds_fold_into_the_linear_that_feeds_them_and_nothing_else() {
    use imitdiff::graph::Op;
    let mut rng = Rng::new(12);
    let mut g = Graph::new();
    let x = g.input("x", [4, 6]).unwrap();
    let r = g.input("r", [4, 5]).unwrap();
    let mut weight = |g: &mut Graph, name: &str, dims: &[usize]| g.weight(name, Tensor::randn(dims, 0.5, &mut rng));
    let w = weight(&mut g, "w", &[5, 6]).unwrap();
    let row = weight(&mut g, "row", &[5]).unwrap();
    let a = g.linear(x, w, None, Some(Activation::Silu)).unwrap();
    let fused = g.add(a, r).unwrap(); // folds
    let b = g.linear(x, w, None, None).unwrap();
    let scaled = g.axpby(1.0, b, 2.0, r).unwrap(); // not a plain add
    let c = g.linear(x, w, None, None).unwrap();
    let broadcast = g.add(c, row).unwrap(); // broadcasts
    let d = g.linear(x, w, None, None).unwrap();
    let shared = g.add(r, d).unwrap(); // d is also an output
    for t in [fused, scaled, broadcast, shared, d] {
        g.output(t);
    }
    let folded = imitdiff::backend::fuse_epilogues(g.clone());
    let kinds: Vec<&Op> = folded.nodes.iter().map(|n| &n.op).collect();
    let linear = |residual| Op::Linear { act: None, residual };
    assert_eq!(
        kinds,
        [
            &Op::Linear { act: Some(Activation::Silu), residual: true },
            &linear(false),
            &Op::Add { alpha: 1.0, beta: 2.0 },
            &linear(false),
            &Op::Add { alpha: 1.0, beta: 1.0 },
            &linear(false),
            &Op::Add { alpha: 1.0, beta: 1.0 },
        ]
    );
    // The folded graph computes what the ops did one by one.
    let inputs = [Tensor::randn([4, 6], 1.0, &mut rng), Tensor::randn([4, 5], 1.0, &mut rng)];
    let silu = |v: f32| v / (1.0 + (-v).exp());
    let wv = match &g.info(w).kind {
        imitdiff::graph::TensorKind::Weight(t) => t.data.clone(),
        _ => unreachable!(),
    };
    let mut expect = vec![0.0f32; 4 * 5];
    for i in 0..4 {
        for o in 0..5 {
            let dot: f32 = (0..6).map(|k| inputs[0].data[i * 6 + k] * wv[o * 6 + k]).sum();
            expect[i * 5 + o] = silu(dot) + inputs[1].data[i * 5 + o];
        }
    }
    let out = CpuExecutable::new(g.clone()).unwrap().run(&inputs).unwrap();
    assert!(nmse(&out[0].data, &expect) < 1e-12, "cpu nmse {}", nmse(&out[0].data, &expect));
    if let Some(gpu) = common::gpu() {
        let got = gpu.load(g, GpuOptions { poison: true, ..Default::default() }).unwrap().run(&inputs).unwrap();
        for (k, (a, b)) in got.iter().zip(&out).enumerate() {
            assert!(nmse(&a.data, &b.data) < 1e-10, "output {k}: gpu nmse {}", nmse(&a.data, &b.data));
        }
    }
}

#[test]
fn activations_and_adds_fold_into_the_dense_convolutions_that_feed_them() {
    use imitdiff::graph::Op;
    let mut rng = Rng::new(13);
    let mut g = Graph::new();
    let x = g.input("x", [2, 8, 9, 7]).unwrap();
    let r = g.input("r", [2, 12, 9, 7]).unwrap();
    let mut weight = |g: &mut Graph, name: &str, dims: &[usize]| g.weight(name, Tensor::randn(dims, 0.3, &mut rng));
    let (w3, b3) = (weight(&mut g, "w3", &[12, 8, 3, 3]).unwrap(), weight(&mut g, "b3", &[12]).unwrap());
    let w1 = weight(&mut g, "w1", &[12, 8, 1, 1]).unwrap();
    let wd = weight(&mut g, "wd", &[8, 1, 3, 3]).unwrap();
    // A 3x3 convolution, GELU, plus r: one op (ConvNeXt's and MBConv's pattern, on the implicit GEMM).
    let a = g.conv2d(x, w3, Some(b3), [1, 1], [1, 1], 1).unwrap();
    let a = g.unary(a, Activation::GeluErf).unwrap();
    let a = g.add(r, a).unwrap();
    // A 1x1 convolution (the matmul path) and SiLU, with no bias: one op.
    let b = g.conv2d(x, w1, None, [1, 1], [0, 0], 1).unwrap();
    let b = g.unary(b, Activation::Silu).unwrap();
    // A depthwise convolution keeps its activation; so does a convolution whose output is read elsewhere.
    let c = g.conv2d(x, wd, None, [1, 1], [1, 1], 8).unwrap();
    let c = g.unary(c, Activation::Relu).unwrap();
    let d = g.conv2d(x, w1, None, [1, 1], [0, 0], 1).unwrap();
    let e = g.unary(d, Activation::Relu).unwrap();
    for t in [a, b, c, d, e] {
        g.output(t);
    }
    let folded = imitdiff::backend::fuse_epilogues(g.clone());
    let kinds: Vec<&Op> = folded.nodes.iter().map(|n| &n.op).collect();
    let conv = |pad, groups, act, residual| Op::Conv2d { stride: [1, 1], padding: [pad, pad], groups, act, residual };
    assert_eq!(
        kinds,
        [
            &conv(1, 1, Some(Activation::GeluErf), true),
            &conv(0, 1, Some(Activation::Silu), false),
            &conv(1, 8, None, false),
            &Op::Unary(Activation::Relu),
            &conv(0, 1, None, false),
            &Op::Unary(Activation::Relu),
        ]
    );
    // The folded ops compute what the ops did one by one: the same graph with every intermediate an output too
    // folds nothing.
    let mut unfolded = g.clone();
    for n in &g.nodes {
        unfolded.output(n.output);
    }
    assert_eq!(imitdiff::backend::fuse_epilogues(unfolded.clone()).nodes.len(), g.nodes.len());
    let inputs = [Tensor::randn([2, 8, 9, 7], 1.0, &mut rng), Tensor::randn([2, 12, 9, 7], 1.0, &mut rng)];
    let want = CpuExecutable::new(unfolded).unwrap().run(&inputs).unwrap();
    let got = CpuExecutable::new(g.clone()).unwrap().run(&inputs).unwrap();
    for k in 0..5 {
        assert!(
            nmse(&got[k].data, &want[k].data) < 1e-12,
            "cpu output {k}: nmse {}",
            nmse(&got[k].data, &want[k].data)
        );
    }
    let Some(gpu) = common::gpu() else { return };
    for tiles in [MatmulTiles::Small, MatmulTiles::Large, MatmulTiles::BarrierFree] {
        let opts = GpuOptions { poison: true, matmul_tiles: tiles, ..Default::default() };
        let out = gpu.load(g.clone(), opts).unwrap().run(&inputs).unwrap();
        for k in 0..5 {
            let e = nmse(&out[k].data, &want[k].data);
            assert!(e < 1e-10, "{tiles:?}: gpu output {k}: nmse {e}");
        }
    }
}
