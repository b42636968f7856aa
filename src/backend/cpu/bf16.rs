//! The bf16 precision of the CPU backend (opt-in, for CPUs with AVX512-BF16): the GEMMs of linears and convolutions
//! with both operands rounded to bf16 as they are packed and their products summed in f32 by `vdpbf16ps`, two k at a
//! time. A weight takes half the bytes to stream and an instruction does twice the multiply-adds of an f32 FMA; the
//! error is bf16's rounding of the operands (8 bits of mantissa), never of the sums. Everything else (attention,
//! norms, depthwise convolutions) stays f32.
//!
//! The blocking is the usual one for a register-tiled GEMM (Goto's; oneDNN's brgemm for avx512_core_bf16 has the
//! same micro-kernel): B packed into panels of NR columns, [k pairs][NR] (a weight once at load), A packed per block
//! of MC rows and KCP k pairs, [MR-row panels][k pairs][MR]; the micro-kernel keeps MR x NR sums in 24 of the 32
//! registers and, per k pair, loads two registers of B and broadcasts one pair of each A row. At most 16 rows (the
//! action head's queries) take 8-row panels with all of k in one block, so that each weight streams once.

use super::matmul::{SharedOut, View, PARALLEL_MIN_MACS};
use rayon::prelude::*;

/// Columns of a B panel: two registers of 16 pairs.
const NR: usize = 32;
/// Rows of an A panel: 12 rows x 2 registers of sums; 8 for products of at most 16 rows (the action head's
/// queries), which 12-row panels would pad by half.
const MR: usize = 12;
const MR_FEW: usize = 8;
/// k pairs per block: a panel's block of B is KCP x NR x 4 bytes = 16 KiB (in L1 while the A panels pass over it).
const KCP: usize = 128;
/// Rows per block of A: MC x KCP x 4 bytes = 96 KiB (in L2 while the B panels pass under it).
const MC: usize = 16 * MR;

/// A micro-kernel and the rows of the A panels it reads.
#[derive(Clone, Copy)]
struct Tile {
    mr: usize,
    kernel: Kernel,
}

/// Whether this CPU has the instructions the bf16 kernel needs (AVX512-F and AVX512-BF16).
pub fn available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512f") && std::arch::is_x86_feature_detected!("avx512bf16")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Two values as one bf16 pair, `lo` in the low half (as `vdpbf16ps` reads them), each rounded to nearest even.
fn pair(lo: f32, hi: f32) -> u32 {
    half::bf16::from_f32(lo).to_bits() as u32 | (half::bf16::from_f32(hi).to_bits() as u32) << 16
}

/// B [k, n] as `gemm` reads it: panels of NR columns, each [k / 2 pairs][NR] and contiguous (so a block of KCP pairs
/// is too), zero past k and n.
pub struct PackedB {
    k: usize,
    n: usize,
    data: Vec<u32>,
}

impl PackedB {
    /// B [k, n] read through `bv` (non-negative strides).
    pub fn new(k: usize, n: usize, b: &[f32], bv: View) -> PackedB {
        let kp = k.div_ceil(2);
        let (rs, cs) = (bv.rs as usize, bv.cs as usize);
        assert!(k == 0 || n == 0 || b.len() > (k - 1) * rs + (n - 1) * cs);
        let at = |kk: usize, j: usize| if kk < k && j < n { b[kk * rs + j * cs] } else { 0.0 };
        let mut data = vec![0u32; n.div_ceil(NR) * kp * NR];
        let fast = fast_pairs().filter(|_| cs == 1);
        data.par_chunks_mut((kp * NR).max(1)).enumerate().for_each(|(p, panel)| {
            for (q, line) in panel.chunks_exact_mut(NR).enumerate() {
                let (j0, kk) = (p * NR, 2 * q);
                if let Some(fast) = fast.filter(|_| j0 + NR <= n && kk + 1 < k) {
                    for h in 0..NR / 16 {
                        let (lo, hi) = (&b[kk * rs + j0 + 16 * h..][..16], &b[(kk + 1) * rs + j0 + 16 * h..][..16]);
                        (fast.interleaved)(lo, hi, &mut line[16 * h..16 * (h + 1)]);
                    }
                    continue;
                }
                for (c, v) in line.iter_mut().enumerate() {
                    *v = pair(at(kk, j0 + c), at(kk + 1, j0 + c));
                }
            }
        });
        PackedB { k, n, data }
    }

