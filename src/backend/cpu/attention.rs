//! Multi-head attention (dense, with an optional additive mask) and patch-grouped attention.

use super::elementwise::softmax_row;
use super::matmul::{gemm_view, View};
use super::simd::{self, Tier};
use gemm::Parallelism;
use pulp::{Simd, WithSimd};
use rayon::prelude::*;

pub struct AttentionShape {
    pub lq: usize,
    pub lk: usize,
    pub d: usize,
    pub heads: usize,
    pub scale: f32,
    /// The mask's strides between batches and between heads (`graph::attention_mask_strides`).
    pub mask_strides: [usize; 2],
    /// The row widths of q's and of the keys' and values' inputs: d when dense, more when packed
    /// (`graph::AttentionCols`; the slices then start at their columns).
    pub q_stride: usize,
    pub kv_stride: usize,
}

impl AttentionShape {
    /// Whether every slice holds its rows: `rows` rows of `stride`, the last one read up to d.
    fn holds(&self, len: usize, rows: usize, stride: usize) -> bool {
        rows == 0 || len >= (rows - 1) * stride + self.d
    }
}

/// One block of keys with its values, [B, len, D] each (rows kv_stride apart). Attention over several segments is
/// attention over their concatenation, without building it (the action head's static memory plus its per-step time
/// tokens).
pub struct KeySegment<'a> {
    pub k: &'a [f32],
    pub v: &'a [f32],
    pub len: usize,
}

