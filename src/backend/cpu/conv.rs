//! NCHW conv2d: depthwise directly, stride-1 3x3 ones as Winograd F(2x2, 3x3), everything else as im2col + GEMM per
//! group; transposed as GEMM + col2im.

use super::matmul::{gemm_into, gemm_ptr, SharedOut, View};
use super::simd::{self, Tier};
use super::{bf16, Precision};
use gemm::Parallelism;
use pulp::{Simd, WithSimd};
use rayon::prelude::*;

pub struct ConvShape {
    pub n: usize,
    pub c: usize,
    pub h: usize,
    pub w: usize,
    pub o: usize,
    pub kh: usize,
    pub kw: usize,
    pub ho: usize,
    pub wo: usize,
    pub stride: [usize; 2],
    pub padding: [usize; 2],
    pub groups: usize,
}

impl ConvShape {
    /// The shape of a convolution of x [N, C, H, W] by w [O, C / groups, kh, kw] (shapes checked by the graph).
    pub fn new(x: &[usize], w: &[usize], stride: [usize; 2], padding: [usize; 2], groups: usize) -> ConvShape {
        ConvShape {
            n: x[0],
            c: x[1],
            h: x[2],
            w: x[3],
            o: w[0],
            kh: w[2],
            kw: w[3],
            ho: (x[2] + 2 * padding[0] - w[2]) / stride[0] + 1,
            wo: (x[3] + 2 * padding[1] - w[3]) / stride[1] + 1,
            stride,
            padding,
            groups,
        }
    }

    /// A transposed convolution of x [N, C, H, W] by w [C, O, kh, kw] into out [N, O, HO, WO] (checked by the
    /// graph); `h`, `w` are the input's and `ho`, `wo` the output's, as for a convolution.
    pub fn transposed(x: &[usize], w: &[usize], out: &[usize], stride: [usize; 2], padding: [usize; 2]) -> Self {
        let (kh, kw) = (w[2], w[3]);
        ConvShape {
            n: x[0],
            c: x[1],
            h: x[2],
            w: x[3],
            o: w[1],
            kh,
            kw,
            ho: out[2],
            wo: out[3],
            stride,
            padding,
            groups: 1,
        }
    }
}

/// The transposed convolution as PyTorch computes it: col [O * kh * kw, H * W] = W^T x (one GEMM per image),
/// then every output plane gathers the columns whose windows cover it (col2im), in parallel over planes.
pub fn conv_transpose2d(x: &[f32], w: &[f32], bias: Option<&[f32]>, s: &ConvShape, out: &mut [f32]) {
    let (plane, hw, taps) = (s.ho * s.wo, s.h * s.w, s.kh * s.kw);
    let mut col = vec![0.0f32; s.o * taps * hw];
    for n in 0..s.n {
        gemm_into(
            s.o * taps,
            hw,
            s.c,
            w,
            View::transposed(s.o * taps),
            &x[n * s.c * hw..],
            View::row_major(hw),
            &mut col,
            false,
            Parallelism::Rayon(rayon::current_num_threads()),
        );
        let planes = &mut out[n * s.o * plane..(n + 1) * s.o * plane];
        planes.par_chunks_mut(plane).enumerate().for_each(|(o, dst)| {
            dst.fill(bias.map_or(0.0, |b| b[o]));
            for (t, src) in col[o * taps * hw..(o + 1) * taps * hw].chunks_exact(hw).enumerate() {
                let (ky, kx) = (t / s.kw, t % s.kw);
                for iy in 0..s.h {
                    // Output row iy * stride + ky - pad, if inside the map.
                    let Some(oy) = (iy * s.stride[0] + ky).checked_sub(s.padding[0]).filter(|&y| y < s.ho) else {
                        continue;
                    };
                    for ix in 0..s.w {
                        if let Some(ox) = (ix * s.stride[1] + kx).checked_sub(s.padding[1]).filter(|&x| x < s.wo) {
                            dst[oy * s.wo + ox] += src[iy * s.w + ix];
                        }
                    }
                }
            }
        });
    }
}

pub fn conv2d(x: &[f32], w: &[f32], bias: Option<&[f32]>, s: &ConvShape, out: &mut [f32]) {
    conv2d_at(Precision::F32, x, w, bias, s, out)
}

/// `conv2d` with its GEMMs (im2col's and Winograd's) at `precision`; depthwise convolutions stay f32.
pub fn conv2d_at(precision: Precision, x: &[f32], w: &[f32], bias: Option<&[f32]>, s: &ConvShape, out: &mut [f32]) {
    if s.groups == s.c && s.o == s.c {
        return depthwise(Tier::current(), x, w, bias, s, out);
    }
    if winograd_fits(s) {
        return winograd_at(precision, x, &winograd_filters(w, s), bias, s, out);
    }
    im2col_gemm(precision, x, w, bias, s, out)
}

