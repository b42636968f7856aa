//! Activations, broadcasting binary ops, scaling and softmax.

use crate::graph::Activation;
use crate::tensor::Shape;
use rayon::prelude::*;

const CHUNK: usize = 1 << 14;

/// erf by Abramowitz & Stegun 7.1.28, 1 - 1 / (1 + a1 x + ... + a6 x^6)^16 (absolute error below 3e-7): no exp, so
/// loops over it vectorise; std has no stable erf, and the WGSL kernel uses the same formula.
#[inline(always)]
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

/// e^x by range reduction (x = n ln 2 + r, |r| <= ln 2 / 2) and a degree-6 Taylor polynomial of e^r (truncation
/// below 4e-8 relative), with 2^n built from its exponent bits; arguments clamp to [-87.3, 88.3], so e^x never
/// overflows and is at least 2^-126. No calls and no branches, so loops over it vectorise; libm's expf, called per
/// element, was most of the softmax time. NaN stays NaN.
#[inline(always)]
pub fn exp(x: f32) -> f32 {
    const LOG2_E: f32 = std::f32::consts::LOG2_E;
    // ln 2 split in two, so that n * LN2_HI is exact for |n| <= 128.
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    // Adding 1.5 * 2^23 rounds to the nearest integer n (a plain add, where round() is a call), and leaves n in the
    // low mantissa bits: the integer comes out by subtracting bit patterns (`as i32` saturates, which is scalar).
    const ROUND: f32 = 12_582_912.0;
    let x = if x < -87.3 { -87.3 } else { x };
    let x = if x > 88.3 { 88.3 } else { x };
    let t = x * LOG2_E + ROUND;
    let n = t - ROUND;
    let ni = (t.to_bits() as i32).wrapping_sub(ROUND.to_bits() as i32);
    let r = x - n * LN2_HI - n * LN2_LO;
    let p = 1.0 + r * (1.0 + r * (0.5 + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0))))));
    p * f32::from_bits((ni.wrapping_add(127) << 23) as u32)
}

#[inline(always)]
pub fn activation(x: f32, act: Activation) -> f32 {
    match act {
        Activation::GeluErf => 0.5 * x * (1.0 + erf(x * std::f32::consts::FRAC_1_SQRT_2)),
        Activation::GeluTanh => {
            let c = (2.0 / std::f32::consts::PI).sqrt();
            0.5 * x * (1.0 + (c * (x + 0.044_715 * x * x * x)).tanh())
        }
        // `exp` (not std's, a libm call per element) keeps these loops vectorised; its clamp only moves results
        // that are already within an ulp of x or of 0.
        Activation::QuickGelu => x / (1.0 + exp(-1.702 * x)),
        Activation::Silu => x / (1.0 + exp(-x)),
        // softplus with PyTorch's threshold of 20.
        Activation::Mish => x * (if x > 20.0 { x } else { x.exp().ln_1p() }).tanh(),
        Activation::Relu => x.max(0.0),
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
            Activation::Relu => {
                let $f = |x: f32| activation(x, Activation::Relu);
                $body
            }
        }
    };
}

pub fn apply_activation(data: &mut [f32], act: Activation) {
    data.par_chunks_mut(CHUNK).for_each(|c| activate_in_place(c, act));
}

/// out += r, in parallel chunks (a fused linear's residual).
pub fn add_in_place(out: &mut [f32], r: &[f32]) {
    out.par_chunks_mut(CHUNK)
        .zip(r.par_chunks(CHUNK))
        .for_each(|(o, r)| o.iter_mut().zip(r).for_each(|(o, r)| *o += r));
}

pub fn unary(x: &[f32], act: Activation, out: &mut [f32]) {
    out.par_chunks_mut(CHUNK).zip(x.par_chunks(CHUNK)).for_each(|(o, x)| activate(x, o, act));
}

multiversion! {
fn activate_in_place(data: &mut [f32], act: Activation) {
    with_activation!(act, |f| {
        for v in data.iter_mut() {
            *v = f(*v);
        }
    })
}
}

