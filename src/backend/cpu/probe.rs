//! The CPU's own peaks, the denominators of the roofline fractions in `imitdiff bench --kernels`: f32 FMA
//! throughput on every thread of the pool at the tier in use, and streaming copy bandwidth.

use rayon::prelude::*;
use std::time::Instant;

use crate::backend::Peaks;

/// Twelve independent vector accumulators: with FMA's latency of 4 cycles and two FMA ports, enough in flight to
/// reach the peak. Each tier is written with its own intrinsics, so the figure does not depend on what the
/// compiler vectorises; returns the flops done.
fn fma_chains(iters: usize) -> f64 {
    #[cfg(target_arch = "x86_64")]
    {
        use super::simd::Tier;
        match super::simd::Tier::current() {
            // SAFETY: a tier is in use only where the CPU runs it.
            Tier::Avx512 => return unsafe { x86::avx512(iters) },
            // SAFETY: as above (x86-64-v3 includes FMA).
            Tier::Avx2 => return unsafe { x86::avx2(iters) },
            _ => {}
        }
    }
    let mut a = [[0.5f32; 4]; 12];
    for _ in 0..iters {
        for v in a.iter_mut().flatten() {
            *v = v.mul_add(0.9999999, 1e-7);
        }
    }
    std::hint::black_box(a);
    iters as f64 * 12.0 * 4.0 * 2.0
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use std::arch::x86_64::*;

    macro_rules! chains {
        ($iters:expr, $set1:ident, $fmadd:ident, $lanes:expr) => {{
            let (m, c) = ($set1(0.9999999), $set1(1e-7));
            let mut a = [$set1(0.5); 12];
            for _ in 0..$iters {
                // Twelve independent chains, unrolled so that each stays in a register.
                a[0] = $fmadd(a[0], m, c);
                a[1] = $fmadd(a[1], m, c);
                a[2] = $fmadd(a[2], m, c);
                a[3] = $fmadd(a[3], m, c);
                a[4] = $fmadd(a[4], m, c);
                a[5] = $fmadd(a[5], m, c);
                a[6] = $fmadd(a[6], m, c);
                a[7] = $fmadd(a[7], m, c);
                a[8] = $fmadd(a[8], m, c);
                a[9] = $fmadd(a[9], m, c);
                a[10] = $fmadd(a[10], m, c);
                a[11] = $fmadd(a[11], m, c);
            }
            std::hint::black_box(a);
            $iters as f64 * 12.0 * $lanes as f64 * 2.0
        }};
    }

    #[target_feature(enable = "avx512f")]
    pub unsafe fn avx512(iters: usize) -> f64 {
        chains!(iters, _mm512_set1_ps, _mm512_fmadd_ps, 16)
    }

    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn avx2(iters: usize) -> f64 {
        chains!(iters, _mm256_set1_ps, _mm256_fmadd_ps, 8)
    }
}

/// Both probes on rayon's pool (one FMA loop per thread, all at once; the copy split across the threads), best
/// of three runs each.
pub fn peaks() -> Peaks {
    let iters = 2_000_000;
    let mut fma = f64::INFINITY; // seconds per flop
    for _ in 0..3 {
        let start = Instant::now();
        let flops: f64 = rayon::broadcast(|_| fma_chains(std::hint::black_box(iters))).iter().sum();
        fma = fma.min(start.elapsed().as_secs_f64() / flops);
    }
    let n = 64 << 20; // floats: 256 MiB each way, far beyond any cache
    let src = vec![1f32; n];
    let mut dst = vec![0f32; n];
    let mut copy = f64::INFINITY;
    for _ in 0..3 {
        let start = Instant::now();
        dst.par_chunks_mut(1 << 16).zip(src.par_chunks(1 << 16)).for_each(|(d, s)| d.copy_from_slice(s));
        std::hint::black_box(&dst);
        copy = copy.min(start.elapsed().as_secs_f64());
    }
    Peaks { gflops: 1e-9 / fma, gbps: 2.0 * 4.0 * n as f64 / copy * 1e-9 }
}