/// Any convolution as im2col + GEMM per group (1x1 ones straight as GEMMs).
fn im2col_gemm(precision: Precision, x: &[f32], w: &[f32], bias: Option<&[f32]>, s: &ConvShape, out: &mut [f32]) {
    let plane = s.ho * s.wo;
    // Start from the bias (or zero): the f32 GEMMs accumulate into `out`; the bf16 one starts from the bias itself.
    if precision == Precision::F32 {
        out.par_chunks_mut(plane).enumerate().for_each(|(i, p)| p.fill(bias.map_or(0.0, |b| b[i % s.o])));
    }
    let (cg, og) = (s.c / s.groups, s.o / s.groups);
    let kdim = cg * s.kh * s.kw;
    let direct = s.kh == 1 && s.kw == 1 && s.stride == [1, 1] && s.padding == [0, 0];
    let mut col = if direct { Vec::new() } else { vec![0.0f32; kdim * plane] };
    // A 1x1 convolution of as many images as a multiple of the threads, on maps too small for `pixel_blocks`: one
    // image's GEMM per thread. With gemm threading each image in turn, the ConvNeXt's 28 x 28 1x1 convolutions of
    // two cameras ran at 71-78% of the FMA peak on 2 Zen 5 cores; one image a thread, at 82-84%.
    let threads = rayon::current_num_threads();
    if precision == Precision::F32 && direct && s.groups == 1 && s.n.is_multiple_of(threads) && plane < 2 * PIXEL_BLOCK
    {
        out.par_chunks_mut(s.o * plane).zip(x.par_chunks(s.c * plane)).for_each(|(dst, xn)| {
            let (a, b) = (View::row_major(kdim), View::row_major(plane));
            gemm_into(s.o, plane, kdim, w, a, xn, b, dst, true, Parallelism::None);
        });
        return;
    }
    for n in 0..s.n {
        for g in 0..s.groups {
            let xg = &x[(n * s.c + g * cg) * s.h * s.w..];
            let src: &[f32] = if direct {
                xg
            } else {
                im2col(xg, cg, s, &mut col);
                &col
            };
            let dst = &mut out[(n * s.o + g * og) * plane..(n * s.o + (g + 1) * og) * plane];
            let wg = &w[g * og * kdim..];
            if precision == Precision::Bf16 {
                let src = bf16::PackedB::new(kdim, plane, src, View::row_major(plane));
                let start = bias.map_or(bf16::Start::Zero, |b| bf16::Start::RowBias(&b[g * og..(g + 1) * og]));
                bf16::gemm(og, plane, kdim, wg, View::row_major(kdim), &src, dst, plane, start);
                continue;
            }
            if plane >= 2 * PIXEL_BLOCK && rayon::current_num_threads() > 1 {
                pixel_blocks(og, plane, kdim, wg, src, dst);
                continue;
            }
            gemm_into(
                og,
                plane,
                kdim,
                wg,
                View::row_major(kdim),
                src,
                View::row_major(plane),
                dst,
                true,
                Parallelism::Rayon(rayon::current_num_threads()),
            );
        }
    }
}

/// Whether a convolution takes `winograd`: 3x3, stride 1, no groups (the FPN's and hr_smooth's 3x3 convolutions),
/// with channels enough (16 x 16) that the GEMMs' savings outweigh the transforms.
pub fn winograd_fits(s: &ConvShape) -> bool {
    [s.kh, s.kw] == [3, 3] && s.stride == [1, 1] && s.groups == 1 && s.c * s.o >= 16 * 16
}

/// Winograd's F(2x2, 3x3) (Lavin and Gray, "Fast Algorithms for Convolutional Neural Networks", 2016): each 2x2
/// block of outputs comes from a 4x4 input tile d and each 3x3 filter g as A^T [(G g G^T) . (B^T d B)] A, so the
/// channel sums become 16 GEMMs U_e [O, C] x V_e [C, tiles], one per element e of the 4x4 transform, with 2.25x
/// fewer multiply-adds than im2col's [O, 9C] x [9C, pixels]. The transforms are O(C * pixels) and take only adds
/// and halvings, so the rounding stays close to the direct sum's (larger tiles' transforms would not).
pub fn winograd(x: &[f32], u: &[f32], bias: Option<&[f32]>, s: &ConvShape, out: &mut [f32]) {
    winograd_at(Precision::F32, x, u, bias, s, out)
}

