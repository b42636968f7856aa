//! Throughput of the CPU backend's linear layer with few rows (the action head's 16 queries), streaming 48 distinct
//! weights (as a decoder does), with and without bias, or reusing one (hot in cache). A probe for kernel work:
//! compare with what `IMITDIFF_PROFILE=shapes` reports inside a real graph.
//! Usage: cargo run --release --example linear_probe
use imitdiff::backend::cpu::matmul;
use std::time::Instant;
fn main() {
    let (k, count) = (512usize, 48usize);
    for n in [512usize, 2048] {
        let ws: Vec<Vec<f32>> = (0..count)
            .map(|i| {
                matmul::block_columns(&(0..k * n).map(|j| ((i * 7 + j) % 13) as f32 * 0.01).collect::<Vec<_>>(), n, k)
            })
            .collect();
        let x = vec![0.5f32; 16 * k];
        let mut out = vec![0.0f32; 16 * n];
        rayon::scope(|_| {
            for rows in [1usize, 16] {
                for (hot, bias) in [(false, None), (false, Some(vec![0.1f32; n])), (true, None)] {
                    let (xs, o) = (&x[..rows * k], &mut out[..rows * n]);
                    let reps = 5;
                    let t = Instant::now();
                    for _ in 0..reps {
                        for i in 0..count {
                            matmul::linear(xs, &ws[if hot { 0 } else { i }], bias.as_deref(), None, k, n, o);
                        }
                    }
                    let s = t.elapsed().as_secs_f64() / (reps * count) as f64;
                    let gflops = 2.0 * (rows * k * n) as f64 / s / 1e9;
                    println!(
                        "{rows}x{k}x{n} hot={hot:<5} bias={:<5}: {:.3} ms, {gflops:.1} GFLOP/s, {:.1} GB/s",
                        bias.is_some(),
                        s * 1e3,
                        (k * n * 4) as f64 / s / 1e9
                    );
                }
            }
        });
    }
}
