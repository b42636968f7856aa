//! A linear layer for few rows (the action head's 16 queries), which streams each weight once, with software
//! prefetch, while all the rows' accumulators stay in registers. For 16 rows gemm packs each weight block before it
//! multiplies, and its reads of a weight that is not in cache ran at 6.5-10.5 GB/s here, where this stream ran at
//! 10-15; the action head's evaluations are bound by those bytes (112 MB of weights per evaluation, paper-sized).
//! AVX-512F only (runtime-detected); elsewhere `matmul::linear` keeps to gemm.
//!
//! The weight is arranged by `strip_columns` (16 output columns per strip, each strip [K, 16] contiguous, so a
//! strip is read front to back), the rows by `pack_rows` ([K, 16]: the 16 rows' k-th inputs on one cache line).

use super::elementwise::apply_activation;
use super::matmul::{SharedOut, PARALLEL_MIN_MACS};
use crate::graph::Activation;
use rayon::prelude::*;

/// Rows per pass: 16 accumulators, the weight vector and the broadcasts fit AVX-512's 32 registers.
pub const MAX_ROWS: usize = 16;

/// Whether `linear` can run here.
pub fn available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::is_x86_feature_detected!("avx512f")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// A linear weight [N, K] (PyTorch's layout) as `linear` reads it: strips of 16 output columns, each [K, 16]
/// contiguous, the last one zero-padded.
pub fn strip_columns(w_nk: &[f32], n: usize, k: usize) -> Vec<f32> {
    let mut out = vec![0.0; n.div_ceil(16) * k * 16];
    for j in 0..n {
        for kk in 0..k {
            out[((j / 16) * k + kk) * 16 + j % 16] = w_nk[j * k + kk];
        }
    }
    out
}

/// Rows [r0, r0 + MAX_ROWS) of x [rows, K] as [K, MAX_ROWS], missing rows zero.
fn pack_rows(x: &[f32], k: usize, r0: usize) -> Vec<f32> {
    let rows = x.len() / k;
    let mut out = vec![0.0; k * MAX_ROWS];
    for r in r0..rows.min(r0 + MAX_ROWS) {
        for (kk, &v) in x[r * k..(r + 1) * k].iter().enumerate() {
            out[kk * MAX_ROWS + r - r0] = v;
        }
    }
    out
}