/// `winograd` with its 16 GEMMs at `precision`.
pub fn winograd_at(precision: Precision, x: &[f32], u: &[f32], bias: Option<&[f32]>, s: &ConvShape, out: &mut [f32]) {
    let (c, o) = (s.c, s.o);
    let (th, tw) = (s.ho.div_ceil(2), s.wo.div_ceil(2));
    assert_eq!(u.len(), 16 * o * c, "U of winograd_filters");
    // Whole rows of tiles a block at a time, so that the transforms run along rows and the transformed block
    // (V [16, C, block], M [16, O, block]) stays in the last-level cache, in scratch this thread keeps between
    // calls (fresh pages cost more than the transforms). The scratch is taken out for the call, not borrowed:
    // while this call waits on its parallel parts, rayon may run another convolution on this thread (another
    // policy's, sharing the pool), which then finds none and allocates its own.
    let rows = (WINOGRAD_BLOCK / tw).clamp(1, th);
    let block = rows * tw;
    let mut scratch = WINOGRAD_SCRATCH.take();
    scratch.resize(scratch.len().max(16 * (c + o) * block), 0.0);
    {
        let (v, rest) = scratch.split_at_mut(16 * c * block);
        let m = &mut rest[..16 * o * block];
        let plane = s.ho * s.wo;
        for n in 0..s.n {
            let xn = &x[n * c * s.h * s.w..(n + 1) * c * s.h * s.w];
            let yn = &mut out[n * o * plane..(n + 1) * o * plane];
            for ty0 in (0..th).step_by(rows) {
                let tiles = TileRows { ty0, rows: rows.min(th - ty0), tw, block };
                let nt = tiles.rows * tw;
                winograd_input(xn, s, &tiles, v);
                // M_e [O, nt] = U_e [O, C] V_e [C, nt]: the 16 GEMMs split across threads, one thread each.
                m.par_chunks_mut(o * block).zip(v.par_chunks(c * block)).enumerate().for_each(|(e, (me, ve))| {
                    let (ue, ve_view) = (&u[e * o * c..(e + 1) * o * c], View { rs: block as isize, cs: 1 });
                    match precision {
                        Precision::F32 => gemm_into(
                            o,
                            nt,
                            c,
                            ue,
                            View::row_major(c),
                            ve,
                            ve_view,
                            &mut me[..o * nt],
                            false,
                            Parallelism::None,
                        ),
                        Precision::Bf16 => {
                            let ve = bf16::PackedB::new(c, nt, ve, ve_view);
                            let me = &mut me[..o * nt];
                            bf16::gemm(o, nt, c, ue, View::row_major(c), &ve, me, nt, bf16::Start::Zero)
                        }
                    }
                });
                winograd_output(m, bias, s, &tiles, yn);
            }
        }
    }
    WINOGRAD_SCRATCH.set(scratch);
}

/// `winograd`'s U [16, O, C]: G g G^T of every 3x3 filter g of w [O, C, 3, 3], with G = [[1, 0, 0],
/// [1/2, 1/2, 1/2], [1/2, -1/2, 1/2], [0, 0, 1]]. The CPU executor computes it once, at load.
pub fn winograd_filters(w: &[f32], s: &ConvShape) -> Vec<f32> {
    let (c, o) = (s.c, s.o);
    let gg = |a: f32, b: f32, cc: f32| [a, 0.5 * (a + b + cc), 0.5 * (a - b + cc), cc];
    let filters: Vec<[f32; 16]> = (0..o * c)
        .into_par_iter()
        .map(|oc| {
            let g = &w[oc * 9..oc * 9 + 9];
            let cols: [[f32; 4]; 3] = std::array::from_fn(|j| gg(g[j], g[3 + j], g[6 + j])); // G g, by column
            let mut t = [0.0f32; 16];
            for i in 0..4 {
                t[i * 4..i * 4 + 4].copy_from_slice(&gg(cols[0][i], cols[1][i], cols[2][i]));
            }
            t
        })
        .collect();
    let mut u = vec![0.0f32; 16 * o * c];
    for (oc, t) in filters.iter().enumerate() {
        for (e, &v) in t.iter().enumerate() {
            u[e * o * c + oc] = v;
        }
    }
    u
}

/// Tiles per block of `winograd` (at least one row of them).
const WINOGRAD_BLOCK: usize = 512;

thread_local! {
    /// `winograd`'s V and M blocks, kept by each calling thread.
    static WINOGRAD_SCRATCH: std::cell::Cell<Vec<f32>> = const { std::cell::Cell::new(Vec::new()) };
}

/// One block of `winograd`: the tile rows ty0..ty0 + rows, each of tw tiles; tile (ty, tx) is element
/// (ty - ty0) * tw + tx of V's and M's rows, which are `block` long.
struct TileRows {
    ty0: usize,
    rows: usize,
    tw: usize,
    block: usize,
}

/// V [16, C, block] for a block of tile rows: B^T d B of each 4x4 input tile d (zero in the padding), B^T =
/// [[1, 0, -1, 0], [0, 1, 1, 0], [0, -1, 1, 0], [0, 1, 0, -1]]. Channels in parallel, each writing only its rows
/// of the 16. Along a row of tiles, tile tx covers input columns 2 tx .. 2 tx + 3, so with each input row split
/// into its even and odd columns (E, O) the tile's columns are E[tx], O[tx], E[tx + 1], O[tx + 1] and every step is
/// a loop over tx on contiguous slices.
fn winograd_input(xn: &[f32], s: &ConvShape, tiles: &TileRows, v: &mut [f32]) {
    let (c, tw) = (s.c, tiles.tw);
    let vv = SharedOut(v.as_mut_ptr());
    (0..c).into_par_iter().for_each_init(
        || vec![0.0f32; 8 * (tw + 1)],
        |split, ch| {
            let vv = vv;
            let src = &xn[ch * s.h * s.w..(ch + 1) * s.h * s.w];
            for r in 0..tiles.rows {
                let y0 = 2 * (tiles.ty0 + r) as isize - s.padding[0] as isize;
                // split[(2 k + parity) * (tw + 1) + m]: input row y0 + k at column 2 m + parity - padding.
                for k in 0..4 {
                    let y = y0 + k as isize;
                    let row = (0..s.h as isize).contains(&y).then(|| &src[y as usize * s.w..(y as usize + 1) * s.w]);
                    for parity in 0..2 {
                        let dst = &mut split[(2 * k + parity) * (tw + 1)..(2 * k + parity + 1) * (tw + 1)];
                        split_columns(row, parity as isize - s.padding[1] as isize, dst);
                    }
                }
                let t = r * tw;
                for i in 0..4 {
                    // SAFETY: e = 4 i + j < 16, ch < c, t + tw <= block: inside v; channel ch's rows are this
                    // task's alone, and no other slice of v lives while the tasks run.
                    let rows: [&mut [f32]; 4] = std::array::from_fn(|j| unsafe {
                        std::slice::from_raw_parts_mut(vv.0.add(((4 * i + j) * c + ch) * tiles.block + t), tw)
                    });
                    winograd_input_row(split, tw, i, rows);
                }
            }
        },
    );
}