    /// A linear weight [n, k] (PyTorch's layout) as the B of x W^T.
    pub fn linear_weight(w_nk: &[f32], n: usize, k: usize) -> PackedB {
        PackedB::new(k, n, w_nk, View::transposed(k))
    }
}

/// Rows `rows` of a [m, k] (through `av`), k pairs [kb, kb + kcp), as [mr-row panels][kcp][mr], zero past m and k.
#[allow(clippy::too_many_arguments)]
fn pack_a(
    a: &[f32],
    av: View,
    k: usize,
    rows: std::ops::Range<usize>,
    kb: usize,
    kcp: usize,
    mr: usize,
    out: &mut Vec<u32>,
) {
    let (rs, cs) = (av.rs as usize, av.cs as usize);
    let panels = rows.len().div_ceil(mr);
    out.clear();
    out.resize(panels * kcp * mr, 0);
    let at = |i: usize, kk: usize| if i < rows.end && kk < k { a[i * rs + kk * cs] } else { 0.0 };
    // Where rows are contiguous, 16 pairs of a row at a time (all but the last few pairs of a row that ends in the
    // block), then the rest one by one.
    let (fast, mut pairs) = (fast_pairs().filter(|_| cs == 1), [0u32; 16]);
    for (p, panel) in out.chunks_exact_mut(kcp * mr).enumerate() {
        let i0 = rows.start + p * mr;
        for r in 0..mr.min(rows.end.saturating_sub(i0)) {
            let row = &a[(i0 + r) * rs..];
            let mut q = 0;
            if let Some(fast) = fast {
                while q + 16 <= kcp && 2 * (kb + q + 16) <= k {
                    (fast.consecutive)(&row[2 * (kb + q)..][..32], &mut pairs);
                    for (j, &v) in pairs.iter().enumerate() {
                        panel[(q + j) * mr + r] = v;
                    }
                    q += 16;
                }
            }
            for q in q..kcp {
                let kk = 2 * (kb + q);
                panel[q * mr + r] = pair(at(i0 + r, kk), at(i0 + r, kk + 1));
            }
        }
    }
}

/// Conversions of 16 pairs at a time with AVX512-BF16's `vcvtne2ps2bf16` (the same rounding as [`pair`]).
#[derive(Clone, Copy)]
struct FastPairs {
    /// (lo[j], hi[j]) for j in 0..16.
    interleaved: fn(lo: &[f32], hi: &[f32], out: &mut [u32]),
    /// (x[2j], x[2j + 1]) for j in 0..16.
    consecutive: fn(x: &[f32], out: &mut [u32; 16]),
}

fn fast_pairs() -> Option<FastPairs> {
    #[cfg(target_arch = "x86_64")]
    if available() && std::arch::is_x86_feature_detected!("avx512bw") {
        return Some(FastPairs { interleaved: avx512::interleaved_pairs, consecutive: avx512::consecutive_pairs });
    }
    None
}

