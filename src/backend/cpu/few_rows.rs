//! A linear layer for few rows (the action head's 16 queries), which streams each weight once, with software
//! prefetch, while the rows' accumulators stay in registers. For 16 rows gemm packs each weight block before it
//! multiplies, and its reads of a weight that is not in cache ran at 6.5-10.5 GB/s on an AVX-512 Xeon, where this
//! stream ran at 10-15; the action head's evaluations are bound by those bytes (112 MB of weights per evaluation,
//! paper-sized). Written once over `pulp::Simd`, for every tier (`simd::dispatch`).
//!
//! The weight is arranged by `strip_columns` (16 output columns per strip, each strip [K, 16] contiguous, so a
//! strip is read front to back), the rows by `pack_rows` ([K, 16]: the 16 rows' k-th inputs on one cache line).
//! A strip is one register wide on AVX-512 and all 16 rows fit its 32 registers; with 16 registers (AVX2) the rows
//! are taken 4 at a time, the later passes reading the strip (K x 64 bytes) from L1 or L2.

use super::elementwise::apply_activation;
use super::matmul::{SharedOut, PARALLEL_MIN_MACS};
use super::simd::{self, Tier};
use crate::graph::Activation;
use pulp::{Simd, WithSimd};
use rayon::prelude::*;

/// Rows per pass, and the columns of a strip.
pub const MAX_ROWS: usize = 16;
const STRIP: usize = 16;

/// Whether an [n, k] weight applied to few rows is worth arranging for `linear` rather than gemm. On AVX-512 it
/// always was (measured on a Xeon, from the demo policy's 64-wide head to paper size). On AVX2 (2 EPYC cores,
/// `examples/linear_probe.rs`) gemm is faster for weights that stay in cache (up to 64 x 256: 1.3-2x) and the
/// stream for weights that come from memory (512 x 512 and up: 1.7-2.9x), so there only large weights are
/// streamed; NEON, not yet measured, follows AVX2. The scalar tier leaves it to gemm's own SIMD.
pub fn worthwhile(n: usize, k: usize) -> bool {
    match simd::Tier::current() {
        Tier::Avx512 => true,
        Tier::Scalar => false,
        Tier::Avx2 | Tier::Neon => n * k >= STREAMED_MIN_WEIGHTS,
    }
}

/// Weights of at least this many floats (512 KiB) are streamed on tiers other than AVX-512.
const STREAMED_MIN_WEIGHTS: usize = 1 << 17;