/// dst[m] = row[2 m + offset], zero outside the row (or everywhere without one).
fn split_columns(row: Option<&[f32]>, offset: isize, dst: &mut [f32]) {
    let Some(row) = row else { return dst.fill(0.0) };
    for (m, d) in dst.iter_mut().enumerate() {
        let x = 2 * m as isize + offset;
        *d = if (0..row.len() as isize).contains(&x) { row[x as usize] } else { 0.0 };
    }
}

multiversion! {
/// Row i of B^T d B for every tile of a row: the vertical transform's row i of the even and odd columns (from
/// `winograd_input`'s split rows), then the horizontal one into the four outputs j.
fn winograd_input_row(split: &[f32], tw: usize, i: usize, out: [&mut [f32]; 4]) {
    let part = |k: usize, parity: usize| &split[(2 * k + parity) * (tw + 1)..(2 * k + parity + 1) * (tw + 1)];
    // B^T's row i over the four input rows: d0 - d2, d1 + d2, d2 - d1, d1 - d3.
    let (a, b, sign) = match i {
        0 => (0, 2, -1.0),
        1 => (1, 2, 1.0),
        2 => (2, 1, -1.0),
        _ => (1, 3, -1.0),
    };
    let (ea, eb, oa, ob) = (part(a, 0), part(b, 0), part(a, 1), part(b, 1));
    let [o0, o1, o2, o3] = out;
    for tx in 0..tw {
        let (e0, e1) = (ea[tx] + sign * eb[tx], ea[tx + 1] + sign * eb[tx + 1]);
        let (d0, d1) = (oa[tx] + sign * ob[tx], oa[tx + 1] + sign * ob[tx + 1]);
        // Columns E[tx], O[tx], E[tx + 1], O[tx + 1] through B^T's rows.
        o0[tx] = e0 - e1;
        o1[tx] = d0 + e1;
        o2[tx] = e1 - d0;
        o3[tx] = d0 - d1;
    }
}
}

/// Y = A^T M A + bias for a block of tile rows of M [16, O, block] (rows of nt), A^T = [[1, 1, 1, 0],
/// [0, 1, -1, -1]], into yn [O, ho, wo]; output channels in parallel, each along rows of tiles as in
/// `winograd_input`.
fn winograd_output(m: &[f32], bias: Option<&[f32]>, s: &ConvShape, tiles: &TileRows, yn: &mut [f32]) {
    let (o, tw) = (s.o, tiles.tw);
    let nt = tiles.rows * tw;
    yn.par_chunks_mut(s.ho * s.wo).enumerate().for_each(|(oc, dst)| {
        let b = bias.map_or(0.0, |b| b[oc]);
        for r in 0..tiles.rows {
            let me: [&[f32]; 16] = std::array::from_fn(|e| &m[e * o * tiles.block + oc * nt + r * tw..][..tw]);
            for i in 0..2 {
                let oy = 2 * (tiles.ty0 + r) + i;
                if oy < s.ho {
                    winograd_output_row(&me, i, b, &mut dst[oy * s.wo..(oy + 1) * s.wo]);
                }
            }
        }
    });
}

multiversion! {
/// Output row i of A^T M A + bias for every tile of a row: A^T's row i over M's rows, then over its columns,
/// the two outputs of tile tx at columns 2 tx and 2 tx + 1 of `out` (the last one dropped where the width is odd).
fn winograd_output_row(me: &[&[f32]; 16], i: usize, bias: f32, out: &mut [f32]) {
    // A^T's row i over the rows a of M (element e = 4 a + j): M0 + M1 + M2, or M1 - M2 - M3.
    let col = |j: usize, tx: usize| {
        let (m0, m1, m2, m3) = (me[j][tx], me[4 + j][tx], me[8 + j][tx], me[12 + j][tx]);
        if i == 0 { m0 + m1 + m2 } else { m1 - m2 - m3 }
    };
    let pairs = out.len() / 2;
    let mut chunks = out.chunks_exact_mut(2);
    for (tx, pair) in (&mut chunks).enumerate() {
        let (q0, q1, q2, q3) = (col(0, tx), col(1, tx), col(2, tx), col(3, tx));
        pair[0] = q0 + q1 + q2 + bias;
        pair[1] = q1 - q2 - q3 + bias;
    }
    if let [last] = chunks.into_remainder() {
        *last = col(0, pairs) + col(1, pairs) + col(2, pairs) + bias;
    }
}
}