multiversion! {
fn activate(x: &[f32], out: &mut [f32], act: Activation) {
    with_activation!(act, |f| {
        for (o, &x) in out.iter_mut().zip(x) {
            *o = f(x);
        }
    })
}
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
    // index is (i / inner) % b.len(): the output splits into runs that pair with a slice of b (inner = 1) or with
    // one element of it, and each run is a plain loop that vectorises.
    if sa == so {
        if let Some(inner) = block_broadcast(sb, so) {
            let period = sb.numel();
            out.par_chunks_mut(CHUNK).zip(a.par_chunks(CHUNK)).enumerate().for_each(|(c, (o, a))| {
                let mut i = 0;
                while i < o.len() {
                    let at = c * CHUNK + i;
                    let (o, a) = (&mut o[i..], &a[i..]);
                    let len = if inner == 1 {
                        let bs = &b[at % period..];
                        o.iter_mut().zip(a).zip(bs).for_each(|((o, &x), &y)| *o = f(x, y));
                        bs.len().min(o.len())
                    } else {
                        let (y, len) = (b[(at / inner) % period], (inner - at % inner).min(o.len()));
                        o[..len].iter_mut().zip(a).for_each(|(o, &x)| *o = f(x, y));
                        len
                    };
                    i += len;
                }
            });
            return;
        }
    }
    // General broadcasting, row by row of the output's last dim: each row's starts are unravelled once, and
    // along the row each operand either advances (stride 1) or repeats one element (stride 0).
    let (ta, tb) = (broadcast_strides(sa, so), broadcast_strides(sb, so));
    let dims = so.dims().to_vec();
    let rank = dims.len();
    let inner = dims[rank - 1];
    let rows_per_task = CHUNK.div_ceil(inner).max(1);
    out.par_chunks_mut(inner * rows_per_task).enumerate().for_each(|(c, o)| {
        for (j, row) in o.chunks_mut(inner).enumerate() {
            let mut rem = c * rows_per_task + j;
            let (mut ia, mut ib) = (0, 0);
            for d in (0..rank - 1).rev() {
                let i = rem % dims[d];
                rem /= dims[d];
                ia += i * ta[d];
                ib += i * tb[d];
            }
            match (ta[rank - 1], tb[rank - 1]) {
                (1, 1) => row.iter_mut().zip(&a[ia..]).zip(&b[ib..]).for_each(|((o, &x), &y)| *o = f(x, y)),
                (1, _) => row.iter_mut().zip(&a[ia..]).for_each(|(o, &x)| *o = f(x, b[ib])),
                (_, 1) => row.iter_mut().zip(&b[ib..]).for_each(|(o, &y)| *o = f(a[ia], y)),
                _ => row.iter_mut().for_each(|o| *o = f(a[ia], b[ib])),
            }
        }
    });
}

pub fn softmax(x: &[f32], n: usize, out: &mut [f32]) {
    // Several rows per task, so that short rows do not cost a task each.
    let rows = (CHUNK / n).max(1);
    out.par_chunks_mut(n * rows).zip(x.par_chunks(n * rows)).for_each(|(o, x)| softmax_rows(x, n, o));
}

multiversion! {
fn softmax_rows(x: &[f32], n: usize, out: &mut [f32]) {
    for (o, x) in out.chunks_mut(n).zip(x.chunks(n)) {
        softmax_row(x, o);
    }
}
}

#[inline(always)]
pub fn softmax_row(x: &[f32], out: &mut [f32]) {
    // Eight lanes for the max and the sum: a single accumulator is a dependency chain that cannot vectorise. Plain
    // `for` loops: iterator adapters' folds were not inlined into the multiversioned callers (nor vectorised).
    let mut lanes = [f32::NEG_INFINITY; 8];
    let (whole, rest) = x.split_at(x.len() / 8 * 8);
    for chunk in whole.chunks_exact(8) {
        for l in 0..8 {
            lanes[l] = if chunk[l] > lanes[l] { chunk[l] } else { lanes[l] };
        }
    }
    let m = lanes.iter().chain(rest).cloned().fold(f32::NEG_INFINITY, f32::max);
    if m == f32::NEG_INFINITY {
        // Every entry masked: the row gets zeros (the fused attention kernels do the same).
        out.fill(0.0);
        return;
    }
    for (o, &v) in out.iter_mut().zip(x) {
        *o = if v == f32::NEG_INFINITY { 0.0 } else { exp(v - m) };
    }
    let mut sums = [0.0f32; 8];
    let (whole, rest) = out.split_at(out.len() / 8 * 8);
    for chunk in whole.chunks_exact(8) {
        for l in 0..8 {
            sums[l] += chunk[l];
        }
    }
    let inv = 1.0 / (sums.iter().sum::<f32>() + rest.iter().sum::<f32>());
    for o in out.iter_mut() {
        *o *= inv;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_matches_f64_over_the_softmax_range() {
        let mut worst = 0.0f64;
        for i in 0..=200_000 {
            let x = -87.0 + 175.0 * i as f32 / 200_000.0;
            let (got, want) = (exp(x) as f64, (x as f64).exp());
            worst = worst.max((got - want).abs() / want);
        }
        assert!(worst < 1e-6, "worst relative error {worst:e}");
        assert!(exp(f32::NAN).is_nan());
        assert!(exp(f32::NEG_INFINITY) >= 0.0 && exp(f32::NEG_INFINITY) < 1e-37);
        assert!(exp(1000.0).is_finite());
    }

    #[test]
    fn softmax_row_sums_to_one_skips_masked_and_propagates_nan() {
        let x = [1.0, f32::NEG_INFINITY, -3.0, 0.5, 2.0, 7.0, -1.0, 0.0, 3.0];
        let mut out = [f32::NAN; 9];
        softmax_row(&x, &mut out);
        assert!((out.iter().sum::<f32>() - 1.0).abs() < 1e-6 && out[1] == 0.0);
        let m = x.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
        let z: f64 = x.iter().map(|&v| ((v - m) as f64).exp()).sum();
        for (o, &v) in out.iter().zip(&x) {
            assert!((*o as f64 - ((v - m) as f64).exp() / z).abs() < 1e-6);
        }
        let mut poisoned = x;
        poisoned[3] = f32::NAN;
        softmax_row(&poisoned, &mut out);
        assert!(out.iter().all(|v| v.is_nan()));
    }
}
