//! Median time of the CPU backend's f32 matmul at one shape, printed as one JSON line. tools/bench/compare_matmul.py
//! runs it alternately with PyTorch so that both are measured side by side in one run.
//! Usage: cargo run --release --example matmul_timing -- [M K N] [seconds]

use imitdiff::backend::cpu::matmul;
use imitdiff::{Rng, Tensor};
use std::time::Instant;

fn main() {
    let args: Vec<usize> = std::env::args().skip(1).filter_map(|a| a.parse().ok()).collect();
    let (m, k, n) = match args.as_slice() {
        [m, k, n, ..] => (*m, *k, *n),
        _ => (1024, 1024, 1024),
    };
    let seconds = args.get(3).copied().unwrap_or(2) as f64;
    let mut rng = Rng::new(0);
    let (a, b) = (Tensor::randn([m, k], 1.0, &mut rng), Tensor::randn([k, n], 1.0, &mut rng));
    let mut out = vec![0.0f32; m * n];
    for _ in 0..3 {
        matmul::matmul(&a.data, &b.data, 1, m, k, n, false, false, &mut out);
    }
    let mut times = Vec::new();
    let start = Instant::now();
    while start.elapsed().as_secs_f64() < seconds || times.len() < 10 {
        let t = Instant::now();
        matmul::matmul(&a.data, &b.data, 1, m, k, n, false, false, &mut out);
        times.push(t.elapsed().as_secs_f64());
    }
    times.sort_by(f64::total_cmp);
    let median = times[times.len() / 2];
    let gflops = 2.0 * (m * k * n) as f64 / median / 1e9;
    println!(
        "{{\"shape\": \"{m}x{k}x{n}\", \"median_ms\": {:.4}, \"gflops\": {gflops:.1}, \"threads\": {}}}",
        median * 1e3,
        rayon::current_num_threads()
    );
}