/// What a product's sums start from: zero, c's values, or a bias per row of c (a convolution's output channels) or
/// per column (a linear's outputs).
#[derive(Clone, Copy)]
pub enum Start<'a> {
    Zero,
    Accumulate,
    RowBias(&'a [f32]),
    ColumnBias(&'a [f32]),
}

/// [`Start`] for one tile: its bias as a pointer to the tile's first row's or column's.
#[derive(Clone, Copy)]
enum TileStart {
    Zero,
    Accumulate,
    Rows(*const f32),
    Columns(*const f32),
}

/// One micro-kernel call: c [rows, cols] (row stride ldc; rows <= its tile's mr, cols <= NR) = a b + start, a the
/// A panel [kcp][mr] and b the B panel's block [kcp][NR], over kcp k pairs.
#[derive(Clone, Copy)]
struct TileCall {
    kcp: usize,
    a: *const u32,
    b: *const u32,
    c: *mut f32,
    ldc: usize,
    rows: usize,
    cols: usize,
    start: TileStart,
}

/// # Safety
/// The call's pointers address what [`TileCall`] says.
type Kernel = unsafe fn(TileCall);

/// c [m, n] (row stride `ldc`) = `start` + a [m, k] b, a read through `av` and rounded to bf16 as it is packed.
/// Blocks of up to MC rows (and, where they are fewer than the threads, ranges of B's panels too) are split across
/// threads. On a CPU without AVX512-BF16 the same arithmetic runs as plain Rust (the tests use it).
#[allow(clippy::too_many_arguments)]
pub fn gemm(m: usize, n: usize, k: usize, a: &[f32], av: View, b: &PackedB, c: &mut [f32], ldc: usize, start: Start) {
    let few = m <= 2 * MR_FEW;
    let tile = native(few).unwrap_or(if few { portable_tile::<MR_FEW>() } else { portable_tile::<MR>() });
    gemm_with(tile, m, n, k, a, av, b, c, ldc, start)
}

fn portable_tile<const R: usize>() -> Tile {
    Tile { mr: R, kernel: portable_kernel::<R> }
}

/// The AVX512-BF16 micro-kernel (`few`: the 8-row one), where the CPU runs it.
fn native(few: bool) -> Option<Tile> {
    #[cfg(target_arch = "x86_64")]
    if available() {
        return Some(match few {
            true => Tile { mr: MR_FEW, kernel: avx512::kernel::<MR_FEW> },
            false => Tile { mr: MR, kernel: avx512::kernel::<MR> },
        });
    }
    let _ = few;
    None
}

#[allow(clippy::too_many_arguments)]
fn gemm_with(
    tile: Tile,
    m: usize,
    n: usize,
    k: usize,
    a: &[f32],
    av: View,
    b: &PackedB,
    c: &mut [f32],
    ldc: usize,
    start: Start,
) {
    assert!(b.k == k && b.n == n, "packed B is [{}, {}], the product needs [{k}, {n}]", b.k, b.n);
    if m == 0 || n == 0 {
        return;
    }
    assert!(ldc >= n && c.len() >= (m - 1) * ldc + n);
    match start {
        Start::RowBias(bias) => assert!(bias.len() >= m),
        Start::ColumnBias(bias) => assert!(bias.len() >= n),
        Start::Zero | Start::Accumulate => {}
    }
    if k == 0 {
        for (i, row) in c.chunks_mut(ldc).take(m).enumerate() {
            match start {
                Start::Zero => row[..n].fill(0.0),
                Start::Accumulate => {}
                Start::RowBias(bias) => row[..n].fill(bias[i]),
                Start::ColumnBias(bias) => row[..n].copy_from_slice(&bias[..n]),
            }
        }
        return;
    }
    assert!(a.len() > (m - 1) * av.rs as usize + (k - 1) * av.cs as usize);
    let threads = if m * n * k >= PARALLEL_MIN_MACS { rayon::current_num_threads() } else { 1 };
    // Row blocks of at most MC rows, as many as a multiple of the threads (2048 rows on 2 threads: 12 blocks of 180
    // rows, not 10 of 192 and one of 128); where they are fewer than two per thread (the action head's 16 rows),
    // ranges of panels too.
    let blocks = m.div_ceil(MC);
    let blocks = if blocks > 1 { blocks.next_multiple_of(threads) } else { 1 };
    let Tile { mr, kernel } = tile;
    // k pairs per block. A few rows are packed whole, so that each panel of B streams from memory front to back
    // once (a weight applied to the action head's 16 queries), not in blocks KCP apart.
    let block = if m <= 2 * MR_FEW { k.div_ceil(2) } else { KCP };
    let mc = m.div_ceil(blocks).next_multiple_of(mr);
    let (kp, panels, row_blocks) = (k.div_ceil(2), n.div_ceil(NR), m.div_ceil(mc));
    let chunks = (2 * threads).div_ceil(row_blocks).clamp(1, panels);
    let per_chunk = panels.div_ceil(chunks);
    let dst = SharedOut(c.as_mut_ptr());
    let task = |t: usize, packed: &mut Vec<u32>| {
        let dst = dst; // the whole Send wrapper, not its raw pointer field
        let (rb, chunk) = (t / chunks, t % chunks);
        let rows = rb * mc..(rb * mc + mc).min(m);
        let cols = chunk * per_chunk * NR..((chunk + 1) * per_chunk * NR).min(n);
        for kb in (0..kp).step_by(block) {
            let kcp = block.min(kp - kb);
            pack_a(a, av, k, rows.clone(), kb, kcp, mr, packed);
            for j0 in cols.clone().step_by(NR) {
                let bp = &b.data[(j0 / NR) * kp * NR + kb * NR..];
                for (p, i0) in rows.clone().step_by(mr).enumerate() {
                    // The first block of k starts from `start`, the later ones from the sums so far.
                    let start = match start {
                        _ if kb > 0 => TileStart::Accumulate,
                        Start::Zero => TileStart::Zero,
                        Start::Accumulate => TileStart::Accumulate,
                        Start::RowBias(bias) => TileStart::Rows(bias[i0..].as_ptr()),
                        Start::ColumnBias(bias) => TileStart::Columns(bias[j0..].as_ptr()),
                    };
                    // SAFETY: the panels hold kcp x MR and kcp x NR pairs; the tile [i0, i0 + MR) x [j0, j0 + NR)
                    // clipped to m x n lies inside c (asserted above) and belongs to this task alone; a bias holds
                    // the tile's rows or columns (asserted above).
                    unsafe {
                        kernel(TileCall {
                            kcp,
                            a: packed.as_ptr().add(p * kcp * mr),
                            b: bp.as_ptr(),
                            c: dst.0.add(i0 * ldc + j0),
                            ldc,
                            rows: mr.min(rows.end - i0),
                            cols: NR.min(n - j0),
                            start,
                        })
                    }
                }
            }
        }
    };
    let tasks = row_blocks * chunks;
    if threads > 1 && tasks > 1 {
        (0..tasks).into_par_iter().for_each_init(Vec::new, |packed, t| task(t, packed));
    } else {
        let mut packed = Vec::new();
        (0..tasks).for_each(|t| task(t, &mut packed));
    }
}

/// y [rows, n] = act(x [rows, k] W^T + b) with the weight packed by [`PackedB::linear_weight`].
pub fn linear(
    x: &[f32],
    w: &PackedB,
    bias: Option<&[f32]>,
    act: Option<crate::graph::Activation>,
    k: usize,
    n: usize,
    out: &mut [f32],
) {
    let rows = out.len() / n.max(1);
    let start = bias.map_or(Start::Zero, Start::ColumnBias);
    gemm(rows, n, k, x, View::row_major(k), w, out, n, start);
    if let Some(act) = act {
        super::elementwise::apply_activation(out, act);
    }
}

/// The micro-kernel in plain Rust, as `vdpbf16ps` sums a pair: the high halves' product, then the low halves'.
unsafe fn portable_kernel<const MR: usize>(t: TileCall) {
    let TileCall { kcp, a, b, c, ldc, rows, cols, start } = t;
    let f = |bits: u32| f32::from_bits(bits << 16);
    // SAFETY: the caller's contract (see `Kernel`).
    let (a, b) = unsafe { (std::slice::from_raw_parts(a, kcp * MR), std::slice::from_raw_parts(b, kcp * NR)) };
    for r in 0..rows {
        for j in 0..cols {
            // SAFETY: row r < rows and column j < cols of the tile lie inside c.
            let out = unsafe { &mut *c.add(r * ldc + j) };
            let mut acc = 0.0;
            for q in 0..kcp {
                let (x, y) = (a[q * MR + r], b[q * NR + j]);
                acc += f(x >> 16) * f(y >> 16);
                acc += f(x & 0xffff) * f(y & 0xffff);
            }
            // SAFETY: a bias pointer addresses the tile's rows or columns (the caller's contract).
            *out = acc
                + match start {
                    TileStart::Zero => 0.0,
                    TileStart::Accumulate => *out,
                    TileStart::Rows(bias) => unsafe { *bias.add(r) },
                    TileStart::Columns(bias) => unsafe { *bias.add(j) },
                };
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use super::{TileCall, TileStart, NR};
    use std::arch::x86_64::*;

    /// See `FastPairs::interleaved`; only called where `fast_pairs` found the features.
    pub fn interleaved_pairs(lo: &[f32], hi: &[f32], out: &mut [u32]) {
        assert!(lo.len() >= 16 && hi.len() >= 16 && out.len() >= 16);
        // Element 2j of the result is lo's j-th bf16 (element j of the conversion), 2j + 1 hi's (element 16 + j).
        const ORDER: [u16; 32] = {
            let mut order = [0u16; 32];
            let mut j = 0;
            while j < 16 {
                order[2 * j] = j as u16;
                order[2 * j + 1] = 16 + j as u16;
                j += 1;
            }
            order
        };
        #[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
        unsafe fn body(lo: *const f32, hi: *const f32, out: *mut u32) {
            // SAFETY: 16 values readable at lo and hi, 16 writable at out (asserted by the caller).
            unsafe {
                let halves = _mm512_cvtne2ps_pbh(_mm512_loadu_ps(hi), _mm512_loadu_ps(lo));
                let order = _mm512_loadu_si512(ORDER.as_ptr() as *const _);
                let pairs = _mm512_permutexvar_epi16(order, std::mem::transmute::<__m512bh, __m512i>(halves));
                _mm512_storeu_si512(out as *mut _, pairs);
            }
        }
        // SAFETY: the lengths are asserted above; the features were detected (`fast_pairs`).
        unsafe { body(lo.as_ptr(), hi.as_ptr(), out.as_mut_ptr()) }
    }

    /// See `FastPairs::consecutive`; only called where `fast_pairs` found the features.
    pub fn consecutive_pairs(x: &[f32], out: &mut [u32; 16]) {
        assert!(x.len() >= 32);
        #[target_feature(enable = "avx512f,avx512bf16")]
        unsafe fn body(x: *const f32, out: *mut u32) {
            // SAFETY: 32 values readable at x, 16 writable at out.
            unsafe {
                let pairs = _mm512_cvtne2ps_pbh(_mm512_loadu_ps(x.add(16)), _mm512_loadu_ps(x));
                _mm512_storeu_si512(out as *mut _, std::mem::transmute::<__m512bh, __m512i>(pairs));
            }
        }
        // SAFETY: the length is asserted above; the features were detected (`fast_pairs`).
        unsafe { body(x.as_ptr(), out.as_mut_ptr()) }
    }

    /// The micro-kernel (see `Kernel`) for panels of MR rows: MR x 2 registers of sums, one `vdpbf16ps` per
    /// register and k pair.
    #[target_feature(enable = "avx512f,avx512bf16")]
    pub unsafe fn kernel<const MR: usize>(t: TileCall) {
        let TileCall { kcp, a, b, c, ldc, rows, cols, start } = t;
        let mut acc = [[_mm512_setzero_ps(); 2]; MR];
        // SAFETY (the whole body): the caller's contract (see `Kernel`).
        unsafe {
            for q in 0..kcp {
                let b0: __m512bh = std::mem::transmute(_mm512_loadu_si512(b.add(q * NR) as *const _));
                let b1: __m512bh = std::mem::transmute(_mm512_loadu_si512(b.add(q * NR + 16) as *const _));
                for (r, acc) in acc.iter_mut().enumerate() {
                    let x: __m512bh = std::mem::transmute(_mm512_set1_epi32(*a.add(q * MR + r) as i32));
                    acc[0] = _mm512_dpbf16_ps(acc[0], x, b0);
                    acc[1] = _mm512_dpbf16_ps(acc[1], x, b1);
                }
            }
            let lanes = |n: usize| if n >= 16 { 0xffff } else { (1u16 << n) - 1 };
            let masks = [lanes(cols), lanes(cols.saturating_sub(16))];
            for (r, acc) in acc.iter().enumerate().take(rows) {
                for (h, (&sum, &mask)) in acc.iter().zip(&masks).enumerate() {
                    let p = c.add(r * ldc + 16 * h);
                    let from = match start {
                        TileStart::Zero => _mm512_setzero_ps(),
                        TileStart::Accumulate => _mm512_maskz_loadu_ps(mask, p),
                        TileStart::Rows(bias) => _mm512_set1_ps(*bias.add(r)),
                        TileStart::Columns(bias) => _mm512_maskz_loadu_ps(mask, bias.add(16 * h)),
                    };
                    _mm512_mask_storeu_ps(p, mask, _mm512_add_ps(sum, from));
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The f64 product of the bf16-rounded operands, which both kernels must reach within f32 summation error.
    fn reference(m: usize, n: usize, k: usize, a: &[f32], b: &[f32]) -> Vec<f64> {
        let r = |x: f32| half::bf16::from_f32(x).to_f32() as f64;
        let mut out = vec![0.0; m * n];
        for i in 0..m {
            for j in 0..n {
                out[i * n + j] = (0..k).map(|kk| r(a[i * k + kk]) * r(b[kk * n + j])).sum();
            }
        }
        out
    }

    #[test]
    fn every_kernel_matches_the_rounded_product_at_awkward_shapes() {
        let mut state = 7u32;
        let mut rand = move || {
            state = state.wrapping_mul(1664525).wrapping_add(1013904223);
            (state >> 8) as f32 / (1u32 << 24) as f32 - 0.5
        };
        // Both tiles, each in plain Rust and, where the CPU runs it, AVX512-BF16.
        let kernels: Vec<(&str, Tile)> =
            [("portable 12", portable_tile::<MR>()), ("portable 8", portable_tile::<MR_FEW>())]
                .into_iter()
                .chain(native(false).map(|t| ("avx512bf16 12", t)))
                .chain(native(true).map(|t| ("avx512bf16 8", t)))
                .collect();
        // Odd k, k past one block, rows past one block and panel, single rows and columns.
        for (m, n, k) in [(1, 1, 1), (4, 5, 0), (13, 33, 7), (5, 70, 301), (200, 40, 260), (16, 64, 64), (3, 17, 2)] {
            let a: Vec<f32> = (0..m * k).map(|_| rand()).collect();
            let b: Vec<f32> = (0..k * n).map(|_| rand()).collect();
            let want = reference(m, n, k, &a, &b);
            let packed = PackedB::new(k, n, &b, View::row_major(n));
            let row_bias: Vec<f32> = (0..m).map(|i| i as f32 * 0.5).collect();
            let column_bias: Vec<f32> = (0..n).map(|j| j as f32 * -0.25).collect();
            for (name, tile) in &kernels {
                let starts = [
                    ("zero", Start::Zero),
                    ("accumulate", Start::Accumulate),
                    ("row bias", Start::RowBias(&row_bias)),
                    ("column bias", Start::ColumnBias(&column_bias)),
                ];
                for (start_name, start) in starts {
                    let ldc = n + 3; // a row stride wider than the row: the gap must stay untouched
                    let mut c = vec![f32::NAN; m * ldc];
                    for i in 0..m {
                        c[i * ldc..i * ldc + n].fill(if start_name == "accumulate" { 1.0 } else { f32::NAN });
                    }
                    gemm_with(*tile, m, n, k, &a, View::row_major(k), &packed, &mut c, ldc, start);
                    for i in 0..m {
                        for j in 0..ldc {
                            let got = c[i * ldc + j];
                            if j >= n {
                                assert!(got.is_nan(), "{name} wrote past the row at {m}x{n}x{k}");
                                continue;
                            }
                            let from = match start {
                                Start::Zero => 0.0,
                                Start::Accumulate => 1.0,
                                Start::RowBias(b) => b[i] as f64,
                                Start::ColumnBias(b) => b[j] as f64,
                            };
                            let want = want[i * n + j] + from;
                            let tol = 1e-5 * (k as f64).sqrt().max(1.0);
                            assert!(
                                (got as f64 - want).abs() <= tol,
                                "{name} {m}x{n}x{k} from {start_name} [{i}, {j}]: {got} against {want}"
                            );
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn packing_fast_and_one_by_one_agree() {
        // The same [k, n] operand stored row-major (the 16-pair conversions where the CPU has them) and transposed
        // (always one pair at a time) must pack to the same bits, as B and as A.
        let (k, n) = (75, 70);
        let b: Vec<f32> = (0..k * n).map(|i| ((i * 37) % 101) as f32 / 7.0 - 7.0).collect();
        let bt: Vec<f32> = (0..k * n).map(|i| b[(i % k) * n + i / k]).collect();
        assert_eq!(PackedB::new(k, n, &b, View::row_major(n)).data, PackedB::linear_weight(&bt, n, k).data);
        let (mut fast, mut plain) = (Vec::new(), Vec::new());
        // a [n, k] = bt row-major, or b read transposed.
        for kb in [0, 16] {
            pack_a(&bt, View::row_major(k), k, 3..n, kb, 21, MR, &mut fast);
            pack_a(&b, View::transposed(n), k, 3..n, kb, 21, MR, &mut plain);
            assert_eq!(fast, plain);
        }
    }

    #[test]
    fn pairs_round_to_nearest_even_and_keep_nan() {
        // 1 + 2^-8 is halfway between two bf16 values: it rounds to the even one, 1.0.
        assert_eq!(pair(1.0 + 1.0 / 256.0, 0.0) & 0xffff, half::bf16::from_f32(1.0).to_bits() as u32);
        assert!(f32::from_bits(pair(0.0, f32::NAN) & 0xffff_0000).is_nan());
    }
}
