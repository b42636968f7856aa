//! Linear layers and batched matmul on the `gemm` crate (runtime-dispatched AVX2 / AVX-512 / NEON kernels).

use super::elementwise::apply_activation;
use crate::graph::Activation;
use gemm::{gemm, Parallelism};
use rayon::prelude::*;

/// Below this many multiply-adds a single thread wins over the fork/join overhead.
pub(super) const PARALLEL_MIN_MACS: usize = 1 << 18;

fn parallelism(m: usize, n: usize, k: usize) -> Parallelism {
    if m * n * k >= PARALLEL_MIN_MACS {
        Parallelism::Rayon(rayon::current_num_threads())
    } else {
        Parallelism::None
    }
}

/// Strides of a row-major operand, read as (row stride, column stride), transposed or not.
#[derive(Clone, Copy)]
pub struct View {
    pub rs: isize,
    pub cs: isize,
}

impl View {
    pub fn row_major(cols: usize) -> View {
        View { rs: cols as isize, cs: 1 }
    }
    pub fn transposed(cols_of_stored: usize) -> View {
        View { rs: 1, cs: cols_of_stored as isize }
    }
}

/// c[m, n] = a[m, k] b[k, n] (+ c when `accumulate`), c row-major and contiguous.
#[allow(clippy::too_many_arguments)]
pub fn gemm_into(
    m: usize,
    n: usize,
    k: usize,
    a: &[f32],
    av: View,
    b: &[f32],
    bv: View,
    c: &mut [f32],
    accumulate: bool,
    par: Parallelism,
) {
    gemm_view(m, n, k, a, av, b, bv, c, View::row_major(n), accumulate, par)
}

/// c = a b (+ c when `accumulate`), every operand through a view: the attention kernels use it to write column
/// ranges of a wider score matrix and read column ranges of it back.
#[allow(clippy::too_many_arguments)]
pub fn gemm_view(
    m: usize,
    n: usize,
    k: usize,
    a: &[f32],
    av: View,
    b: &[f32],
    bv: View,
    c: &mut [f32],
    cv: View,
    accumulate: bool,
    par: Parallelism,
) {
    let reach = |v: View, rows: usize, cols: usize| (rows - 1) * v.rs as usize + (cols - 1) * v.cs as usize + 1;
    assert!(a.len() >= reach(av, m, k) && b.len() >= reach(bv, k, n) && c.len() >= reach(cv, m, n));
    // SAFETY: the assertion above: every element the views address lies inside its slice.
    unsafe {
        gemm(
            m,
            n,
            k,
            c.as_mut_ptr(),
            cv.cs,
            cv.rs,
            accumulate,
            a.as_ptr(),
            av.cs,
            av.rs,
            b.as_ptr(),
            bv.cs,
            bv.rs,
            1.0,
            1.0,
            false,
            false,
            false,
            par,
        )
    }
}

/// # Safety
/// The pointers must address every element their views and `c_rs` reach for the given m, n, k.
#[allow(clippy::too_many_arguments)]
pub(super) unsafe fn gemm_ptr(
    m: usize,
    n: usize,
    k: usize,
    a: *const f32,
    av: View,
    b: *const f32,
    bv: View,
    c: *mut f32,
    c_rs: usize,
    accumulate: bool,
    par: Parallelism,
) {
    gemm(m, n, k, c, 1, c_rs as isize, accumulate, a, av.cs, av.rs, b, bv.cs, bv.rs, 1.0, 1.0, false, false, false, par)
}

/// A pointer that may cross threads: each task writes its own columns of the output.
#[derive(Clone, Copy)]
pub(super) struct SharedOut(pub(super) *mut f32);
// SAFETY: tasks write disjoint column ranges, and the caller's &mut borrow outlives every task.
unsafe impl Send for SharedOut {}
unsafe impl Sync for SharedOut {}

/// Rows below which the output is always split by column blocks across threads (the action head's 16 queries).
const FEW_ROWS: usize = 64;
/// Output columns per weight block (see `block_columns`): narrow enough that a 768-wide layer splits over threads.
const COL_BLOCK: usize = 128;
/// Rows from which a linear runs by chunks of ROW_CHUNK rows (see `linear`); 256 to 1024 were alike.
const ROW_CHUNKS_FROM: usize = 4096;
const ROW_CHUNK: usize = 512;

/// A linear weight [N, K] (PyTorch's layout) rearranged for `linear`: blocks of 128 output columns, each block
/// [K, width] row-major and contiguous. Row-major lets gemm pack it fast; contiguous blocks keep a thread's part in
/// few pages (a column slice of a wide [K, N] matrix was 4x slower to stream). The CPU backend does this once at
/// load.
pub fn block_columns(w_nk: &[f32], n: usize, k: usize) -> Vec<f32> {
    let mut out = vec![0.0; n * k];
    for j0 in (0..n).step_by(COL_BLOCK) {
        let cols = COL_BLOCK.min(n - j0);
        let block = &mut out[j0 * k..(j0 + cols) * k];
        for c in 0..cols {
            for kk in 0..k {
                block[kk * cols + c] = w_nk[(j0 + c) * k + kk];
            }
        }
    }
    out
}

