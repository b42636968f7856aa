//! Data movement: strided copies (permute, slice, concat), nearest upsampling, mean over an axis, and the
//! sinusoidal embedding.

use crate::graph::Sinusoidal;
use rayon::prelude::*;

/// out[idx] = src[src_offset + sum(idx_i * src_strides_i)] over the region `dims` (row-major in `out`).
/// Permute, slice and each part of a concat are this one copy with different strides, as on the GPU. Rows of the
/// last dim are copied whole: their start is unravelled once, and a contiguous row is one memcpy.
pub fn copy_strided(src: &[f32], dims: &[usize], src_strides: &[usize], src_offset: usize, out: &mut [f32]) {
    let rank = dims.len();
    let (inner, step) = (dims[rank - 1], src_strides[rank - 1]);
    let rows_per_task = (1usize << 14).div_ceil(inner).max(1);
    out.par_chunks_mut(inner * rows_per_task).enumerate().for_each(|(c, o)| {
        for (j, row) in o.chunks_mut(inner).enumerate() {
            let mut rem = c * rows_per_task + j;
            let mut si = src_offset;
            for d in (0..rank - 1).rev() {
                si += (rem % dims[d]) * src_strides[d];
                rem /= dims[d];
            }
            if step == 1 {
                row.copy_from_slice(&src[si..si + inner]);
            } else {
                row.iter_mut().enumerate().for_each(|(k, o)| *o = src[si + k * step]);
            }
        }
    });
}

/// [N, C, H, W] -> [N, C, OH, OW] with PyTorch's legacy nearest rule. The source column of each output column is
/// tabulated once (two divisions per element were most of the time).
pub fn upsample_nearest(x: &[f32], h: usize, w: usize, oh: usize, ow: usize, out: &mut [f32]) {
    let sx: Vec<usize> = (0..ow).map(|xx| ((xx * w) / ow).min(w - 1)).collect();
    out.par_chunks_mut(oh * ow).enumerate().for_each(|(p, o)| {
        let src = &x[p * h * w..(p + 1) * h * w];
        for (y, line) in o.chunks_exact_mut(ow).enumerate() {
            let srow = &src[((y * h) / oh).min(h - 1) * w..][..w];
            line.iter_mut().zip(&sx).for_each(|(d, &i)| *d = srow[i]);
        }
    });
}

/// x [planes, h, w] -> out [planes, h, w]: each output the largest input within `radius` steps (|dy| + |dx| <=
/// radius) inside the plane.
pub fn dilate(x: &[f32], h: usize, w: usize, radius: usize, out: &mut [f32]) {
    let r = radius as isize;
    out.par_chunks_mut(h * w).enumerate().for_each(|(p, o)| {
        let src = &x[p * h * w..(p + 1) * h * w];
        for (i, d) in o.iter_mut().enumerate() {
            let (y, x) = ((i / w) as isize, (i % w) as isize);
            let mut m = f32::NEG_INFINITY;
            for dy in (-r).max(-y)..=r.min(h as isize - 1 - y) {
                let reach = r - dy.abs();
                let row = &src[(y + dy) as usize * w..][..w];
                for v in &row[(x - reach).max(0) as usize..=(x + reach).min(w as isize - 1) as usize] {
                    m = m.max(*v);
                }
            }
            *d = m;
        }
    });
}

/// The image crate's triangle-filter taps from `len` pixels to `out` (`imageops::resize`'s horizontal and vertical
/// passes: support 1, widened by the ratio when shrinking, normalised to sum 1): for each output index, its first
/// source index and the weights from there. WGSL's `resample` computes the same in the same order.
pub fn triangle_taps(len: usize, out: usize) -> Vec<(usize, Vec<f32>)> {
    let ratio = len as f32 / out as f32;
    let support = ratio.max(1.0);
    (0..out)
        .map(|o| {
            let centre = (o as f32 + 0.5) * ratio;
            let left = ((centre - support).floor() as i64).clamp(0, len as i64 - 1) as usize;
            let right = ((centre + support).ceil() as i64).clamp(left as i64 + 1, len as i64) as usize;
            let centre = centre - 0.5;
            let ws: Vec<f32> = (left..right).map(|i| (1.0 - ((i as f32 - centre) / support).abs()).max(0.0)).collect();
            let sum: f32 = ws.iter().sum();
            (left, ws.into_iter().map(|w| w / sum).collect())
        })
        .collect()
}