/// Pixels per task when a convolution's GEMM is split by output pixels.
const PIXEL_BLOCK: usize = 2048;

/// dst [og, plane] += w [og, kdim] src [kdim, plane], the pixels split into blocks of PIXEL_BLOCK columns across
/// threads, each block's GEMM on one thread. gemm's own threading of these shapes (few output channels over a
/// large map: TinyViT's 1x1 convolutions at 256 x 256 pixels) split them too little.
fn pixel_blocks(og: usize, plane: usize, kdim: usize, w: &[f32], src: &[f32], dst: &mut [f32]) {
    assert!(w.len() >= og * kdim && src.len() >= kdim * plane && dst.len() >= og * plane);
    let out = SharedOut(dst.as_mut_ptr());
    (0..plane.div_ceil(PIXEL_BLOCK)).into_par_iter().for_each(|b| {
        let out = out;
        let (j0, cols) = (b * PIXEL_BLOCK, PIXEL_BLOCK.min(plane - b * PIXEL_BLOCK));
        // SAFETY: block b reads columns [j0, j0 + cols) of src and writes the same columns of dst, which no other
        // block touches; every row of both lies inside its slice (asserted above).
        unsafe {
            gemm_ptr(
                og,
                cols,
                kdim,
                w.as_ptr(),
                View::row_major(kdim),
                src.as_ptr().add(j0),
                View { rs: plane as isize, cs: 1 },
                out.0.add(j0),
                plane,
                true,
                Parallelism::None,
            )
        }
    });
}

/// Output columns [lo, hi) whose input column ox * stride + k - pad falls inside [0, w).
fn valid_span(out_len: usize, stride: usize, k: usize, pad: usize, w: usize) -> (usize, usize) {
    let lo = pad.saturating_sub(k).div_ceil(stride).min(out_len);
    // ox * stride + k - pad < w  <=>  ox * stride < w + pad - k
    let hi = if w + pad <= k { 0 } else { (w + pad - k).div_ceil(stride).min(out_len) };
    (lo, hi.max(lo))
}

/// col [cg * kh * kw, ho * wo], zero where the window falls in the padding. Rows are filled span by span, so the
/// inner loop is a plain (vectorisable) copy when the stride is 1.
fn im2col(x: &[f32], cg: usize, s: &ConvShape, col: &mut [f32]) {
    let plane = s.ho * s.wo;
    col.par_chunks_mut(plane).enumerate().for_each(|(row, dst)| {
        let (c, ky, kx) = (row / (s.kh * s.kw), (row / s.kw) % s.kh, row % s.kw);
        debug_assert!(c < cg);
        let src = &x[c * s.h * s.w..(c + 1) * s.h * s.w];
        let (lo, hi) = valid_span(s.wo, s.stride[1], kx, s.padding[1], s.w);
        for oy in 0..s.ho {
            let iy = (oy * s.stride[0] + ky) as isize - s.padding[0] as isize;
            let line = &mut dst[oy * s.wo..(oy + 1) * s.wo];
            if iy < 0 || iy >= s.h as isize || lo == hi {
                line.fill(0.0);
                continue;
            }
            let srow = &src[iy as usize * s.w..(iy as usize + 1) * s.w];
            line[..lo].fill(0.0);
            line[hi..].fill(0.0);
            let ix0 = lo * s.stride[1] + kx - s.padding[1];
            if s.stride[1] == 1 {
                line[lo..hi].copy_from_slice(&srow[ix0..ix0 + (hi - lo)]);
            } else {
                for (j, d) in line[lo..hi].iter_mut().enumerate() {
                    *d = srow[ix0 + j * s.stride[1]];
                }
            }
        }
    });
}

/// Planes copied into a zero-bordered buffer, so that every tap is a plain multiply-add with no bounds logic; each
/// output row is computed a block of columns at a time in accumulators that stay in registers over all the taps
/// (the ConvNeXt's 7x7 planes are 14 to 112 wide: a pass over the row per tap cost more in loads and stores than in
/// arithmetic). The buffer is wide enough for the last block to read past the row; those lanes are dropped. Each
/// worker thread keeps one buffer for all its planes (only their interior is written, so the border stays zero):
/// allocating it per plane faulted in fresh pages every time.
fn depthwise(tier: Tier, x: &[f32], w: &[f32], bias: Option<&[f32]>, s: &ConvShape, out: &mut [f32]) {
    let plane = s.ho * s.wo;
    // Planes per task: about 16K outputs, so that a 16 x 16 plane does not cost a task of its own.
    let per_task = (1usize << 14).div_ceil(plane);
    let ph = s.h + 2 * s.padding[0];
    let pw = (s.w + 2 * s.padding[1]).max((s.wo - 1 + DW_BLOCK_MAX) * s.stride[1] + s.kw);
    let buffer = || vec![0.0f32; ph * pw];
    out.par_chunks_mut(plane * per_task).enumerate().for_each_init(buffer, |padded, (t, planes)| {
        for (j, dst) in planes.chunks_exact_mut(plane).enumerate() {
            let i = t * per_task + j;
            let (src, k) = (&x[i * s.h * s.w..(i + 1) * s.h * s.w], &w[(i % s.c) * s.kh * s.kw..][..s.kh * s.kw]);
            for (y, row) in src.chunks_exact(s.w).enumerate() {
                padded[(y + s.padding[0]) * pw + s.padding[1]..][..s.w].copy_from_slice(row);
            }
            let plane = DepthwisePlane { padded, pw, k, bias: bias.map_or(0.0, |b| b[i % s.c]), s, dst };
            simd::dispatch(tier, plane)
        }
    });
}

