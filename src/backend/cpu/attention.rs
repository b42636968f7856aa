//! Multi-head attention (dense, with an optional additive mask) and patch-grouped attention.

use super::elementwise::softmax_row;
use super::matmul::{gemm_view, View};
use gemm::Parallelism;
use rayon::prelude::*;

pub struct AttentionShape {
    pub lq: usize,
    pub lk: usize,
    pub d: usize,
    pub heads: usize,
    pub scale: f32,
    /// Mask batch stride: 0 for a shared [Lq, Lk] mask.
    pub mask_batch_stride: usize,
}

/// One block of keys with its values, [B, len, D] each. Attention over several segments is attention over their
/// concatenation, without building it (the action head's static memory plus its per-step time tokens).
pub struct KeySegment<'a> {
    pub k: &'a [f32],
    pub v: &'a [f32],
    pub len: usize,
}

/// q [B, Lq, D] over the keys of every segment (Lk in all) -> out [B, Lq, D]; head h uses columns
/// [h * dh, (h + 1) * dh). Per (batch, head): scores = q_h k_h^T by gemm, row softmax, out_h = p v_h by gemm, all
/// through strides.
pub fn attention(q: &[f32], segments: &[KeySegment], mask: Option<&[f32]>, s: &AttentionShape, out: &mut [f32]) {
    let dh = s.d / s.heads;
    let batch = q.len() / (s.lq * s.d);
    if few_queries_applies(s, mask.is_some()) {
        return few_queries(q, segments, s, out);
    }
    // Heads write interleaved columns of `out`, which cannot be split into disjoint slices: each (batch, head)
    // computes into its own buffer, then the heads are scattered into place.
    let heads: Vec<Vec<f32>> = (0..batch * s.heads)
        .into_par_iter()
        .map(|bh| {
            let (b, h) = (bh / s.heads, bh % s.heads);
            let qb = &q[b * s.lq * s.d + h * dh..];
            let mut scores = vec![0.0f32; s.lq * s.lk];
            let mut col = 0;
            for seg in segments {
                let kb = &seg.k[b * seg.len * s.d + h * dh..];
                let k_transposed = View { rs: 1, cs: s.d as isize };
                // Columns [col, col + len) of the score rows.
                let dst = View { rs: s.lk as isize, cs: 1 };
                gemm_view(
                    s.lq,
                    seg.len,
                    dh,
                    qb,
                    View::row_major(s.d),
                    kb,
                    k_transposed,
                    &mut scores[col..],
                    dst,
                    false,
                    Parallelism::None,
                );
                col += seg.len;
            }
            let mut p = vec![0.0f32; s.lq * s.lk];
            for i in 0..s.lq {
                let row = &mut scores[i * s.lk..(i + 1) * s.lk];
                match mask {
                    Some(m) => {
                        let mrow = &m[b * s.mask_batch_stride + i * s.lk..][..s.lk];
                        row.iter_mut().zip(mrow).for_each(|(x, m)| *x = *x * s.scale + m);
                    }
                    None => row.iter_mut().for_each(|x| *x *= s.scale),
                }
                softmax_row(row, &mut p[i * s.lk..(i + 1) * s.lk]);
            }
            let mut o = vec![0.0f32; s.lq * dh];
            let mut col = 0;
            for (i, seg) in segments.iter().enumerate() {
                let vb = &seg.v[b * seg.len * s.d + h * dh..];
                let pv = View { rs: s.lk as isize, cs: 1 };
                gemm_view(
                    s.lq,
                    dh,
                    seg.len,
                    &p[col..],
                    pv,
                    vb,
                    View::row_major(s.d),
                    &mut o,
                    View::row_major(dh),
                    i > 0,
                    Parallelism::None,
                );
                col += seg.len;
            }
            o
        })
        .collect();
    out.par_chunks_mut(s.lq * s.d).enumerate().for_each(|(b, ob)| {
        for (h, o) in heads[b * s.heads..(b + 1) * s.heads].iter().enumerate() {
            for i in 0..s.lq {
                ob[i * s.d + h * dh..i * s.d + (h + 1) * dh].copy_from_slice(&o[i * dh..(i + 1) * dh]);
            }
        }
    });
}

/// Up to this many queries per head (the action head's 16: one AVX-512 register holds a key's score for all of
/// them), `few_queries` runs instead of two gemm calls per head and segment, whose fixed cost (~15 us each here)
/// was most of the time.
const FEW_QUERIES: usize = 16;

/// Whether `few_queries` can run: AVX-512F, no mask, few queries and a head width of whole registers.
fn few_queries_applies(s: &AttentionShape, masked: bool) -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        !masked && s.lq <= FEW_QUERIES && (s.d / s.heads) % 16 == 0 && std::is_x86_feature_detected!("avx512f")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (s, masked);
        false
    }
}

