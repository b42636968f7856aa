//! Linear layers and batched matmul on the `gemm` crate (runtime-dispatched AVX2 / AVX-512 / NEON kernels).

use super::elementwise::apply_activation;
use crate::graph::Activation;
use gemm::{gemm, Parallelism};
use rayon::prelude::*;

/// Below this many multiply-adds a single thread wins over the fork/join overhead.
const PARALLEL_MIN_MACS: usize = 1 << 18;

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
    debug_assert!(c.len() >= m * n);
    // SAFETY: the slices cover every element the strides address: a has m rows of k, b has k rows of n (as views),
    // and c has m * n elements; the shapes were checked when the graph was built.
    unsafe {
        gemm(
            m,
            n,
            k,
            c.as_mut_ptr(),
            1,
            n as isize,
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

/// y [rows, N] = x [rows, K] W^T + b, then the activation.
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
    gemm_into(rows, n, k, x, View::row_major(k), w, View::transposed(k), out, bias.is_some(), parallelism(rows, n, k));
    if let Some(act) = act {
        apply_activation(out, act);
    }
}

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
    if batch == 1 || m * n * k >= PARALLEL_MIN_MACS {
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
        // Many small products (attention-sized): one per thread.
        out.par_chunks_mut(m * n).enumerate().for_each(|(i, c)| {
            gemm_into(m, n, k, &a[i * m * k..], View::row_major(k), &b[i * b_step..], bv, c, false, Parallelism::None);
        });
    }
}