/// Output columns of one block at most: 8 registers of the widest tier (AVX-512's 16 lanes).
const DW_BLOCK_MAX: usize = 128;

/// One plane of a depthwise convolution from its zero-bordered copy `padded` (rows `pw` wide), plus `bias`, into
/// `dst` (written, not accumulated: at 256 x 256 x 256 the map is twice this CPU's L3, and a pass to fill the
/// output first cost as much as the arithmetic):
/// each output row a block of up to 8 registers of columns at a time, their sums in registers over every tap.
/// Eight independent sums keep the multiply-adds from waiting on one another (with one 16-column block, 2 AVX2
/// registers, every tap waited on the previous one's result: 8.6 GFLOP/s for a 3x3 over 256 planes of 256 x 256 on
/// 2 EPYC cores). Written over `pulp::Simd` for every tier.
struct DepthwisePlane<'a> {
    padded: &'a [f32],
    pw: usize,
    k: &'a [f32],
    bias: f32,
    s: &'a ConvShape,
    dst: &'a mut [f32],
}

impl WithSimd for DepthwisePlane<'_> {
    type Output = ();
    #[inline(always)]
    fn with_simd<S: Simd>(self, simd: S) {
        // Up to 8 registers of columns, fewer where the row is narrower; where a row takes four or fewer (a 16-wide
        // ConvNeXt plane on AVX2, a 56-wide one on AVX-512), several output rows at a time, so that eight or more
        // sums run side by side; at stride 1 across, with two to four registers, each input row loaded once for all
        // the output rows it reaches (`depthwise_shared_rows`; with one register that was slower than
        // `depthwise_row_groups`, 0.6-0.8 of its rate on AVX-512).
        // The stride is a type parameter so that the stride-1 loops hold no branch: with one inside, LLVM kept the
        // sums on the stack, a store and a reload of each at every kernel row.
        match (self.s.wo.div_ceil(S::F32_LANES), self.s.stride[1] == 1) {
            (1, true) => depthwise_row_groups::<S, 1, 8, false>(simd, self),
            (1, false) => depthwise_row_groups::<S, 1, 8, true>(simd, self),
            (2, true) => depthwise_shared_rows::<S, 2, 4>(simd, self),
            (2, false) => depthwise_row_groups::<S, 2, 4, true>(simd, self),
            // Four rows of sums take 16 registers: AVX-512 has 32, AVX2 16.
            (3 | 4, true) if S::F32_LANES >= 16 => depthwise_shared_rows::<S, 4, 4>(simd, self),
            (3 | 4, true) => depthwise_shared_rows::<S, 4, 2>(simd, self),
            (3 | 4, false) => depthwise_row_groups::<S, 4, 2, true>(simd, self),
            (_, true) => depthwise_rows::<S, 8, false>(simd, self),
            (_, false) => depthwise_rows::<S, 8, true>(simd, self),
        }
    }
}

#[inline(always)]
fn depthwise_rows<S: Simd, const R: usize, const STRIDED: bool>(simd: S, p: DepthwisePlane) {
    let (s, lanes) = (p.s, S::F32_LANES);
    let block = R * lanes;
    assert!(block <= DW_BLOCK_MAX && p.padded.len() >= (s.kh + (s.ho - 1) * s.stride[0]) * p.pw);
    // The copy is wide enough for a whole block past the row's end (see `depthwise`).
    assert!((s.wo - 1 + DW_BLOCK_MAX) * s.stride[1] + s.kw <= p.pw);
    let mut gathered = [0.0f32; DW_BLOCK_MAX];
    for (oy, line) in p.dst.chunks_exact_mut(s.wo).enumerate() {
        for c0 in (0..s.wo).step_by(block) {
            let mut acc = [simd.splat_f32s(p.bias); R];
            for ky in 0..s.kh {
                let prow = &p.padded[(oy * s.stride[0] + ky) * p.pw..][..p.pw];
                for kx in 0..s.kw {
                    let w = simd.splat_f32s(p.k[ky * s.kw + kx]);
                    if !STRIDED {
                        for (r, a) in acc.iter_mut().enumerate() {
                            // SAFETY: c0 + kx + block <= pw (asserted above): the lanes lie inside `prow`.
                            let x = unsafe { simd::load::<S>(prow.as_ptr().add(c0 + kx + r * lanes)) };
                            *a = simd.mul_add_e_f32s(w, x, *a);
                        }
                    } else {
                        for (l, v) in gathered[..block].iter_mut().enumerate() {
                            *v = prow[(c0 + l) * s.stride[1] + kx];
                        }
                        for (r, a) in acc.iter_mut().enumerate() {
                            let x = simd.partial_load_f32s(&gathered[r * lanes..(r + 1) * lanes]);
                            *a = simd.mul_add_e_f32s(w, x, *a);
                        }
                    }
                }
            }
            store_block(simd, &acc, &mut line[c0..]);
        }
    }
}

