//! Activations, broadcasting binary ops, scaling and softmax.

use crate::graph::Activation;
use crate::tensor::Shape;
use rayon::prelude::*;

const CHUNK: usize = 1 << 14;

/// erf by Abramowitz & Stegun 7.1.26 in f64 (absolute error below 1.5e-7); std has no stable erf, and the WGSL
/// kernel uses the same formula.
pub fn erf(x: f32) -> f32 {
    let x = x as f64;
    let t = 1.0 / (1.0 + 0.327_591_1 * x.abs());
    let y = 1.0
        - (((((1.061_405_429 * t - 1.453_152_027) * t) + 1.421_413_741) * t - 0.284_496_736) * t + 0.254_829_592)
            * t
            * (-x * x).exp();
    (if x >= 0.0 { y } else { -y }) as f32
}

pub fn activation(x: f32, act: Activation) -> f32 {
    match act {
        Activation::GeluErf => 0.5 * x * (1.0 + erf(x * std::f32::consts::FRAC_1_SQRT_2)),
        Activation::GeluTanh => {
            let c = (2.0 / std::f32::consts::PI).sqrt();
            0.5 * x * (1.0 + (c * (x + 0.044_715 * x * x * x)).tanh())
        }
        Activation::QuickGelu => x / (1.0 + (-1.702 * x).exp()),
        Activation::Silu => x / (1.0 + (-x).exp()),
        // softplus with PyTorch's threshold of 20.
        Activation::Mish => x * (if x > 20.0 { x } else { x.exp().ln_1p() }).tanh(),
    }
}

pub fn apply_activation(data: &mut [f32], act: Activation) {
    data.par_chunks_mut(CHUNK).for_each(|c| c.iter_mut().for_each(|v| *v = activation(*v, act)));
}

pub fn unary(x: &[f32], act: Activation, out: &mut [f32]) {
    out.par_chunks_mut(CHUNK).zip(x.par_chunks(CHUNK)).for_each(|(o, i)| {
        o.iter_mut().zip(i).for_each(|(o, &i)| *o = activation(i, act));
    });
}

pub fn map(x: &[f32], f: impl Fn(f32) -> f32 + Sync, out: &mut [f32]) {
    out.par_chunks_mut(CHUNK).zip(x.par_chunks(CHUNK)).for_each(|(o, i)| {
        o.iter_mut().zip(i).for_each(|(o, &i)| *o = f(i));
    });
}

/// Strides of `s` seen through broadcasting into `out` (0 along broadcast dims), right-aligned.
pub fn broadcast_strides(s: &Shape, out: &Shape) -> Vec<usize> {
    let st = s.strides();
    let off = out.rank() - s.rank();
    (0..out.rank()).map(|i| if i < off || s.dims()[i - off] == 1 { 0 } else { st[i - off] }).collect()
}

pub fn binary(
    a: &[f32],
    sa: &Shape,
    b: &[f32],
    sb: &Shape,
    so: &Shape,
    f: impl Fn(f32, f32) -> f32 + Sync,
    out: &mut [f32],
) {
    // Fast paths: equal shapes (residual adds, sampler updates), and b repeating over a's trailing dims (biases,
    // positional and layer-scale parameters). Both skip the per-element index arithmetic.
    let trailing = |s: &Shape| s.numel() > 0 && so.dims().ends_with(s.dims()) || s.dims().iter().all(|&d| d == 1);
    if sa == so && trailing(sb) {
        let period = sb.numel();
        out.par_chunks_mut(CHUNK).zip(a.par_chunks(CHUNK)).enumerate().for_each(|(c, (o, a))| {
            let start = c * CHUNK;
            for (j, (o, &x)) in o.iter_mut().zip(a).enumerate() {
                *o = f(x, b[(start + j) % period]);
            }
        });
        return;
    }
    let (ta, tb) = (broadcast_strides(sa, so), broadcast_strides(sb, so));
    let dims = so.dims().to_vec();
    out.par_chunks_mut(CHUNK).enumerate().for_each(|(c, o)| {
        for (j, o) in o.iter_mut().enumerate() {
            let mut rem = c * CHUNK + j;
            let (mut ia, mut ib) = (0, 0);
            for d in (0..dims.len()).rev() {
                let i = rem % dims[d];
                rem /= dims[d];
                ia += i * ta[d];
                ib += i * tb[d];
            }
            *o = f(a[ia], b[ib]);
        }
    });
}

pub fn softmax(x: &[f32], n: usize, out: &mut [f32]) {
    out.par_chunks_mut(n).zip(x.par_chunks(n)).for_each(|(o, i)| softmax_row(i, o));
}

pub fn softmax_row(x: &[f32], out: &mut [f32]) {
    let m = x.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
    if m == f32::NEG_INFINITY {
        // Every entry masked: the row gets zeros (the fused attention kernels do the same).
        out.fill(0.0);
        return;
    }
    let mut sum = 0.0;
    for (o, &v) in out.iter_mut().zip(x) {
        *o = (v - m).exp();
        sum += *o;
    }
    let inv = 1.0 / sum;
    out.iter_mut().for_each(|o| *o *= inv);
}
