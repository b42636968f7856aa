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