/// Planes whose rows take at most four registers: `ROWS` output rows at a time, each one block of `R` registers
/// (the whole row). The last group is computed whole, its rows past the plane's end repeating the last row, and only
/// the real rows are stored.
#[inline(always)]
fn depthwise_row_groups<S: Simd, const R: usize, const ROWS: usize, const STRIDED: bool>(simd: S, p: DepthwisePlane) {
    let (s, lanes) = (p.s, S::F32_LANES);
    assert!(s.wo <= R * lanes && p.padded.len() >= (s.kh + (s.ho - 1) * s.stride[0]) * p.pw);
    // The copy is wide enough for a whole block past the row's end (see `depthwise`).
    assert!((s.wo - 1 + DW_BLOCK_MAX) * s.stride[1] + s.kw <= p.pw);
    let mut gathered = [0.0f32; DW_BLOCK_MAX];
    for oy0 in (0..s.ho).step_by(ROWS) {
        let mut acc = [[simd.splat_f32s(p.bias); R]; ROWS];
        for ky in 0..s.kh {
            let rows: [&[f32]; ROWS] = std::array::from_fn(|j| {
                let oy = (oy0 + j).min(s.ho - 1);
                &p.padded[(oy * s.stride[0] + ky) * p.pw..][..p.pw]
            });
            for kx in 0..s.kw {
                let w = simd.splat_f32s(p.k[ky * s.kw + kx]);
                for (row, acc) in rows.iter().zip(&mut acc) {
                    let x: [S::f32s; R] = if !STRIDED {
                        // SAFETY: kx + R * lanes <= pw (asserted above): the lanes lie inside `row`.
                        std::array::from_fn(|r| unsafe { simd::load::<S>(row.as_ptr().add(kx + r * lanes)) })
                    } else {
                        for (l, v) in gathered[..R * lanes].iter_mut().enumerate() {
                            *v = row[l * s.stride[1] + kx];
                        }
                        std::array::from_fn(|r| simd.partial_load_f32s(&gathered[r * lanes..(r + 1) * lanes]))
                    };
                    for (a, x) in acc.iter_mut().zip(x) {
                        *a = simd.mul_add_e_f32s(w, x, *a);
                    }
                }
            }
        }
        for (j, acc) in acc.iter().enumerate().take(s.ho - oy0) {
            store_block(simd, acc, &mut p.dst[(oy0 + j) * s.wo..(oy0 + j + 1) * s.wo]);
        }
    }
}

/// Stride-1 planes (across) whose rows take at most four registers: `ROWS` output rows at a time, each row of the
/// input loaded once per tap column and applied to every output row it reaches, so that one load feeds up to ROWS
/// multiply-adds per register (with a load per multiply-add, a 56-wide ConvNeXt plane ran at 0.75 of PyTorch's
/// rate on AVX-512).
#[inline(always)]
fn depthwise_shared_rows<S: Simd, const R: usize, const ROWS: usize>(simd: S, p: DepthwisePlane) {
    let (s, lanes, sy) = (p.s, S::F32_LANES, p.s.stride[0]);
    assert!(s.wo <= R * lanes && s.stride[1] == 1 && p.padded.len() >= (s.kh + (s.ho - 1) * sy) * p.pw);
    // The copy is wide enough for a whole block past the row's end (see `depthwise`).
    assert!(s.wo - 1 + DW_BLOCK_MAX + s.kw <= p.pw);
    for oy0 in (0..s.ho).step_by(ROWS) {
        let real = ROWS.min(s.ho - oy0);
        let mut acc = [[simd.splat_f32s(p.bias); R]; ROWS];
        for y in oy0 * sy..(oy0 + real - 1) * sy + s.kh {
            let row = &p.padded[y * p.pw..][..p.pw];
            for kx in 0..s.kw {
                // SAFETY: kx + R * lanes <= pw (asserted above): the lanes lie inside `row`.
                let x: [S::f32s; R] =
                    std::array::from_fn(|r| unsafe { simd::load::<S>(row.as_ptr().add(kx + r * lanes)) });
                for (j, acc) in acc.iter_mut().enumerate().take(real) {
                    // Output row oy0 + j takes this input row at kernel row ky, if it reaches it at all.
                    let ky = y.wrapping_sub((oy0 + j) * sy);
                    if ky < s.kh {
                        let w = simd.splat_f32s(p.k[ky * s.kw + kx]);
                        for (a, x) in acc.iter_mut().zip(x) {
                            *a = simd.mul_add_e_f32s(w, x, *a);
                        }
                    }
                }
            }
        }
        for (j, acc) in acc.iter().enumerate().take(real) {
            store_block(simd, acc, &mut p.dst[(oy0 + j) * s.wo..(oy0 + j + 1) * s.wo]);
        }
    }
}

