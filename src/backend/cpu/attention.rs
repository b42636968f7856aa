//! Multi-head attention (dense, with an optional additive mask) and patch-grouped attention.

use super::elementwise::softmax_row;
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

/// q [B, Lq, D], k and v [B, Lk, D] -> out [B, Lq, D]; head h uses columns [h * dh, (h + 1) * dh).
pub fn attention(
    q: &[f32],
    k: &[f32],
    v: &[f32],
    mask: Option<&[f32]>,
    s: &AttentionShape,
    out: &mut [f32],
) {
    let dh = s.d / s.heads;
    // One task per (batch, query row): each writes its own output row.
    out.par_chunks_mut(s.d).enumerate().for_each(|(row, o)| {
        let (b, i) = (row / s.lq, row % s.lq);
        let qrow = &q[row * s.d..(row + 1) * s.d];
        let mut scores = vec![0.0f32; s.lk];
        let mut p = vec![0.0f32; s.lk];
        for h in 0..s.heads {
            let qh = &qrow[h * dh..(h + 1) * dh];
            for (j, sc) in scores.iter_mut().enumerate() {
                let kh = &k[(b * s.lk + j) * s.d + h * dh..][..dh];
                let dot: f32 = qh.iter().zip(kh).map(|(a, b)| a * b).sum();
                *sc =
                    dot * s.scale + mask.map_or(0.0, |m| m[b * s.mask_batch_stride + i * s.lk + j]);
            }
            softmax_row(&scores, &mut p);
            let oh = &mut o[h * dh..(h + 1) * dh];
            oh.fill(0.0);
            for (j, &pj) in p.iter().enumerate() {
                let vh = &v[(b * s.lk + j) * s.d + h * dh..][..dh];
                oh.iter_mut().zip(vh).for_each(|(o, v)| *o += pj * v);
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
                *sc = qh
                    .iter()
                    .zip(&kg[j * d + h * dh..][..dh])
                    .map(|(a, b)| a * b)
                    .sum::<f32>()
                    * scale;
            }
            softmax_row(&scores, &mut p);
            let oh = &mut o[h * dh..(h + 1) * dh];
            oh.fill(0.0);
            for (j, &pj) in p.iter().enumerate() {
                oh.iter_mut()
                    .zip(&vg[j * d + h * dh..][..dh])
                    .for_each(|(o, v)| *o += pj * v);
            }
        }
    });
}