/// A linear weight [N, K] (PyTorch's layout) as `linear` reads it: strips of 16 output columns, each [K, 16]
/// contiguous, the last one zero-padded.
pub fn strip_columns(w_nk: &[f32], n: usize, k: usize) -> Vec<f32> {
    let mut out = vec![0.0; n.div_ceil(STRIP) * k * STRIP];
    for j in 0..n {
        for kk in 0..k {
            out[((j / STRIP) * k + kk) * STRIP + j % STRIP] = w_nk[j * k + kk];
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

/// y [rows, N] = act(x [rows, K] W^T + b) on `tier`, `w` as `strip_columns` arranges it: strips split across
/// threads, rows in passes of MAX_ROWS.
#[allow(clippy::too_many_arguments)]
pub fn linear(
    tier: Tier,
    x: &[f32],
    w: &[f32],
    bias: Option<&[f32]>,
    act: Option<Activation>,
    k: usize,
    n: usize,
    out: &mut [f32],
) {
    let rows = x.len() / k;
    let strips = n.div_ceil(STRIP);
    assert!(w.len() == strips * STRIP * k && out.len() == rows * n && bias.is_none_or(|b| b.len() == n));
    let dst = SharedOut(out.as_mut_ptr());
    for r0 in (0..rows).step_by(MAX_ROWS) {
        let packed = pack_rows(x, k, r0);
        let pass = Strips { xp: &packed, rows: (rows - r0).min(MAX_ROWS), k, w, bias, out: dst, row0: r0, n };
        let part = |range: std::ops::Range<usize>| simd::dispatch(tier, StripRange { pass: &pass, strips: range });
        let threads = rayon::current_num_threads();
        if threads > 1 && strips > 1 && pass.rows * n * k >= PARALLEL_MIN_MACS {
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

/// One pass of up to MAX_ROWS rows over the strips.
struct Strips<'a> {
    /// The rows from `pack_rows`, [K, MAX_ROWS].
    xp: &'a [f32],
    rows: usize,
    k: usize,
    w: &'a [f32],
    bias: Option<&'a [f32]>,
    /// The output [rows, n], shared between threads that write the columns of disjoint strips.
    out: SharedOut,
    row0: usize,
    n: usize,
}

// SAFETY: `out` is written only at the columns of the strips each thread is given (disjoint).
unsafe impl Sync for Strips<'_> {}

struct StripRange<'a> {
    pass: &'a Strips<'a>,
    strips: std::ops::Range<usize>,
}

impl WithSimd for StripRange<'_> {
    type Output = ();
    #[inline(always)]
    fn with_simd<S: Simd>(self, simd: S) {
        // Accumulators for R rows x C registers of columns, with room left for C weight vectors and a broadcast,
        // and as few loads per multiply-add as that allows: all 16 rows at one register (AVX-512's 16 columns)
        // where there are 32 registers, 4 rows x 2 registers (a whole 16-column strip on AVX2) where there are 16.
        match (S::REGISTER_COUNT >= 32, S::F32_LANES) {
            (true, 16) => strips::<S, 1, 16>(simd, self.pass, self.strips),
            (true, _) => strips::<S, 4, 4>(simd, self.pass, self.strips),
            (false, _) => strips::<S, 2, 4>(simd, self.pass, self.strips),
        }
    }
}

/// How far ahead of the multiply-adds the weight stream is prefetched, in floats (64 cache lines; of 128 to 4096
/// tried on an AVX-512 Xeon, 1024 streamed fastest).
const PREFETCH_AHEAD: usize = 1024;

/// out[row0 + r, j] = bias[j] + sum_k xp[k, r] w[k, j] for the pass's rows and the columns of `range`'s strips,
/// R rows (R divides MAX_ROWS) and C registers of columns at a time.
#[inline(always)]
fn strips<S: Simd, const C: usize, const R: usize>(simd: S, p: &Strips, range: std::ops::Range<usize>) {
    let lanes = S::F32_LANES;
    // The loads below stay inside a strip and a pass only so.
    assert!(STRIP.is_multiple_of(C * lanes) && MAX_ROWS.is_multiple_of(R));
    let (k, n) = (p.k, p.n);
    // The strips of this range are contiguous: one stream from the first to the end of the last.
    let end = range.end * k * STRIP;
    for s in range {
        let strip = &p.w[s * k * STRIP..(s + 1) * k * STRIP];
        // Column block [c0, c0 + C * lanes) of the strip; columns past n are the strip's zero padding.
        for c0 in (0..STRIP).step_by(C * lanes) {
            let col = |c: usize| s * STRIP + c0 + c * lanes;
            if col(0) >= n {
                break;
            }
            let width = |c: usize| n.saturating_sub(col(c)).min(lanes);
            let init: [S::f32s; C] = std::array::from_fn(|c| match p.bias {
                Some(b) if width(c) > 0 => simd.partial_load_f32s(&b[col(c)..col(c) + width(c)]),
                _ => simd.splat_f32s(0.0),
            });
            for r0 in (0..p.rows).step_by(R) {
                let mut acc = [init; R];
                for kk in 0..k {
                    let at = kk * STRIP + c0;
                    if r0 == 0 && c0 == 0 {
                        prefetch(p.w, s * k * STRIP + at + PREFETCH_AHEAD, end);
                    }
                    // SAFETY: at + C * lanes <= k * STRIP = strip.len(), as c0 + C * lanes <= STRIP.
                    let wv: [S::f32s; C] =
                        std::array::from_fn(|c| unsafe { simd::load::<S>(strip.as_ptr().add(at + c * lanes)) });
                    // r0 + R <= MAX_ROWS, as R divides it; rows past the pass's are zeros.
                    // SAFETY: kk < k and r0 + R <= MAX_ROWS, so inside xp [K, MAX_ROWS].
                    let xk = unsafe { p.xp.as_ptr().add(kk * MAX_ROWS + r0) };
                    for r in 0..R {
                        let x = simd.splat_f32s(unsafe { *xk.add(r) });
                        for c in 0..C {
                            acc[r][c] = simd.mul_add_e_f32s(x, wv[c], acc[r][c]);
                        }
                    }
                }
                for (r, acc) in acc.iter().enumerate().take(p.rows - r0) {
                    for (c, a) in acc.iter().enumerate().filter(|&(c, _)| width(c) > 0) {
                        let at = (p.row0 + r0 + r) * n + col(c);
                        // SAFETY: the row is below the pass's rows, so inside `out` [rows, n]; the columns are
                        // this strip's, which no other thread writes.
                        let dst = unsafe { std::slice::from_raw_parts_mut(p.out.0.add(at), width(c)) };
                        simd.partial_store_f32s(dst, *a);
                    }
                }
            }
        }
    }
}

/// Brings w[at..] towards the cache, if `at` is before `end`.
#[inline(always)]
fn prefetch(w: &[f32], at: usize, end: usize) {
    #[cfg(target_arch = "x86_64")]
    if at < end {
        // SAFETY: prefetch never faults; the address is inside `w`.
        #[allow(unused_unsafe)]
        unsafe {
            std::arch::x86_64::_mm_prefetch::<{ std::arch::x86_64::_MM_HINT_T0 }>(w.as_ptr().add(at) as *const i8)
        };
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = (w, at, end);
}

#[cfg(test)]
mod tests {
    use super::Tier;
    use crate::tensor::{Rng, Tensor};
    use pulp::{Simd, WithSimd};

    /// `strips` with a blocking of the test's choice, where it fits the tier's registers of `lanes` floats.
    struct Blocked<'a, const C: usize, const R: usize>(&'a super::Strips<'a>, usize);

    impl<const C: usize, const R: usize> WithSimd for Blocked<'_, C, R> {
        type Output = bool;
        fn with_simd<S: Simd>(self, simd: S) -> bool {
            let fits = super::STRIP.is_multiple_of(C * S::F32_LANES);
            if fits {
                super::strips::<S, C, R>(simd, self.0, 0..self.1);
            }
            fits
        }
    }

    #[test]
    fn every_register_blocking_of_the_strips_is_right_on_every_tier() {
        let mut rng = Rng::new(8);
        for tier in Tier::available() {
            for (rows, k, n) in [(16, 37, 45), (3, 5, 16), (16, 1, 17)] {
                let x = Tensor::randn([rows, k], 1.0, &mut rng).data;
                let w = Tensor::randn([n, k], 1.0, &mut rng).data;
                let b = Tensor::randn([n], 1.0, &mut rng).data;
                let strips = super::strip_columns(&w, n, k);
                let packed = super::pack_rows(&x, k, 0);
                let mut out = vec![f32::NAN; rows * n];
                let shared = super::SharedOut(out.as_mut_ptr());
                let pass = super::Strips { xp: &packed, rows, k, w: &strips, bias: Some(&b), out: shared, row0: 0, n };
                let count = n.div_ceil(super::STRIP);
                let runs: [(&str, &dyn Fn() -> bool); 5] = [
                    ("1x16", &|| super::simd::dispatch(tier, Blocked::<1, 16>(&pass, count))),
                    ("2x4", &|| super::simd::dispatch(tier, Blocked::<2, 4>(&pass, count))),
                    ("4x4", &|| super::simd::dispatch(tier, Blocked::<4, 4>(&pass, count))),
                    ("2x8", &|| super::simd::dispatch(tier, Blocked::<2, 8>(&pass, count))),
                    ("1x2", &|| super::simd::dispatch(tier, Blocked::<1, 2>(&pass, count))),
                ];
                for (name, run) in runs {
                    // SAFETY: nothing else holds `out` while the pass writes through its pointer.
                    unsafe { std::slice::from_raw_parts_mut(shared.0, rows * n) }.fill(f32::NAN);
                    if !run() {
                        continue;
                    }
                    let out = unsafe { std::slice::from_raw_parts(shared.0, rows * n) };
                    for r in 0..rows {
                        for j in 0..n {
                            let want: f64 =
                                b[j] as f64 + (0..k).map(|kk| x[r * k + kk] as f64 * w[j * k + kk] as f64).sum::<f64>();
                            let got = out[r * n + j] as f64;
                            assert!(
                                (got - want).abs() <= 1e-4 * (1.0 + want.abs()),
                                "{tier} {name} {rows}x{k}x{n} [{r},{j}]: {got} vs {want}"
                            );
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn streamed_linear_matches_a_plain_loop_on_awkward_shapes_on_every_tier() {
        let mut rng = Rng::new(7);
        for tier in Tier::available() {
            for (rows, k, n, bias) in
                [(16, 45, 67, true), (5, 130, 33, false), (4, 1, 16, true), (16, 512, 130, true), (9, 7, 3, true)]
            {
                let x = Tensor::randn([rows, k], 1.0, &mut rng).data;
                let w = Tensor::randn([n, k], 1.0, &mut rng).data;
                let b = bias.then(|| Tensor::randn([n], 1.0, &mut rng).data);
                let mut out = vec![f32::NAN; rows * n];
                super::linear(tier, &x, &super::strip_columns(&w, n, k), b.as_deref(), None, k, n, &mut out);
                for r in 0..rows {
                    for j in 0..n {
                        let want: f64 = b.as_ref().map_or(0.0, |b| b[j] as f64)
                            + (0..k).map(|kk| x[r * k + kk] as f64 * w[j * k + kk] as f64).sum::<f64>();
                        let got = out[r * n + j] as f64;
                        assert!(
                            (got - want).abs() <= 1e-4 * (1.0 + want.abs()),
                            "{tier} {rows}x{k}x{n} [{r},{j}]: {got} vs {want}"
                        );
                    }
                }
            }
        }
    }
}