/// A block of registers into the start of `out`, register r at lanes * r, those past its end dropped and the last
/// one cut to fit.
#[inline(always)]
fn store_block<S: Simd>(simd: S, acc: &[S::f32s], out: &mut [f32]) {
    for (a, out) in acc.iter().zip(out.chunks_mut(S::F32_LANES)) {
        if out.len() == S::F32_LANES {
            // SAFETY: `out` holds exactly one register's lanes.
            unsafe { (out.as_mut_ptr() as *mut S::f32s).write_unaligned(*a) };
        } else {
            simd.partial_store_f32s(out, *a);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::{depthwise, ConvShape, Tier};
    use crate::tensor::{Rng, Tensor};

    #[test]
    fn winograd_equals_im2col_and_gemm() {
        let mut rng = Rng::new(5);
        // Odd output sizes (half tiles at the edges), padding 1 and 0, a batch of two, bias and none, 25 rows of 24
        // tiles (a block of 21 rows, then a ragged one) after smaller convolutions have sized the scratch, and rows
        // of 515 tiles (one row a block, wider than WINOGRAD_BLOCK).
        for (xs, o, pad, bias) in [
            ([2, 64, 17, 23], 65, 1, true),
            ([1, 70, 20, 19], 64, 0, false),
            ([2, 64, 50, 47], 66, 1, true),
            ([1, 16, 5, 1030], 17, 1, true),
        ] {
            let ws = [o, xs[1], 3, 3];
            let s = super::ConvShape::new(&xs, &ws, [1, 1], [pad, pad], 1);
            assert!(super::winograd_fits(&s));
            let x = Tensor::randn(xs, 1.0, &mut rng);
            let w = Tensor::randn(ws, 0.1, &mut rng);
            let b = Tensor::randn([o], 1.0, &mut rng);
            let bias = bias.then_some(b.data.as_slice());
            let mut want = vec![f32::NAN; xs[0] * o * s.ho * s.wo];
            let mut got = want.clone();
            super::im2col_gemm(super::Precision::F32, &x.data, &w.data, bias, &s, &mut want);
            super::winograd(&x.data, &super::winograd_filters(&w.data, &s), bias, &s, &mut got);
            let e = crate::tensor::nmse(&got, &want);
            assert!(e < 1e-12, "x {xs:?} pad {pad}: nmse {e:.2e}");
        }
    }

    #[test]
    fn the_depthwise_kernel_is_right_on_every_tier() {
        let mut rng = Rng::new(4);
        // (channels, h, w, kernel, [stride down, across], padding): widths below, at and past a block, strides 1 and
        // 2, and rows of one to four registers of every tier in groups of rows with a partial last group, the
        // shared-row loops also under a vertical stride.
        for (c, h, w, k, [sy, sx], pad) in [
            (3, 9, 7, 3, [1, 1], 1),
            (2, 13, 150, 7, [1, 1], 3),
            (4, 11, 37, 3, [2, 2], 1),
            (1, 5, 300, 5, [2, 2], 2),
            (3, 12, 20, 3, [2, 2], 1),
            (2, 9, 16, 7, [1, 1], 3),
            (2, 10, 56, 7, [1, 1], 3),
            (3, 7, 28, 3, [1, 1], 1),
            (2, 6, 45, 5, [1, 1], 2),
            (2, 11, 40, 3, [2, 1], 1),
        ] {
            let x = Tensor::randn([1, c, h, w], 1.0, &mut rng).data;
            let wt = Tensor::randn([c, 1, k, k], 1.0, &mut rng).data;
            let b = Tensor::randn([c], 1.0, &mut rng).data;
            let s = ConvShape::new(&[1, c, h, w], &[c, 1, k, k], [sy, sx], [pad, pad], c);
            for tier in Tier::available() {
                let mut out = vec![f32::NAN; c * s.ho * s.wo];
                depthwise(tier, &x, &wt, Some(&b), &s, &mut out);
                for ch in 0..c {
                    for oy in 0..s.ho {
                        for ox in 0..s.wo {
                            let mut want = b[ch] as f64;
                            for ky in 0..k {
                                for kx in 0..k {
                                    let (iy, ix) = (
                                        (oy * sy + ky) as isize - pad as isize,
                                        (ox * sx + kx) as isize - pad as isize,
                                    );
                                    if iy >= 0 && ix >= 0 && (iy as usize) < h && (ix as usize) < w {
                                        let xv = x[(ch * h + iy as usize) * w + ix as usize] as f64;
                                        want += xv * wt[(ch * k + ky) * k + kx] as f64;
                                    }
                                }
                            }
                            let got = out[(ch * s.ho + oy) * s.wo + ox] as f64;
                            assert!(
                                (got - want).abs() <= 1e-4 * (1.0 + want.abs()),
                                "{tier} {c}x{h}x{w} k{k}/{sy}x{sx}: {got} vs {want}"
                            );
                        }
                    }
                }
            }
        }
    }
}
