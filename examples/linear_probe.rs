//! Throughput of the CPU backend's linear layer with few rows (the action head's 16 queries), streaming 48 distinct
//! weights (as a decoder does) or reusing one (hot in cache): gemm beside the weight-streaming `few_rows` kernel at
//! every SIMD tier this CPU runs, alternating in one run. A probe for kernel work: compare with what
//! `IMITDIFF_PROFILE=shapes` reports inside a real graph.
//! Usage: cargo run --release --example linear_probe
use imitdiff::backend::cpu::{few_rows, matmul};
use imitdiff::CpuTier;
use std::time::Instant;

fn main() {
    let (count, rounds) = (48usize, 3usize);
    println!("SIMD tiers: {:?}; {} threads", CpuTier::available(), rayon::current_num_threads());
    // The demo policy's 64-wide head, and paper-like widths.
    for (k, n) in [(64usize, 64usize), (64, 256), (512, 512), (512, 2048)] {
        let reps = (1 << 26) / (k * n * count) + 1;
        let weights: Vec<Vec<f32>> =
            (0..count).map(|i| (0..k * n).map(|j| ((i * 7 + j) % 13) as f32 * 0.01).collect()).collect();
        let blocks: Vec<_> = weights.iter().map(|w| matmul::block_columns(w, n, k)).collect();
        let strips: Vec<_> = weights.iter().map(|w| few_rows::strip_columns(w, n, k)).collect();
        let x = vec![0.5f32; 16 * k];
        let mut out = vec![0.0f32; 16 * n];
        for rows in [4usize, 16] {
            for hot in [false, true] {
                let (xs, o) = (&x[..rows * k], &mut out[..rows * n]);
                type Kernel<'a> = Box<dyn FnMut(usize, &mut [f32]) + 'a>;
                let mut kernels: Vec<(String, Kernel)> =
                    vec![("gemm".into(), Box::new(|i, o| matmul::linear(xs, &blocks[i], None, None, k, n, o)))];
                for tier in CpuTier::available() {
                    let strips = &strips;
                    kernels.push((
                        format!("few_rows {tier}"),
                        Box::new(move |i, o| few_rows::linear(tier, xs, &strips[i], None, None, k, n, o)),
                    ));
                }
                // Rounds alternate the kernels, so that the machine's drift falls on all of them; best round.
                let mut best = vec![f64::INFINITY; kernels.len()];
                for _ in 0..rounds {
                    for (b, (_, run)) in best.iter_mut().zip(kernels.iter_mut()) {
                        let t = Instant::now();
                        for _ in 0..reps {
                            for i in 0..count {
                                run(if hot { 0 } else { i }, o);
                            }
                        }
                        *b = b.min(t.elapsed().as_secs_f64() / (reps * count) as f64);
                    }
                }
                for ((name, _), s) in kernels.iter().zip(&best) {
                    let gflops = 2.0 * (rows * k * n) as f64 / s / 1e9;
                    println!(
                        "{rows}x{k}x{n} hot={hot:<5} {name:<16}: {:.3} ms, {gflops:.1} GFLOP/s, {:.1} GB/s of weights",
                        s * 1e3,
                        (k * n * 4) as f64 / s / 1e9
                    );
                }
            }
        }
    }
}
