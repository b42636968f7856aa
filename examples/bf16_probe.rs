//! The CPU backend's GEMMs at f32 and at bf16 ([`imitdiff::CpuPrecision::Bf16`]) side by side, alternating in one
//! run, at the shapes the policies run: the ViT's and fusion's linears, the ConvNeXt's 1x1 convolutions, the action
//! head's 16-row linears (weights streamed from memory: 48 distinct ones in turn), and a square product. GFLOP/s of
//! the best of 3 rounds. Where the CPU lacks AVX512-BF16 the bf16 figures are of the plain-Rust kernel.
//! Usage: cargo run --release --example bf16_probe
use imitdiff::backend::cpu::{bf16, conv, few_rows, matmul};
use imitdiff::{CpuPrecision, CpuTier};
use std::time::Instant;

fn main() {
    println!("AVX512-BF16: {}; {} threads; GFLOP/s, best of 3 rounds", bf16::available(), rayon::current_num_threads());
    let value = |i: usize| ((i * 7) % 13) as f32 * 0.01 - 0.06;
    // Linears: rows x k -> n, with `count` distinct weights taken in turn.
    for (rows, k, n, count) in [
        (1024usize, 1024usize, 1024usize, 1usize),
        (788, 768, 3072, 1),
        (788, 3072, 768, 1),
        (16, 512, 2048, 48),
        (16, 512, 512, 48),
    ] {
        let weights: Vec<Vec<f32>> = (0..count).map(|c| (0..n * k).map(|j| value(j + c)).collect()).collect();
        let blocks: Vec<_> = weights.iter().map(|w| matmul::block_columns(w, n, k)).collect();
        let packed: Vec<_> = weights.iter().map(|w| bf16::PackedB::linear_weight(w, n, k)).collect();
        let x: Vec<f32> = (0..rows * k).map(value).collect();
        let mut out = vec![0.0f32; rows * n];
        let flops = 2.0 * (rows * k * n) as f64;
        let rates = alternate(flops, |precision, i| match precision {
            CpuPrecision::F32 => matmul::linear(&x, &blocks[i % count], None, None, k, n, &mut out),
            CpuPrecision::Bf16 => bf16::linear(&x, &packed[i % count], None, None, k, n, &mut out),
        });
        print!("linear {rows} x {k} -> {n} ({count} weights): f32 {:.1}, bf16 {:.1}", rates[0], rates[1]);
        if rows <= few_rows::MAX_ROWS {
            // The f32 kernel the backend runs for weights applied to few rows.
            let strips: Vec<_> = weights.iter().map(|w| few_rows::strip_columns(w, n, k)).collect();
            let tier = CpuTier::current();
            let rates = alternate(flops, |precision, i| match precision {
                CpuPrecision::F32 => few_rows::linear(tier, &x, &strips[i % count], None, None, k, n, &mut out),
                CpuPrecision::Bf16 => bf16::linear(&x, &packed[i % count], None, None, k, n, &mut out),
            });
            print!("; few_rows f32 {:.1}, bf16 {:.1}", rates[0], rates[1]);
        }
        println!();
    }
    // 1x1 convolutions of the ConvNeXt at the real-world preset's 448 px (stages 3, 2 and 1: 28 to 112 px, two cameras).
    for (c, o, side) in [(512usize, 2048usize, 28usize), (2048, 512, 28), (256, 1024, 56), (128, 512, 112)] {
        let x: Vec<f32> = (0..2 * c * side * side).map(value).collect();
        let w: Vec<f32> = (0..o * c).map(value).collect();
        let s = conv::ConvShape::new(&[2, c, side, side], &[o, c, 1, 1], [1, 1], [0, 0], 1);
        let mut out = vec![0.0f32; 2 * o * side * side];
        let flops = 2.0 * (2 * o * c * side * side) as f64;
        let rates = alternate(flops, |precision, _| conv::conv2d_at(precision, &x, &w, None, &s, &mut out));
        println!("conv 1x1 {c} -> {o}, 2 x {side} x {side}: f32 {:.1}, bf16 {:.1}", rates[0], rates[1]);
    }
}

/// GFLOP/s of `run` at f32 and at bf16, the two taking turns for 3 rounds of about 0.3 s each; best round.
fn alternate(flops: f64, mut run: impl FnMut(CpuPrecision, usize)) -> [f64; 2] {
    let reps = ((3e9 / flops) as usize).clamp(3, 10_000);
    let mut best = [0.0f64; 2];
    for _ in 0..3 {
        for (b, precision) in best.iter_mut().zip([CpuPrecision::F32, CpuPrecision::Bf16]) {
            run(precision, 0); // warm-up
            let t = Instant::now();
            for i in 0..reps {
                run(precision, i);
            }
            *b = b.max(flops * reps as f64 / t.elapsed().as_secs_f64() / 1e9);
        }
    }
    best
}