/// `attention` for few queries, per (batch, head), with the scores kept transposed, [Lk, 16]: a key's scores for
/// every query fill one register, so the scores, the softmax over keys and p V all run 16 queries wide and no key
/// is ever transposed.
fn few_queries(q: &[f32], segments: &[KeySegment], s: &AttentionShape, out: &mut [f32]) {
    let dh = s.d / s.heads;
    let batch = q.len() / (s.lq * s.d);
    let heads: Vec<Vec<f32>> = (0..batch * s.heads)
        .into_par_iter()
        .map(|bh| {
            let mut o = vec![0.0f32; s.lq * dh];
            #[cfg(target_arch = "x86_64")]
            // SAFETY: few_queries_applies checked AVX-512F; shapes were validated with the graph.
            unsafe {
                few_queries_head_avx512(q, segments, s, bh / s.heads, bh % s.heads, &mut o)
            };
            o
        })
        .collect();
    for (bh, o) in heads.iter().enumerate() {
        let (b, h) = (bh / s.heads, bh % s.heads);
        for i in 0..s.lq {
            out[(b * s.lq + i) * s.d + h * dh..][..dh].copy_from_slice(&o[i * dh..(i + 1) * dh]);
        }
    }
}

/// One (batch, head) of `few_queries` into o [Lq, dh]. Separate multiplies and adds, as the gemm path rounds
/// them; queries past Lq are zeros, computed and dropped.
///
/// # Safety
/// AVX-512F must be available; q, the segments and o must have the shapes `s` describes.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn few_queries_head_avx512(
    q: &[f32],
    segments: &[KeySegment],
    s: &AttentionShape,
    b: usize,
    h: usize,
    o: &mut [f32],
) {
    use std::arch::x86_64::*;
    let dh = s.d / s.heads;
    assert!(q.len() >= (b + 1) * s.lq * s.d && o.len() == s.lq * dh && s.lq <= 16 && dh % 16 == 0);
    for seg in segments {
        assert!(seg.k.len() >= (b + 1) * seg.len * s.d && seg.v.len() >= (b + 1) * seg.len * s.d);
    }
    // q_h transposed, [dh, 16].
    let mut qt = vec![0.0f32; dh * 16];
    for i in 0..s.lq {
        for (dd, &x) in q[(b * s.lq + i) * s.d + h * dh..][..dh].iter().enumerate() {
            qt[dd * 16 + i] = x;
        }
    }
    // Scores, [Lk, 16], by blocks of 8 keys (8 independent accumulators); a short block repeats its last key.
    let mut st = vec![0.0f32; s.lk * 16];
    let scale = _mm512_set1_ps(s.scale);
    let mut col = 0;
    for seg in segments {
        let kb = seg.k.as_ptr().add(b * seg.len * s.d + h * dh);
        for j0 in (0..seg.len).step_by(8) {
            let n = (seg.len - j0).min(8);
            let keys: [*const f32; 8] = std::array::from_fn(|r| kb.add((j0 + r.min(n - 1)) * s.d));
            // The keys come from L3 (the action head's memory is computed once, then read by every evaluation),
            // a row of dh floats every s.d: prefetch the next block's.
            for r in 0..8.min(seg.len.saturating_sub(j0 + 8)) {
                prefetch_row(kb.add((j0 + 8 + r) * s.d), dh);
            }
            let mut acc = [_mm512_setzero_ps(); 8];
            for dd in 0..dh {
                let qv = _mm512_loadu_ps(qt.as_ptr().add(dd * 16));
                for (acc, key) in acc.iter_mut().zip(&keys) {
                    *acc = _mm512_add_ps(*acc, _mm512_mul_ps(_mm512_set1_ps(*key.add(dd)), qv));
                }
            }
            for (r, acc) in acc.iter().enumerate().take(n) {
                _mm512_storeu_ps(st.as_mut_ptr().add((col + j0 + r) * 16), _mm512_mul_ps(*acc, scale));
            }
        }
        col += seg.len;
    }
    // Softmax over keys, 16 queries at a time. A NaN score is skipped by the max and then poisons its sum.
    let mut m = _mm512_set1_ps(f32::NEG_INFINITY);
    for j in 0..s.lk {
        m = _mm512_max_ps(_mm512_loadu_ps(st.as_ptr().add(j * 16)), m);
    }
    let mut sum = _mm512_setzero_ps();
    for j in 0..s.lk {
        let p = st.as_mut_ptr().add(j * 16);
        let e = exp_avx512(_mm512_sub_ps(_mm512_loadu_ps(p), m));
        _mm512_storeu_ps(p, e);
        sum = _mm512_add_ps(sum, e);
    }
    let inv = _mm512_div_ps(_mm512_set1_ps(1.0), sum);
    for j in 0..s.lk {
        let p = st.as_mut_ptr().add(j * 16);
        _mm512_storeu_ps(p, _mm512_mul_ps(_mm512_loadu_ps(p), inv));
    }
    // o_h = p V_h, 16 output columns at a time: 16 accumulators, one per query.
    for c0 in (0..dh).step_by(16) {
        let mut acc = [_mm512_setzero_ps(); 16];
        let mut col = 0;
        for seg in segments {
            let vb = seg.v.as_ptr().add(b * seg.len * s.d + h * dh + c0);
            for j in 0..seg.len {
                if c0 == 0 && j + 8 < seg.len {
                    // The first pass brings each value row (dh floats, strided like the keys) in whole.
                    prefetch_row(vb.add((j + 8) * s.d), dh);
                }
                let v = _mm512_loadu_ps(vb.add(j * s.d));
                let p = st.as_ptr().add((col + j) * 16);
                for (i, acc) in acc.iter_mut().enumerate() {
                    *acc = _mm512_add_ps(*acc, _mm512_mul_ps(_mm512_set1_ps(*p.add(i)), v));
                }
            }
            col += seg.len;
        }
        for (i, acc) in acc.iter().enumerate().take(s.lq) {
            _mm512_storeu_ps(o.as_mut_ptr().add(i * dh + c0), *acc);
        }
    }
}