/// y [rows, N] = x [rows, K] W^T + b, then the activation; `w` is the weight as `block_columns` arranges it.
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
    if let Some(b) = bias {
        out.par_chunks_mut(n).for_each(|row| row.copy_from_slice(b));
    }
    // Column blocks on separate threads, each block's gemm single-threaded, when there are few rows (gemm's own
    // threading splits too little) or blocks enough to keep every thread busy (measured faster than gemm's own
    // threading for the ViT's 260-row layers too); otherwise one block at a time, gemm threading inside. Many rows
    // go a chunk at a time through every block on one thread, so the chunk stays in cache: with each block's gemm
    // streaming all the rows, the fusion's 25088-row linears took 1.12-1.14x the time (2 Zen 5 cores).
    let threads = rayon::current_num_threads();
    let by_blocks =
        (rows < FEW_ROWS || n.div_ceil(COL_BLOCK) >= 2 * threads) && threads > 1 && rows * n * k >= PARALLEL_MIN_MACS;
    let by_row_chunks = rows >= ROW_CHUNKS_FROM && threads > 1;
    let dst = SharedOut(out.as_mut_ptr());
    // Rows [r0, r0 + count) of block j.
    let product = |j: usize, r0: usize, count: usize, par: Parallelism| {
        let dst = dst;
        let (j0, cols) = (j * COL_BLOCK, COL_BLOCK.min(n - j * COL_BLOCK));
        // SAFETY: block j owns columns [j0, j0 + cols) of the output and its weight block holds k x cols; each
        // caller writes its own rows of it; x, w and out hold rows x k, k x n and rows x n elements.
        unsafe {
            let w = w.as_ptr().add(j0 * k);
            gemm_ptr(
                count,
                cols,
                k,
                x.as_ptr().add(r0 * k),
                View::row_major(k),
                w,
                View::row_major(cols),
                dst.0.add(r0 * n + j0),
                n,
                bias.is_some(),
                par,
            )
        }
    };
    let blocks = n.div_ceil(COL_BLOCK);
    if by_row_chunks {
        (0..rows.div_ceil(ROW_CHUNK)).into_par_iter().for_each(|c| {
            let (r0, count) = (c * ROW_CHUNK, ROW_CHUNK.min(rows - c * ROW_CHUNK));
            (0..blocks).for_each(|j| product(j, r0, count, Parallelism::None));
        });
    } else if by_blocks {
        (0..blocks).into_par_iter().for_each(|j| product(j, 0, rows, Parallelism::None));
    } else {
        (0..blocks).for_each(|j| product(j, 0, rows, parallelism(rows, COL_BLOCK.min(n - j * COL_BLOCK), k)));
    }
    if let Some(act) = act {
        apply_activation(out, act);
    }
}

/// Multiply-adds of one product of a batched matmul above which gemm's own threading beats one product per thread.
const BATCH_PARALLEL_MAX_MACS: usize = 1 << 22;

/// out [batch, M, N] = a [batch, M, K] b; b is [batch, K, N] (or [batch, N, K] when trans_b), or has no batch dim.
#[allow(clippy::too_many_arguments)]
pub fn matmul(
    a: &[f32],
    b: &[f32],
    batch: usize,
    m: usize,
    k: usize,
    n: usize,
    trans_b: bool,
    b_batched: bool,
    out: &mut [f32],
) {
    let bv = if trans_b { View::transposed(k) } else { View::row_major(n) };
    let b_step = if b_batched { k * n } else { 0 };
    // Products large enough to keep every thread busy on their own (or a single one) thread inside gemm; smaller
    // ones (attention-sized, or the action head's per-head [16, 64] x [64, 512]) run one per thread.
    if batch == 1 || m * n * k >= BATCH_PARALLEL_MAX_MACS {
        for i in 0..batch {
            let c = &mut out[i * m * n..(i + 1) * m * n];
            gemm_into(
                m,
                n,
                k,
                &a[i * m * k..],
                View::row_major(k),
                &b[i * b_step..],
                bv,
                c,
                false,
                parallelism(m, n, k),
            );
        }
    } else {
        out.par_chunks_mut(m * n).enumerate().for_each(|(i, c)| {
            gemm_into(m, n, k, &a[i * m * k..], View::row_major(k), &b[i * b_step..], bv, c, false, Parallelism::None);
        });
    }
}

#[cfg(test)]
mod tests {
    use crate::tensor::{Rng, Tensor};

    #[test]
    fn linear_is_right_in_each_of_its_splits() {
        let mut rng = Rng::new(5);
        // Few rows (by column blocks), a middling count (gemm's own threading of each block), and rows past
        // ROW_CHUNKS_FROM with a ragged last chunk; ragged column blocks throughout.
        for rows in [16, 300, super::ROW_CHUNKS_FROM + 37] {
            let (k, n) = (33, 200);
            let x = Tensor::randn([rows, k], 1.0, &mut rng).data;
            let w = Tensor::randn([n, k], 1.0, &mut rng).data;
            let b = Tensor::randn([n], 1.0, &mut rng).data;
            let mut out = vec![f32::NAN; rows * n];
            super::linear(&x, &super::block_columns(&w, n, k), Some(&b), None, k, n, &mut out);
            for r in 0..rows {
                for j in 0..n {
                    let want = b[j] as f64 + (0..k).map(|i| x[r * k + i] as f64 * w[j * k + i] as f64).sum::<f64>();
                    let got = out[r * n + j] as f64;
                    assert!((got - want).abs() <= 1e-4 * (1.0 + want.abs()), "{rows} rows [{r}, {j}]: {got} vs {want}");
                }
            }
        }
    }
}
