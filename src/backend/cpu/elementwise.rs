//! Activations, broadcasting binary ops, scaling and softmax.

use crate::graph::Activation;
use crate::tensor::Shape;
use rayon::prelude::*;

const CHUNK: usize = 1 << 14;

/// erf by Abramowitz & Stegun 7.1.28, 1 - 1 / (1 + a1 x + ... + a6 x^6)^16 (absolute error below 3e-7): no exp, so
/// loops over it vectorise; std has no stable erf, and the WGSL kernel uses the same formula.
pub fn erf(x: f32) -> f32 {
    let a = x.abs();
    let p = 1.0
        + a * (0.070_523_08
            + a * (0.042_282_01
                + a * (0.009_270_527 + a * (0.000_152_014_3 + a * (0.000_276_567_2 + a * 0.000_043_063_8)))));
    let p2 = p * p;
    let p4 = p2 * p2;
    let p8 = p4 * p4;
    let y = 1.0 - 1.0 / (p8 * p8);
    if x >= 0.0 {
        y
    } else {
        -y
    }
}

#[inline(always)]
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

/// Expands `$body` once per activation with `$f` bound to a closure for that activation alone, so that each loop is
/// compiled (and vectorised) for one activation instead of matching per element.
macro_rules! with_activation {
    ($act:expr, |$f:ident| $body:expr) => {
        match $act {
            Activation::GeluErf => {
                let $f = |x: f32| activation(x, Activation::GeluErf);
                $body
            }
            Activation::GeluTanh => {
                let $f = |x: f32| activation(x, Activation::GeluTanh);
                $body
            }
            Activation::QuickGelu => {
                let $f = |x: f32| activation(x, Activation::QuickGelu);
                $body
            }
            Activation::Silu => {
                let $f = |x: f32| activation(x, Activation::Silu);
                $body
            }
            Activation::Mish => {
                let $f = |x: f32| activation(x, Activation::Mish);
                $body
            }
        }
    };
}

pub fn apply_activation(data: &mut [f32], act: Activation) {
    with_activation!(act, |f| data.par_chunks_mut(CHUNK).for_each(|c| c.iter_mut().for_each(|v| *v = f(*v))))
}

pub fn unary(x: &[f32], act: Activation, out: &mut [f32]) {
    with_activation!(act, |f| map(x, f, out))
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

/// For b broadcast into `out`: Some(inner) when b's dims, right-aligned, are 1 except for one contiguous run equal
/// to out's dims there; `inner` is the product of out's dims after the run.
fn block_broadcast(b: &Shape, out: &Shape) -> Option<usize> {
    let off = out.rank().checked_sub(b.rank())?;
    let dims = |i: usize| if i < off { 1 } else { b.dims()[i - off] };
    let real: Vec<usize> = (0..out.rank()).filter(|&i| dims(i) != 1).collect();
    let (first, last) = match (real.first(), real.last()) {
        (Some(&f), Some(&l)) => (f, l),
        _ => return Some(out.numel()), // a scalar: b[0] everywhere
    };
    if (first..=last).any(|i| dims(i) != out.dims()[i]) {
        return None;
    }
    Some(out.dims()[last + 1..].iter().product())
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
    // Fast path: a has the output's shape and b's dims (right-aligned) are 1s around one run that matches the
    // output's dims there (equal shapes, biases [D], positional embeddings, per-channel [C, 1, 1] scales). Then b's
    // index is (i / inner) % b.len(), with no per-dimension arithmetic.
    if sa == so {
        if let Some(inner) = block_broadcast(sb, so) {
            let period = sb.numel();
            out.par_chunks_mut(CHUNK).zip(a.par_chunks(CHUNK)).enumerate().for_each(|(c, (o, a))| {
                let start = c * CHUNK;
                for (j, (o, &x)) in o.iter_mut().zip(a).enumerate() {
                    *o = f(x, b[((start + j) / inner) % period]);
                }
            });
            return;
        }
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