/// Prefetches `len` floats from `p` into L1, one cache line at a time.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn prefetch_row(p: *const f32, len: usize) {
    use std::arch::x86_64::*;
    for off in (0..len).step_by(16) {
        _mm_prefetch::<_MM_HINT_T0>(p.add(off) as *const i8);
    }
}

/// `elementwise::exp` on 16 lanes, the same operations in the same order (so the same bits).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn exp_avx512(x: std::arch::x86_64::__m512) -> std::arch::x86_64::__m512 {
    use std::arch::x86_64::*;
    let c = |v: f32| _mm512_set1_ps(v);
    // max / min return their second operand when either is NaN: NaN stays NaN.
    let x = _mm512_min_ps(c(88.3), _mm512_max_ps(c(-87.3), x));
    let round = c(12_582_912.0);
    let n = _mm512_sub_ps(_mm512_add_ps(_mm512_mul_ps(x, c(std::f32::consts::LOG2_E)), round), round);
    let r = _mm512_sub_ps(_mm512_sub_ps(x, _mm512_mul_ps(n, c(0.693_145_75))), _mm512_mul_ps(n, c(1.428_606_8e-6)));
    let mut p = c(1.0 / 720.0);
    for k in [1.0 / 120.0, 1.0 / 24.0, 1.0 / 6.0, 0.5, 1.0, 1.0] {
        p = _mm512_add_ps(c(k), _mm512_mul_ps(r, p));
    }
    let bits = _mm512_slli_epi32::<23>(_mm512_add_epi32(_mm512_cvtps_epi32(n), _mm512_set1_epi32(127)));
    _mm512_mul_ps(p, _mm512_castsi512_ps(bits))
}

/// q [B, G, D], k and v [B, G, S, D] -> out [B, G, D]: query g attends only to the S keys of group g.
pub fn grouped_attention(
    q: &[f32],
    k: &[f32],
    v: &[f32],
    s_keys: usize,
    d: usize,
    heads: usize,
    scale: f32,
    out: &mut [f32],
) {
    let dh = d / heads;
    out.par_chunks_mut(d).enumerate().for_each(|(g, o)| {
        let kg = &k[g * s_keys * d..(g + 1) * s_keys * d];
        let vg = &v[g * s_keys * d..(g + 1) * s_keys * d];
        let mut scores = vec![0.0f32; s_keys];
        let mut p = vec![0.0f32; s_keys];
        for h in 0..heads {
            let qh = &q[g * d + h * dh..][..dh];
            for (j, sc) in scores.iter_mut().enumerate() {
                *sc = qh.iter().zip(&kg[j * d + h * dh..][..dh]).map(|(a, b)| a * b).sum::<f32>() * scale;
            }
            softmax_row(&scores, &mut p);
            let oh = &mut o[h * dh..(h + 1) * dh];
            oh.fill(0.0);
            for (j, &pj) in p.iter().enumerate() {
                oh.iter_mut().zip(&vg[j * d + h * dh..][..dh]).for_each(|(o, v)| *o += pj * v);
            }
        }
    });
}
