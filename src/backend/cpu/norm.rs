//! Layer norms (last dim, and channels of NCHW maps), two-pass mean and variance in f32 as PyTorch does.

use rayon::prelude::*;

/// Sum with eight independent accumulators, so the compiler can vectorise it (one f32 accumulator is a chain).
#[inline(always)]
fn sum8(v: &[f32]) -> f32 {
    let mut acc = [0.0f32; 8];
    let (whole, rest) = v.split_at(v.len() / 8 * 8);
    for chunk in whole.chunks_exact(8) {
        for l in 0..8 {
            acc[l] += chunk[l];
        }
    }
    acc.iter().sum::<f32>() + rest.iter().sum::<f32>()
}

pub fn layer_norm(x: &[f32], w: Option<&[f32]>, b: Option<&[f32]>, n: usize, eps: f32, out: &mut [f32]) {
    // Several rows per task, so that short rows do not cost a task each, and a tensor as small as the action
    // head's 16 x 512 stays on one thread (waking a second one costs 7-20 us here, more than the work).
    let rows = ((1 << 14) / n).max(1);
    out.par_chunks_mut(n * rows).zip(x.par_chunks(n * rows)).for_each(|(o, x)| layer_norm_rows(x, w, b, n, eps, o));
}

multiversion! {
fn layer_norm_rows(x: &[f32], w: Option<&[f32]>, b: Option<&[f32]>, n: usize, eps: f32, out: &mut [f32]) {
    for (o, x) in out.chunks_mut(n).zip(x.chunks(n)) {
        let mean = sum8(x) / n as f32;
        // The squared deviations go through `o` first, so both passes are plain vectorisable loops.
        for (o, &v) in o.iter_mut().zip(x) {
            *o = (v - mean) * (v - mean);
        }
        let inv = 1.0 / (sum8(o) / n as f32 + eps).sqrt();
        for (o, &v) in o.iter_mut().zip(x) {
            *o = (v - mean) * inv;
        }
        if let Some(w) = w {
            for (o, &w) in o.iter_mut().zip(w) {
                *o *= w;
            }
        }
        if let Some(b) = b {
            for (o, &b) in o.iter_mut().zip(b) {
                *o += b;
            }
        }
    }
}
}

/// Over C of [N, C, H, W], per pixel (timm's LayerNorm2d).
pub fn layer_norm2d(x: &[f32], w: Option<&[f32]>, b: Option<&[f32]>, dims: [usize; 4], eps: f32, out: &mut [f32]) {
    let [_, c, h, wd] = dims;
    let hw = h * wd;
    out.par_chunks_mut(c * hw).zip(x.par_chunks(c * hw)).for_each(|(o, x)| {
        let mut mean = vec![0.0f32; hw];
        let mut var = vec![0.0f32; hw];
        for ch in 0..c {
            mean.iter_mut().zip(&x[ch * hw..(ch + 1) * hw]).for_each(|(m, v)| *m += v);
        }
        mean.iter_mut().for_each(|m| *m /= c as f32);
        for ch in 0..c {
            for (p, v) in x[ch * hw..(ch + 1) * hw].iter().enumerate() {
                var[p] += (v - mean[p]) * (v - mean[p]);
            }
        }
        let inv: Vec<f32> = var.iter().map(|v| 1.0 / (v / c as f32 + eps).sqrt()).collect();
        for ch in 0..c {
            let (g, bb) = (w.map_or(1.0, |w| w[ch]), b.map_or(0.0, |b| b[ch]));
            for p in 0..hw {
                o[ch * hw + p] = (x[ch * hw + p] - mean[p]) * inv[p] * g + bb;
            }
        }
    });
}