/// y [rows, N] = act(x [rows, K] W^T + b), `w` as `strip_columns` arranges it: strips split across threads, rows
/// in passes of MAX_ROWS. Panics unless `available()`.
pub fn linear(
    x: &[f32],
    w: &[f32],
    bias: Option<&[f32]>,
    act: Option<Activation>,
    k: usize,
    n: usize,
    out: &mut [f32],
) {
    let rows = x.len() / k;
    let strips = n.div_ceil(16);
    assert!(available(), "few_rows::linear needs AVX-512F");
    assert!(w.len() == strips * 16 * k && out.len() == rows * n && bias.is_none_or(|b| b.len() == n));
    let dst = SharedOut(out.as_mut_ptr());
    for r0 in (0..rows).step_by(MAX_ROWS) {
        let packed = pack_rows(x, k, r0);
        let pass = (rows - r0).min(MAX_ROWS);
        let part = |range: std::ops::Range<usize>| {
            let dst = dst;
            #[cfg(target_arch = "x86_64")]
            // SAFETY: AVX-512F was checked; each part writes the columns of its own strips, and the assertions
            // above bound w, out and bias (`packed` holds k x MAX_ROWS).
            unsafe {
                let out = dst.0.add(r0 * n);
                avx512::strips(packed.as_ptr(), pass, k, w.as_ptr(), range, bias.map(|b| b.as_ptr()), out, n)
            }
            #[cfg(not(target_arch = "x86_64"))]
            let _ = (dst, range, pass, &packed);
        };
        let threads = rayon::current_num_threads();
        if threads > 1 && strips > 1 && pass * n * k >= PARALLEL_MIN_MACS {
            let per = strips.div_ceil(threads);
            (0..threads).into_par_iter().for_each(|t| part(t * per..((t + 1) * per).min(strips)));
        } else {
            part(0..strips);
        }
    }
    if let Some(act) = act {
        apply_activation(out, act);
    }
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use super::MAX_ROWS;
    use std::arch::x86_64::*;

    /// How far ahead of the multiply-adds the weight stream is prefetched, in floats (64 cache lines; of 128 to 4096
    /// tried, 1024 streamed fastest here).
    const PREFETCH_AHEAD: usize = 1024;

    /// out[r, j] = bias[j] + sum_k xp[k, r] w[k, j] for r < rows (at most MAX_ROWS) and the columns of `strips`;
    /// `xp` from `pack_rows`, `w` from `strip_columns`, `out` with row stride n.
    ///
    /// # Safety
    /// AVX-512F must be available; xp holds k x MAX_ROWS, w the strips of k x 16, out reaches (rows - 1) * n + n,
    /// and bias (when given) holds n.
    #[target_feature(enable = "avx512f")]
    #[allow(clippy::too_many_arguments)]
    pub unsafe fn strips(
        xp: *const f32,
        rows: usize,
        k: usize,
        w: *const f32,
        strips: std::ops::Range<usize>,
        bias: Option<*const f32>,
        out: *mut f32,
        n: usize,
    ) {
        // The strips of this range are contiguous: one stream from the first to the end of the last.
        let end = w.add(strips.end * k * 16);
        for s in strips {
            let c0 = s * 16;
            let mask: __mmask16 = if n - c0 >= 16 { 0xffff } else { (1u16 << (n - c0)) - 1 };
            let init = match bias {
                Some(b) => _mm512_maskz_loadu_ps(mask, b.add(c0)),
                None => _mm512_setzero_ps(),
            };
            let mut acc = [init; MAX_ROWS];
            let (mut wp, mut xk) = (w.add(s * k * 16), xp);
            for _ in 0..k {
                let ahead = wp.wrapping_add(PREFETCH_AHEAD);
                if ahead < end {
                    _mm_prefetch::<_MM_HINT_T0>(ahead as *const i8);
                }
                let wv = _mm512_loadu_ps(wp);
                for (r, a) in acc.iter_mut().enumerate() {
                    *a = _mm512_fmadd_ps(_mm512_set1_ps(*xk.add(r)), wv, *a);
                }
                wp = wp.add(16);
                xk = xk.add(MAX_ROWS);
            }
            for (r, a) in acc.iter().enumerate().take(rows) {
                _mm512_mask_storeu_ps(out.add(r * n + c0), mask, *a);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use crate::tensor::{Rng, Tensor};

    #[test]
    fn streamed_linear_matches_a_plain_loop_on_awkward_shapes() {
        if !super::available() {
            eprintln!("no AVX-512F here: few_rows is not used, nothing to check");
            return;
        }
        let mut rng = Rng::new(7);
        for (rows, k, n, bias) in [(16, 45, 67, true), (5, 130, 33, false), (4, 1, 16, true), (16, 512, 130, true)] {
            let x = Tensor::randn([rows, k], 1.0, &mut rng).data;
            let w = Tensor::randn([n, k], 1.0, &mut rng).data;
            let b = bias.then(|| Tensor::randn([n], 1.0, &mut rng).data);
            let mut out = vec![f32::NAN; rows * n];
            super::linear(&x, &super::strip_columns(&w, n, k), b.as_deref(), None, k, n, &mut out);
            for r in 0..rows {
                for j in 0..n {
                    let want: f64 = b.as_ref().map_or(0.0, |b| b[j] as f64)
                        + (0..k).map(|kk| x[r * k + kk] as f64 * w[j * k + kk] as f64).sum::<f64>();
                    let got = out[r * n + j] as f64;
                    assert!(
                        (got - want).abs() <= 1e-4 * (1.0 + want.abs()),
                        "{rows}x{k}x{n} [{r},{j}]: {got} vs {want}"
                    );
                }
            }
        }
    }
}