/// x [outer, len, inner] -> out [outer, size, inner] by the triangle filter along the middle axis.
pub fn resample(x: &[f32], len: usize, inner: usize, size: usize, out: &mut [f32]) {
    let taps = triangle_taps(len, size);
    out.par_chunks_mut(size * inner).enumerate().for_each(|(p, o)| {
        let src = &x[p * len * inner..(p + 1) * len * inner];
        if inner == 1 {
            // Along the last axis each output is one short dot product (the same sum, in the same order).
            for ((left, ws), d) in taps.iter().zip(o.iter_mut()) {
                *d = ws.iter().zip(&src[*left..]).fold(0.0, |acc, (w, v)| acc + v * w);
            }
            return;
        }
        for ((left, ws), line) in taps.iter().zip(o.chunks_exact_mut(inner)) {
            line.fill(0.0);
            for (k, w) in ws.iter().enumerate() {
                let row = &src[(left + k) * inner..][..inner];
                line.iter_mut().zip(row).for_each(|(d, &v)| *d += v * w);
            }
        }
    });
}

/// PyTorch's bilinear taps along one axis (align_corners=False, as `upsample_bilinear2d`'s CPU kernel computes
/// them in f32): for each output index, the two source indices and the second one's weight.
fn bilinear_taps(out: usize, len: usize) -> Vec<(usize, usize, f32)> {
    let scale = len as f32 / out as f32;
    (0..out)
        .map(|d| {
            let src = (scale * (d as f32 + 0.5) - 0.5).max(0.0);
            let i0 = (src as usize).min(len - 1);
            let i1 = (i0 + 1).min(len - 1);
            (i0, i1, (src - i0 as f32).clamp(0.0, 1.0))
        })
        .collect()
}

/// x [planes, h, w] -> out [planes, oh, ow], bilinear with PyTorch's align_corners=False rule.
pub fn resize_bilinear(x: &[f32], h: usize, w: usize, oh: usize, ow: usize, out: &mut [f32]) {
    let (ty, tx) = (bilinear_taps(oh, h), bilinear_taps(ow, w));
    out.par_chunks_mut(oh * ow).enumerate().for_each(|(p, o)| {
        let src = &x[p * h * w..(p + 1) * h * w];
        for (line, &(y0, y1, ly)) in o.chunks_exact_mut(ow).zip(&ty) {
            let (r0, r1) = (&src[y0 * w..][..w], &src[y1 * w..][..w]);
            for (d, &(x0, x1, lx)) in line.iter_mut().zip(&tx) {
                // PyTorch's order: h0 * (w0 * a + w1 * b) + h1 * (w0 * c + w1 * d).
                *d = (1.0 - ly) * ((1.0 - lx) * r0[x0] + lx * r0[x1]) + ly * ((1.0 - lx) * r1[x0] + lx * r1[x1]);
            }
        }
    });
}

/// Shape viewed as [outer, axis, inner] -> [outer, inner] (outer = out.len() / inner).
pub fn mean(x: &[f32], axis: usize, inner: usize, out: &mut [f32]) {
    out.par_chunks_mut(inner).enumerate().for_each(|(o, dst)| {
        dst.fill(0.0);
        for a in 0..axis {
            dst.iter_mut().zip(&x[(o * axis + a) * inner..][..inner]).for_each(|(d, v)| *d += v);
        }
        dst.iter_mut().for_each(|d| *d /= axis as f32);
    });
}

pub fn sinusoidal(t: &[f32], p: &Sinusoidal, out: &mut [f32]) {
    let half = p.dim / 2;
    let denom = (half - p.denominator_shift) as f32;
    out.par_chunks_mut(p.dim).zip(t.par_iter()).for_each(|(o, &t)| {
        for i in 0..half {
            let arg = p.scale * t * (-(p.max_period.ln()) * i as f32 / denom).exp();
            let (s, c) = arg.sin_cos();
            let (first, second) = if p.cos_first { (c, s) } else { (s, c) };
            o[i] = first;
            o[half + i] = second;
        }
    });
}