/// q [B, Lq, D] (rows q_stride apart) over the keys of every segment (Lk in all) -> out [B, Lq, D]; head h uses
/// columns [h * dh, (h + 1) * dh). Per (batch, head): scores = q_h k_h^T by gemm, row softmax, out_h = p v_h by
/// gemm, all through strides.
pub fn attention(q: &[f32], segments: &[KeySegment], mask: Option<&[f32]>, s: &AttentionShape, out: &mut [f32]) {
    let dh = s.d / s.heads;
    let batch = out.len() / (s.lq * s.d);
    if few_queries_applies(s, mask.is_some()) {
        return few_queries(Tier::current(), q, segments, s, out);
    }
    // Heads write interleaved columns of `out`, which cannot be split into disjoint slices: each (batch, head)
    // computes into its own buffer, then the heads are scattered into place.
    let heads: Vec<Vec<f32>> = (0..batch * s.heads)
        .into_par_iter()
        .map(|bh| {
            let (b, h) = (bh / s.heads, bh % s.heads);
            let qb = &q[b * s.lq * s.q_stride + h * dh..];
            let mut scores = vec![0.0f32; s.lq * s.lk];
            let mut col = 0;
            for seg in segments {
                let kb = &seg.k[b * seg.len * s.kv_stride + h * dh..];
                let k_transposed = View { rs: 1, cs: s.kv_stride as isize };
                // Columns [col, col + len) of the score rows.
                let dst = View { rs: s.lk as isize, cs: 1 };
                gemm_view(
                    s.lq,
                    seg.len,
                    dh,
                    qb,
                    View::row_major(s.q_stride),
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
                        let mrow = &m[b * s.mask_strides[0] + h * s.mask_strides[1] + i * s.lk..][..s.lk];
                        row.iter_mut().zip(mrow).for_each(|(x, m)| *x = *x * s.scale + m);
                    }
                    None => row.iter_mut().for_each(|x| *x *= s.scale),
                }
                softmax_row(row, &mut p[i * s.lk..(i + 1) * s.lk]);
            }
            let mut o = vec![0.0f32; s.lq * dh];
            let mut col = 0;
            for (i, seg) in segments.iter().enumerate() {
                let vb = &seg.v[b * seg.len * s.kv_stride + h * dh..];
                let pv = View { rs: s.lk as isize, cs: 1 };
                gemm_view(
                    s.lq,
                    dh,
                    seg.len,
                    &p[col..],
                    pv,
                    vb,
                    View::row_major(s.kv_stride),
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

/// Up to this many queries per head (the action head's 16: one AVX-512 register, two AVX2 ones, hold a key's score
/// for all of them), `few_queries` runs instead of two gemm calls per head and segment, whose fixed cost (~15 us
/// each on a Xeon) was most of the time.
const FEW_QUERIES: usize = 16;

/// Whether `few_queries` can run: a vector tier, no mask, few queries and a head width of whole registers.
fn few_queries_applies(s: &AttentionShape, masked: bool) -> bool {
    let vector = Tier::current() != Tier::Scalar;
    !masked && s.lq <= FEW_QUERIES && (s.d / s.heads).is_multiple_of(16) && vector
}

/// `attention` for few queries, per (batch, head), with the scores kept transposed, [Lk, 16]: a key's scores for
/// every query fill whole registers, so the scores, the softmax over keys and p V all run 16 queries wide and no
/// key is ever transposed. On `tier` (the tests run each).
fn few_queries(tier: Tier, q: &[f32], segments: &[KeySegment], s: &AttentionShape, out: &mut [f32]) {
    let dh = s.d / s.heads;
    let batch = out.len() / (s.lq * s.d);
    assert!(s.holds(q.len(), batch * s.lq, s.q_stride) && s.lq <= FEW_QUERIES && dh.is_multiple_of(16));
    assert_eq!(segments.iter().map(|seg| seg.len).sum::<usize>(), s.lk);
    for seg in segments {
        let rows = batch * seg.len;
        assert!(s.holds(seg.k.len(), rows, s.kv_stride) && s.holds(seg.v.len(), rows, s.kv_stride));
    }
    let heads: Vec<Vec<f32>> = (0..batch * s.heads)
        .into_par_iter()
        .map(|bh| {
            let mut o = vec![0.0f32; s.lq * dh];
            simd::dispatch(tier, FewQueriesHead { q, segments, s, b: bh / s.heads, h: bh % s.heads, o: &mut o });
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

/// One (batch, head) of `few_queries` into o [Lq, dh]; queries past Lq are zeros, computed and dropped. Shapes were
/// checked by `few_queries`.
struct FewQueriesHead<'a> {
    q: &'a [f32],
    segments: &'a [KeySegment<'a>],
    s: &'a AttentionShape,
    b: usize,
    h: usize,
    o: &'a mut [f32],
}

impl WithSimd for FewQueriesHead<'_> {
    type Output = ();
    #[inline(always)]
    fn with_simd<S: Simd>(self, simd: S) {
        // Accumulators: KB keys (for the scores) or value columns (for p V) x Q registers of 16 queries, with room
        // for Q query or p registers and a broadcast.
        match S::F32_LANES {
            16 => few_queries_head::<S, 8, 1>(simd, self),
            8 => few_queries_head::<S, 4, 2>(simd, self),
            4 => few_queries_head::<S, 4, 4>(simd, self),
            _ => few_queries_head::<S, 1, 16>(simd, self),
        }
    }
}

/// Q registers hold a key's 16 scores (Q x lanes = 16); KB keys' scores, and then KB columns of p V, are
/// accumulated at once.
#[inline(always)]
fn few_queries_head<S: Simd, const KB: usize, const Q: usize>(simd: S, t: FewQueriesHead) {
    let FewQueriesHead { q, segments, s, b, h, o } = t;
    let lanes = S::F32_LANES;
    // The loads of qt and st below stay inside a row of 16 only so.
    assert!(Q * lanes == 16 && 16 % KB == 0 && KB <= 16);
    let dh = s.d / s.heads;
    // q_h transposed, [dh, 16].
    let mut qt = vec![0.0f32; dh * 16];
    for i in 0..s.lq {
        for (dd, &x) in q[(b * s.lq + i) * s.q_stride + h * dh..][..dh].iter().enumerate() {
            qt[dd * 16 + i] = x;
        }
    }
    // SAFETY (every `simd::load` of qt and st below): rows are 16 floats, offsets c * lanes + lanes <= 16 (Q x
    // lanes = 16), and the row is inside.
    // Scores, [Lk, 16], by blocks of KB keys; a short block repeats its last key.
    let mut st = vec![0.0f32; s.lk * 16];
    let scale = simd.splat_f32s(s.scale);
    let mut col = 0;
    for seg in segments {
        let kb = &seg.k[b * seg.len * s.kv_stride + h * dh..];
        for j0 in (0..seg.len).step_by(KB) {
            let n = (seg.len - j0).min(KB);
            let keys: [&[f32]; KB] = std::array::from_fn(|r| &kb[(j0 + r.min(n - 1)) * s.kv_stride..][..dh]);
            // The keys come from L3 (the action head's memory is computed once, then read by every evaluation),
            // a row of dh floats every kv_stride: prefetch the next block's.
            for r in 0..KB.min(seg.len.saturating_sub(j0 + KB)) {
                prefetch_row(&kb[(j0 + KB + r) * s.kv_stride..][..dh]);
            }
            let mut acc = [[simd.splat_f32s(0.0); Q]; KB];
            for dd in 0..dh {
                let qv: [S::f32s; Q] =
                    std::array::from_fn(|c| unsafe { simd::load::<S>(qt.as_ptr().add(dd * 16 + c * lanes)) });
                for (acc, key) in acc.iter_mut().zip(&keys) {
                    let k = simd.splat_f32s(key[dd]);
                    for (a, q) in acc.iter_mut().zip(&qv) {
                        *a = simd.mul_add_e_f32s(k, *q, *a);
                    }
                }
            }
            for (r, acc) in acc.iter().enumerate().take(n) {
                for (c, a) in acc.iter().enumerate() {
                    let at = (col + j0 + r) * 16 + c * lanes;
                    simd.partial_store_f32s(&mut st[at..at + lanes], simd.mul_f32s(*a, scale));
                }
            }
        }
        col += seg.len;
    }
    // Softmax over keys, 16 queries at a time, left unnormalised: p V is divided by the sums at the end. A NaN
    // score is skipped by the max and then poisons its sum.
    let mut inv = [simd.splat_f32s(0.0); Q];
    for (c, inv) in inv.iter_mut().enumerate() {
        let row = |j: usize| j * 16 + c * lanes;
        let mut m = simd.splat_f32s(f32::NEG_INFINITY);
        for j in 0..s.lk {
            m = simd.max_f32s(unsafe { simd::load::<S>(st.as_ptr().add(row(j))) }, m);
        }
        let mut sum = simd.splat_f32s(0.0);
        for j in 0..s.lk {
            let e = exp(simd, simd.sub_f32s(unsafe { simd::load::<S>(st.as_ptr().add(row(j))) }, m));
            simd.partial_store_f32s(&mut st[row(j)..row(j) + lanes], e);
            sum = simd.add_f32s(sum, e);
        }
        *inv = simd.div_f32s(simd.splat_f32s(1.0), sum);
    }
    // (p V_h)^T = V_h^T p, [dh, 16], the scores' loop with value columns for keys: KB columns at a time over every
    // key, a column's 16 sums in Q registers. A key's p is one row of st, its KB values adjacent floats of one
    // value row. (Packing V_h's column blocks into one stream first was slower at 16 x 394 x 8 heads of 64.)
    let mut ot = vec![0.0f32; dh * 16];
    for d0 in (0..dh).step_by(KB) {
        let mut acc = [[simd.splat_f32s(0.0); Q]; KB];
        let mut col = 0;
        for seg in segments {
            let vb = &seg.v[b * seg.len * s.kv_stride + h * dh + d0..];
            for j in 0..seg.len {
                if d0 == 0 && j + 8 < seg.len {
                    // The first pass brings each value row (dh floats, strided like the keys) in whole.
                    prefetch_row(&vb[(j + 8) * s.kv_stride..][..dh]);
                }
                let p: [S::f32s; Q] =
                    std::array::from_fn(|c| unsafe { simd::load::<S>(st.as_ptr().add((col + j) * 16 + c * lanes)) });
                for (acc, &v) in acc.iter_mut().zip(&vb[j * s.kv_stride..][..KB]) {
                    let v = simd.splat_f32s(v);
                    for (a, p) in acc.iter_mut().zip(&p) {
                        *a = simd.mul_add_e_f32s(v, *p, *a);
                    }
                }
            }
            col += seg.len;
        }
        for (r, acc) in acc.iter().enumerate() {
            for (c, (a, inv)) in acc.iter().zip(&inv).enumerate() {
                let at = (d0 + r) * 16 + c * lanes;
                simd.partial_store_f32s(&mut ot[at..at + lanes], simd.mul_f32s(*a, *inv));
            }
        }
    }
    for (i, o) in o.chunks_exact_mut(dh).enumerate() {
        for (dd, o) in o.iter_mut().enumerate() {
            *o = ot[dd * 16 + i];
        }
    }
}

/// Prefetches a row into L1, one cache line at a time (x86; elsewhere the hardware prefetcher is left to it).
#[inline(always)]
fn prefetch_row(row: &[f32]) {
    #[cfg(target_arch = "x86_64")]
    for off in (0..row.len()).step_by(16) {
        // SAFETY: prefetch never faults; the address is inside `row`.
        #[allow(unused_unsafe)]
        unsafe {
            std::arch::x86_64::_mm_prefetch::<{ std::arch::x86_64::_MM_HINT_T0 }>(row.as_ptr().add(off) as *const i8)
        };
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = row;
}

/// `elementwise::exp` on a register, the same operations in the same order (so the same bits). 2^n is built from
/// n's bits without a float-to-int conversion: n + 1.5 * 2^23 holds n in its low mantissa bits.
#[inline(always)]
fn exp<S: Simd>(simd: S, x: S::f32s) -> S::f32s {
    let c = |v: f32| simd.splat_f32s(v);
    let xc = simd.min_f32s(c(88.3), simd.max_f32s(c(-87.3), x));
    let round = c(12_582_912.0);
    let n = simd.sub_f32s(simd.add_f32s(simd.mul_f32s(xc, c(std::f32::consts::LOG2_E)), round), round);
    let r = simd.sub_f32s(simd.sub_f32s(xc, simd.mul_f32s(n, c(0.693_145_75))), simd.mul_f32s(n, c(1.428_606_8e-6)));
    let mut p = c(1.0 / 720.0);
    for k in [1.0 / 120.0, 1.0 / 24.0, 1.0 / 6.0, 0.5, 1.0, 1.0] {
        p = simd.add_f32s(c(k), simd.mul_f32s(r, p));
    }
    // n in [-126, 128]: (n + 127) << 23 as a multiply, n + 127 from the bits of n + 1.5 * 2^23.
    let biased = simd.sub_u32s(simd.transmute_u32s_f32s(simd.add_f32s(n, round)), simd.splat_u32s(0x4B40_0000 - 127));
    let pow2 = simd.transmute_f32s_u32s(simd.mul_u32s(biased, simd.splat_u32s(1 << 23)));
    // NaN in, NaN out, whatever the tier's min and max do with it.
    simd.select_f32s(simd.equal_f32s(x, x), simd.mul_f32s(p, pow2), x)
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tensor::{Rng, Tensor};

    /// softmax(q k^T * scale) v per (batch, head) in f64, over the segments' concatenation.
    fn reference(q: &[f32], segs: &[(Vec<f32>, Vec<f32>, usize)], s: &AttentionShape) -> Vec<f64> {
        let dh = s.d / s.heads;
        let batch = q.len() / (s.lq * s.d);
        let mut out = vec![0.0; q.len()];
        for b in 0..batch {
            for h in 0..s.heads {
                for i in 0..s.lq {
                    let qi = &q[(b * s.lq + i) * s.d + h * dh..][..dh];
                    let mut scores = Vec::new();
                    let mut values = Vec::new();
                    for (k, v, len) in segs {
                        for j in 0..*len {
                            let kj = &k[(b * len + j) * s.d + h * dh..][..dh];
                            let dot: f64 = qi.iter().zip(kj).map(|(a, b)| *a as f64 * *b as f64).sum();
                            scores.push(dot * s.scale as f64);
                            values.push(&v[(b * len + j) * s.d + h * dh..][..dh]);
                        }
                    }
                    let m = scores.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                    let e: Vec<f64> = scores.iter().map(|x| (x - m).exp()).collect();
                    let sum: f64 = e.iter().sum();
                    for (p, v) in e.iter().zip(&values) {
                        for (dd, &x) in v.iter().enumerate() {
                            out[(b * s.lq + i) * s.d + h * dh + dd] += p / sum * x as f64;
                        }
                    }
                }
            }
        }
        out
    }

    /// `few_queries_head` with a blocking of the test's choice, where Q registers hold 16 floats on the tier.
    struct Blocked<'a, const KB: usize, const Q: usize>(FewQueriesHead<'a>);

    impl<const KB: usize, const Q: usize> WithSimd for Blocked<'_, KB, Q> {
        type Output = bool;
        fn with_simd<S: Simd>(self, simd: S) -> bool {
            let fits = Q * S::F32_LANES == 16;
            if fits {
                few_queries_head::<S, KB, Q>(simd, self.0);
            }
            fits
        }
    }

    #[test]
    fn every_register_blocking_of_few_queries_is_right_on_every_tier() {
        let mut rng = Rng::new(12);
        let (lq, heads, dh, lens) = (13, 2, 32, [11usize, 6]);
        let d = heads * dh;
        let s = AttentionShape {
            lq,
            lk: lens.iter().sum(),
            d,
            heads,
            scale: 0.2,
            mask_strides: [0, 0],
            q_stride: d,
            kv_stride: d,
        };
        let q = Tensor::randn([lq * d], 1.0, &mut rng).data;
        let segs: Vec<_> = lens
            .iter()
            .map(|&len| {
                (Tensor::randn([len * d], 1.0, &mut rng).data, Tensor::randn([len * d], 1.0, &mut rng).data, len)
            })
            .collect();
        let views: Vec<_> = segs.iter().map(|(k, v, len)| KeySegment { k, v, len: *len }).collect();
        let want = reference(&q, &segs, &s);
        for tier in Tier::available() {
            type Run<'a> = &'a dyn Fn(FewQueriesHead) -> bool;
            let runs: [(&str, Run); 8] = [
                ("8x1", &|t| simd::dispatch(tier, Blocked::<8, 1>(t))),
                ("16x1", &|t| simd::dispatch(tier, Blocked::<16, 1>(t))),
                ("8x2", &|t| simd::dispatch(tier, Blocked::<8, 2>(t))),
                ("4x2", &|t| simd::dispatch(tier, Blocked::<4, 2>(t))),
                ("1x2", &|t| simd::dispatch(tier, Blocked::<1, 2>(t))),
                ("4x4", &|t| simd::dispatch(tier, Blocked::<4, 4>(t))),
                ("2x4", &|t| simd::dispatch(tier, Blocked::<2, 4>(t))),
                ("1x16", &|t| simd::dispatch(tier, Blocked::<1, 16>(t))),
            ];
            for (name, run) in runs {
                for h in 0..heads {
                    let mut o = vec![f32::NAN; lq * dh];
                    if !run(FewQueriesHead { q: &q, segments: &views, s: &s, b: 0, h, o: &mut o }) {
                        break; // this blocking does not fit the tier's registers
                    }
                    for i in 0..lq {
                        for dd in 0..dh {
                            let (got, want) = (o[i * dh + dd] as f64, want[i * d + h * dh + dd]);
                            assert!(
                                (got - want).abs() <= 1e-5 * (1.0 + want.abs()),
                                "{tier} {name} head {h} [{i}, {dd}]: {got} vs {want}"
                            );
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn few_queries_matches_a_plain_loop_on_every_tier_and_awkward_shapes() {
        let mut rng = Rng::new(11);
        // (batch, lq, heads, dh, segment lengths)
        let shapes =
            [(1, 16, 4, 16, vec![129, 16]), (2, 5, 2, 32, vec![7]), (1, 1, 1, 64, vec![1, 3]), (1, 16, 3, 48, vec![9])];
        for tier in Tier::available() {
            for (batch, lq, heads, dh, lens) in &shapes {
                let d = heads * dh;
                let s = AttentionShape {
                    lq: *lq,
                    lk: lens.iter().sum(),
                    d,
                    heads: *heads,
                    scale: 1.0 / (*dh as f32).sqrt(),
                    mask_strides: [0, 0],
                    q_stride: d,
                    kv_stride: d,
                };
                let q = Tensor::randn([batch * lq * d], 1.0, &mut rng).data;
                let segs: Vec<_> = lens
                    .iter()
                    .map(|&len| {
                        let k = Tensor::randn([batch * len * d], 1.0, &mut rng).data;
                        (k, Tensor::randn([batch * len * d], 1.0, &mut rng).data, len)
                    })
                    .collect();
                let views: Vec<_> = segs.iter().map(|(k, v, len)| KeySegment { k, v, len: *len }).collect();
                let mut out = vec![f32::NAN; q.len()];
                few_queries(tier, &q, &views, &s, &mut out);
                for (i, (got, want)) in out.iter().zip(reference(&q, &segs, &s)).enumerate() {
                    assert!(
                        (*got as f64 - want).abs() <= 1e-5 * (1.0 + want.abs()),
                        "{tier} {batch}x{lq}x{heads}x{dh} {lens:?} [{i}]: {got} vs {want}"
                    );
                }
                // A NaN key poisons its head's outputs, and only its head's.
                let mut poisoned = segs.clone();
                poisoned[0].0[0] = f32::NAN;
                let views: Vec<_> = poisoned.iter().map(|(k, v, len)| KeySegment { k, v, len: *len }).collect();
                few_queries(tier, &q, &views, &s, &mut out);
                for i in 0..*lq {
                    assert!(out[i * d..i * d + dh].iter().all(|x| x.is_nan()), "{tier}: NaN lost in head 0");
                    assert!(out[i * d + dh..(i + 1) * d].iter().all(|x| x.is_finite()), "{tier}: NaN spread");
                }
            }
        }
    }
}
