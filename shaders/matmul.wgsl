// Register-blocked tiled matmul: C[b] = A[b] . op(B[b]) (+ bias) then an optional activation.
//
// A workgroup computes a 64 x 64 tile of C (8 x 8 threads) or a 128 x 128 one (16 x 16 threads); each thread
// keeps an 8 x 8 block of accumulators in registers. K advances in steps of 16 through two workgroup tiles stored
// k-major as vec4s, so the inner product reads two vec4s of A and two of B per k. `matmul_vec4` loads the tiles
// with vec4 reads and needs K % 4 == 0 (and N % 4 == 0 when B is not transposed); `matmul_scalar` takes any shape.
// Dispatch: (ceil(N / 64), ceil(M / 64), batch).

// Linear layers are trans_b = 1 with B the [N, K] weight and bias per column, and the residual the backends fold
// into them added last; 1x1 convolutions are A = the [O, C] weight shared by the batch (a_batch_stride 0), B = the
// [C, H*W] map, and bias per row.

const TILE: u32 = 64u;
const TILE_K: u32 = 16u;

struct MatmulParams {
    m: u32,
    n: u32,
    k: u32,
    batch: u32,
    a_batch_stride: u32,  // elements between batches of A (0 = shared)
    b_batch_stride: u32,  // elements between batches of B (0 = shared)
    trans_b: u32,         // 1: B is [N, K]; 0: B is [K, N]
    bias_mode: u32,       // 0 none, 1 one per column (n), 2 one per row (m)
    act: u32,             // activation code (common.wgsl)
    residual: u32,        // 1: add r after the activation (a residual add folded into a linear)
    row_groups: u32,      // matmul_subgroup only: the workgroup's groups of rows (matmul_subgroup.wgsl)
    _pad2: u32,
}
@group(0) @binding(0) var<uniform> p: MatmulParams;
@group(0) @binding(1) var<storage, read_write> a: array<S>;        // [batch, M, K]
@group(0) @binding(2) var<storage, read_write> b: array<S>;        // [batch, K, N] or [batch, N, K]
@group(0) @binding(1) var<storage, read_write> a4: array<vec4<S>>; // same, read four at a time
@group(0) @binding(2) var<storage, read_write> b4: array<vec4<S>>;
@group(0) @binding(3) var<storage, read_write> bias: array<S>;     // [N] or [M] (a dummy when bias_mode 0)
@group(0) @binding(4) var<storage, read_write> c: array<S>;        // [batch, M, N]
@group(0) @binding(5) var<storage, read_write> res: array<S>;      // [batch, M, N] (a dummy unless residual)
@group(0) @binding(3) var<storage, read_write> bias4: array<vec4<S>>; // bias, c and res four at a time
@group(0) @binding(4) var<storage, read_write> c4: array<vec4<S>>;
@group(0) @binding(5) var<storage, read_write> res4: array<vec4<S>>;

// k-major, as vec4s along the tile so that the product reads one per operand: A[m0 + r, k0 + kk] at
// [kk * 16 + r / 4][r % 4], B'[k0 + kk, n0 + c] at [kk * 16 + c / 4][c % 4].
const TILE_Q: u32 = 16u; // vec4s across a 64 tile
var<workgroup> tile_a: array<vec4<f32>, 256>; // [TILE_K][TILE_Q]
var<workgroup> tile_b: array<vec4<f32>, 256>; // [TILE_K][TILE_Q]

// Element (kk, r) of a tile: the k-major scatter of a run along k.
fn put_a(kk: u32, r: u32, x: f32) {
    tile_a[kk * TILE_Q + r / 4u][r % 4u] = x;
}

fn put_b(kk: u32, c: u32, x: f32) {
    tile_b[kk * TILE_Q + c / 4u][c % 4u] = x;
}
// One k step of the 8 x 8 block: rows a0 (four) and a1 (four, half a tile on) by columns b0 and b1.
fn fma_block(a0: vec4<f32>, a1: vec4<f32>, b0: vec4<f32>, b1: vec4<f32>) {
    lo0 += a0.x * b0;
    hi0 += a0.x * b1;
    lo1 += a0.y * b0;
    hi1 += a0.y * b1;
    lo2 += a0.z * b0;
    hi2 += a0.z * b1;
    lo3 += a0.w * b0;
    hi3 += a0.w * b1;
    lo4 += a1.x * b0;
    hi4 += a1.x * b1;
    lo5 += a1.y * b0;
    hi5 += a1.y * b1;
    lo6 += a1.z * b0;
    hi6 += a1.z * b1;
    lo7 += a1.w * b0;
    hi7 += a1.w * b1;
}

// The tile row of row i (0..7) of thread row ty's block: two runs of four, `span` (half the tile) apart.
fn block_row(m0: u32, i: u32, ty: u32, span: u32) -> u32 {
    return m0 + (i / 4u) * span + ty * 4u + i % 4u;
}

// Its first four columns from n0 (half 0) or the four `span` on (half 1), for thread column tx.
fn block_col(n0: u32, half: u32, tx: u32, span: u32) -> u32 {
    return n0 + half * span + tx * 4u;
}

// Thread (tx, ty) of 8 x 8 multiplies the tiles into its block: per k, two vec4s of A and two of B from
// workgroup memory feed 64 FMAs.
fn multiply_tiles(tx: u32, ty: u32) {
    for (var kk = 0u; kk < TILE_K; kk++) {
        let at = kk * TILE_Q;
        fma_block(tile_a[at + ty], tile_a[at + 8u + ty], tile_b[at + tx], tile_b[at + 8u + tx]);
    }
}

// Four accumulated values of C's row `row` from column col0 on, through the epilogue (bias, activation, the folded
// residual), the columns past N skipped: the store of both tile sizes.
fn store_run(batch: u32, row: u32, col0: u32, v4: vec4<f32>) {
    for (var j = 0u; j < 4u; j++) {
        let col = col0 + j;
        if (col >= p.n) { continue; }
        var v = v4[j];
        if (p.bias_mode == 1u) { v += f32(bias[col]); }
        if (p.bias_mode == 2u) { v += f32(bias[row]); }
        if (p.act != 0u) { v = activate(v, p.act, 1.0); }
        let at = (batch * p.m + row) * p.n + col;
        if (p.residual == 1u) { v += f32(res[at]); }
        c[at] = S(v);
    }
}

fn store_tile(batch: u32, m0: u32, n0: u32, tx: u32, ty: u32) {
    for (var i = 0u; i < 8u; i++) {
        let row = block_row(m0, i, ty, TILE / 2u);
        if (row >= p.m) { continue; }
        for (var half = 0u; half < 2u; half++) {
            store_run(batch, row, block_col(n0, half, tx, TILE / 2u), block_acc(i, half));
        }
    }
}

@compute @workgroup_size(8, 8)
fn matmul_scalar(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid3: vec3<u32>,
                 @builtin(local_invocation_index) lid: u32) {
    let m0 = wid.y * TILE;
    let n0 = wid.x * TILE;
    let a_base = wid.z * p.a_batch_stride;
    let b_base = wid.z * p.b_batch_stride;
    clear_block();
    for (var k0 = 0u; k0 < p.k; k0 += TILE_K) {
        // Each tile is 1024 values: 16 a thread, A (and a transposed B) along k, B along n.
        for (var e = lid; e < 1024u; e += 64u) {
            let r = e / TILE_K;
            let kk = e % TILE_K;
            let k = k0 + kk;
            put_a(kk, r, select(0.0, f32(a[a_base + (m0 + r) * p.k + k]), m0 + r < p.m && k < p.k));
            if (p.trans_b == 1u) {
                put_b(kk, r, select(0.0, f32(b[b_base + (n0 + r) * p.k + k]), n0 + r < p.n && k < p.k));
            } else {
                let kb = k0 + e / TILE;
                let col = n0 + e % TILE;
                put_b(e / TILE, e % TILE, select(0.0, f32(b[b_base + kb * p.n + col]), col < p.n && kb < p.k));
            }
        }
        workgroupBarrier();
        multiply_tiles(lid3.x, lid3.y);
        workgroupBarrier();
    }
    store_tile(wid.z, m0, n0, lid3.x, lid3.y);
}

// Each thread loads four vec4 runs of each operand a step: A (and a transposed B) along k, B along n.
@compute @workgroup_size(8, 8)
fn matmul_vec4(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid3: vec3<u32>,
               @builtin(local_invocation_index) lid: u32) {
    let m0 = wid.y * TILE;
    let n0 = wid.x * TILE;
    let a_base = wid.z * p.a_batch_stride;
    let b_base = wid.z * p.b_batch_stride;
    clear_block();
    let zero = vec4<f32>(0.0);
    for (var k0 = 0u; k0 < p.k; k0 += TILE_K) {
        for (var e = lid; e < 256u; e += 64u) {
            let r = e / 4u;
            let kr = (e % 4u) * 4u;
            let k = k0 + kr; // K % 4 == 0, so k < K means all four are in range
            var va = zero;
            if (m0 + r < p.m && k < p.k) { va = vec4<f32>(a4[(a_base + (m0 + r) * p.k + k) / 4u]); }
            for (var j = 0u; j < 4u; j++) { put_a(kr + j, r, va[j]); }
            if (p.trans_b == 1u) {
                var vb = zero;
                if (n0 + r < p.n && k < p.k) { vb = vec4<f32>(b4[(b_base + (n0 + r) * p.k + k) / 4u]); }
                for (var j = 0u; j < 4u; j++) { put_b(kr + j, r, vb[j]); }
            } else {
                let kb = k0 + e / 16u;
                let col = n0 + (e % 16u) * 4u; // N % 4 == 0 here
                var vb = zero;
                if (col < p.n && kb < p.k) { vb = vec4<f32>(b4[(b_base + kb * p.n + col) / 4u]); }
                tile_b[e] = vb;
            }
        }
        workgroupBarrier();
        multiply_tiles(lid3.x, lid3.y);
        workgroupBarrier();
    }
    store_tile(wid.z, m0, n0, lid3.x, lid3.y);
}

// 128 x 128 tiles, for the products big enough to fill a GPU with them, on 16 x 16 threads of the same 8 x 8
// blocks (rows ty*4..+3 and 64+ty*4..+3), so the threads of a row read consecutive vec4s of workgroup memory.
// The next K step's tiles are loaded into registers while this one's are multiplied (one barrier pair a
// step, 16 KiB of workgroup memory, WebGPU's default limit). Vec4 loads only: K % 4 == 0, and N % 4 == 0 when B is
// not transposed. Dispatch: (ceil(N / 128), ceil(M / 128), batch).

const TILE_L: u32 = 128u;
const TILE_LQ: u32 = 32u; // vec4s across a 128 tile

var<workgroup> tile_al: array<vec4<f32>, 512>; // [TILE_K][32]: A[m0 + 4q + i, k0 + kk] at [kk * 32 + q][i]
var<workgroup> tile_bl: array<vec4<f32>, 512>; // [TILE_K][32]: B'[k0 + kk, n0 + 4q + j] at [kk * 32 + q][j]
// The next step's A and B tiles, two vec4s of each a thread.
var<private> next_a0: vec4<f32>;
var<private> next_a1: vec4<f32>;
var<private> next_b0: vec4<f32>;
var<private> next_b1: vec4<f32>;

// Thread lid's share of the tiles at k0, from the storage buffers into the next_* registers: rows lid / 4 and
// 64 + lid / 4 of A (and of B when transposed) at k0 + (lid % 4) * 4; else rows lid / 32 and 8 + lid / 32 of B at
// columns (lid % 32) * 4.
fn load_large(lid: u32, m0: u32, n0: u32, k0: u32, a_base: u32, b_base: u32) {
    let zero = vec4<f32>(0.0);
    let r = lid / 4u;
    let k = k0 + (lid % 4u) * 4u; // K % 4 == 0, so k < K means all four are in range
    next_a0 = zero;
    next_a1 = zero;
    if (k < p.k) {
        if (m0 + r < p.m) { next_a0 = vec4<f32>(a4[(a_base + (m0 + r) * p.k + k) / 4u]); }
        if (m0 + 64u + r < p.m) { next_a1 = vec4<f32>(a4[(a_base + (m0 + 64u + r) * p.k + k) / 4u]); }
    }
    next_b0 = zero;
    next_b1 = zero;
    if (p.trans_b == 1u) {
        if (k < p.k) {
            if (n0 + r < p.n) { next_b0 = vec4<f32>(b4[(b_base + (n0 + r) * p.k + k) / 4u]); }
            if (n0 + 64u + r < p.n) { next_b1 = vec4<f32>(b4[(b_base + (n0 + 64u + r) * p.k + k) / 4u]); }
        }
    } else {
        let kb = k0 + lid / 32u;
        let col = n0 + (lid % 32u) * 4u; // N % 4 == 0 here
        if (col < p.n) {
            if (kb < p.k) { next_b0 = vec4<f32>(b4[(b_base + kb * p.n + col) / 4u]); }
            if (kb + 8u < p.k) { next_b1 = vec4<f32>(b4[(b_base + (kb + 8u) * p.n + col) / 4u]); }
        }
    }
}

// The next_* registers into the workgroup tiles, k-major: a run of four along k is scattered over four k rows.
fn store_large(lid: u32, trans_b: bool) {
    let r = lid / 4u;
    let kk = (lid % 4u) * 4u;
    for (var j = 0u; j < 4u; j++) {
        tile_al[(kk + j) * TILE_LQ + r / 4u][r % 4u] = next_a0[j];
        tile_al[(kk + j) * TILE_LQ + 16u + r / 4u][r % 4u] = next_a1[j];
    }
    if (trans_b) {
        for (var j = 0u; j < 4u; j++) {
            tile_bl[(kk + j) * TILE_LQ + r / 4u][r % 4u] = next_b0[j];
            tile_bl[(kk + j) * TILE_LQ + 16u + r / 4u][r % 4u] = next_b1[j];
        }
    } else {
        tile_bl[(lid / 32u) * TILE_LQ + lid % 32u] = next_b0;
        tile_bl[(8u + lid / 32u) * TILE_LQ + lid % 32u] = next_b1;
    }
}

fn multiply_large(tx: u32, ty: u32) {
    for (var kk = 0u; kk < TILE_K; kk++) {
        let at = kk * TILE_LQ;
        fma_block(tile_al[at + ty], tile_al[at + 16u + ty], tile_bl[at + tx], tile_bl[at + 16u + tx]);
    }
}

@compute @workgroup_size(16, 16)
fn matmul_vec4_128(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid3: vec3<u32>,
                   @builtin(local_invocation_index) lid: u32) {
    let m0 = wid.y * TILE_L;
    let n0 = wid.x * TILE_L;
    let a_base = wid.z * p.a_batch_stride;
    let b_base = wid.z * p.b_batch_stride;
    clear_block();
    load_large(lid, m0, n0, 0u, a_base, b_base);
    for (var k0 = 0u; k0 < p.k; k0 += TILE_K) {
        store_large(lid, p.trans_b == 1u);
        workgroupBarrier();
        if (k0 + TILE_K < p.k) { load_large(lid, m0, n0, k0 + TILE_K, a_base, b_base); }
        multiply_large(lid3.x, lid3.y);
        workgroupBarrier();
    }
    for (var i = 0u; i < 8u; i++) {
        let row = block_row(m0, i, lid3.y, TILE_L / 2u);
        if (row >= p.m) { continue; }
        for (var half = 0u; half < 2u; half++) {
            store_run(wid.z, row, block_col(n0, half, lid3.x, TILE_L / 2u), block_acc(i, half));
        }
    }
}

// Implicit-GEMM convolution (groups = 1, NCHW): out[b] [O, OH*OW] = W [O, C*KH*KW] . im2col(x[b]) [C*KH*KW, OH*OW],
// through the same 64 x 64 tiles and 8 x 8 register blocks as the matmul above. The im2col matrix is never
// stored: each B tile is gathered from the input, k decoded into (channel, ky, kx) and the column into (oy, ox),
// zero outside the padding. Covers the patchify, the ConvNeXt stem and downsamples and the 3x3 convolutions.
// Dispatch: (ceil(OH*OW / 64), ceil(O / 64), batch).
// The same parameters as conv.wgsl's kernels (one layout for every convolution; groups = 1 here, so cg = c).
struct ConvParams {
    n: u32,          // output elements = batch * o * oh * ow
    c: u32,          // input channels
    h: u32,
    w: u32,
    o: u32,          // output channels
    oh: u32,
    ow: u32,
    kh: u32,
    kw: u32,
    stride_h: u32,
    stride_w: u32,
    pad_h: u32,
    pad_w: u32,
    cg: u32,         // input channels per group
    og: u32,         // output channels per group
    has_bias: u32,
    act: u32,        // activation code (common.wgsl) after the bias: dense convolutions only
    residual: u32,   // 1: add r last (an add folded into a dense convolution)
    row_groups: u32, // conv2d_gemm_subgroup only: the workgroup's groups of rows (matmul_subgroup.wgsl)
    _pad1: u32,
}
@group(0) @binding(0) var<uniform> cv: ConvParams;

// Four weights of A ([O, C*KH*KW]) along k from k, zero past its edges.
fn conv_weights(row: u32, k: u32, kdim: u32) -> vec4<f32> {
    var v = vec4<f32>(0.0);
    if (row >= cv.o) { return v; }
    for (var j = 0u; j < 4u; j++) {
        if (k + j < kdim) { v[j] = f32(a[row * kdim + k + j]); }
    }
    return v;
}

// Four values of the im2col matrix along its row k (one (channel, ky, kx)) from output pixel col on, zero in the
// padding and past the edges.
fn im2col_run(x_base: u32, k: u32, col: u32) -> vec4<f32> {
    var v = vec4<f32>(0.0);
    let window = cv.kh * cv.kw;
    if (k >= cv.c * window) { return v; }
    let ci = k / window;
    let ky = (k % window) / cv.kw;
    let kx = k % cv.kw;
    for (var j = 0u; j < 4u; j++) {
        let pixel = col + j;
        // Unsigned arithmetic: a position in the top or left padding wraps around and fails `< h` / `< w`.
        let iy = (pixel / cv.ow) * cv.stride_h + ky - cv.pad_h;
        let ix = (pixel % cv.ow) * cv.stride_w + kx - cv.pad_w;
        if (pixel < cv.oh * cv.ow && iy < cv.h && ix < cv.w) { v[j] = f32(b[x_base + (ci * cv.h + iy) * cv.w + ix]); }
    }
    return v;
}

// Four outputs of channel `row` from pixel col0 on through the epilogue (bias, activation, the folded residual),
// the pixels past the map skipped: the store of both convolution tiles.
fn store_conv_run(batch: u32, row: u32, col0: u32, v4: vec4<f32>) {
    let pixels = cv.oh * cv.ow;
    for (var j = 0u; j < 4u; j++) {
        let col = col0 + j;
        if (col >= pixels) { continue; }
        var v = v4[j];
        if (cv.has_bias == 1u) { v += f32(bias[row]); }
        if (cv.act != 0u) { v = activate(v, cv.act, 1.0); }
        let at = (batch * cv.o + row) * pixels + col;
        if (cv.residual == 1u) { v += f32(res[at]); }
        c[at] = S(v);
    }
}

@compute @workgroup_size(8, 8)
fn conv2d_gemm(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid3: vec3<u32>,
               @builtin(local_invocation_index) lid: u32) {
    let m0 = wid.y * TILE;
    let n0 = wid.x * TILE;
    let x_base = wid.z * cv.c * cv.h * cv.w;
    let kdim = cv.c * cv.kh * cv.kw;
    clear_block();
    for (var k0 = 0u; k0 < kdim; k0 += TILE_K) {
        // Four runs of four a thread: weights along k, im2col along the pixels.
        for (var e = lid; e < 256u; e += 64u) {
            let r = e / 4u;
            let kr = (e % 4u) * 4u;
            let wv = conv_weights(m0 + r, k0 + kr, kdim);
            for (var j = 0u; j < 4u; j++) { put_a(kr + j, r, wv[j]); }
            tile_b[e] = im2col_run(x_base, k0 + e / TILE_Q, n0 + (e % TILE_Q) * 4u);
        }
        workgroupBarrier();
        multiply_tiles(lid3.x, lid3.y);
        workgroupBarrier();
    }
    for (var i = 0u; i < 8u; i++) {
        let row = block_row(m0, i, lid3.y, TILE / 2u);
        if (row >= cv.o) { continue; }
        for (var half = 0u; half < 2u; half++) {
            store_conv_run(wid.z, row, block_col(n0, half, lid3.x, TILE / 2u), block_acc(i, half));
        }
    }
}

// A transposed convolution whose kernel is its stride, unpadded (SAM's 2x2 stride-2 upscaling): each output pixel
// takes one tap of one input pixel, so it is the GEMM A . x[b] with A = [O*KH*KW, C] (rows (o, ky, kx)) and x[b]
// = [C, H*W], on the 64 x 64 tiles, each result stored at output pixel (y * KH + ky, x * KW + kx). The weight
// [C, O, KH, KW] is A transposed: its tile loads along m, as x's along n. Any shape (the loads are scalar).
// Dispatch: (ceil(H*W / 64), ceil(O*KH*KW / 64), batch).
@compute @workgroup_size(8, 8)
fn conv_transpose2d_gemm(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid3: vec3<u32>,
                         @builtin(local_invocation_index) lid: u32) {
    let m0 = wid.y * TILE;
    let n0 = wid.x * TILE;
    let rows = cv.o * cv.kh * cv.kw;
    let pixels = cv.h * cv.w;
    let x_base = wid.z * cv.c * pixels;
    clear_block();
    for (var k0 = 0u; k0 < cv.c; k0 += TILE_K) {
        // Four runs of four a thread, of both operands: tile position e is k row e / 16, run e % 16.
        for (var e = lid; e < 256u; e += 64u) {
            let k = k0 + e / TILE_Q;
            let run = (e % TILE_Q) * 4u;
            var wv = vec4<f32>(0.0);
            var xv = vec4<f32>(0.0);
            if (k < cv.c) {
                for (var j = 0u; j < 4u; j++) {
                    if (m0 + run + j < rows) { wv[j] = f32(a[k * rows + m0 + run + j]); }
                    if (n0 + run + j < pixels) { xv[j] = f32(b[x_base + k * pixels + n0 + run + j]); }
                }
            }
            tile_a[e] = wv;
            tile_b[e] = xv;
        }
        workgroupBarrier();
        multiply_tiles(lid3.x, lid3.y);
        workgroupBarrier();
    }
    for (var i = 0u; i < 8u; i++) {
        let row = block_row(m0, i, lid3.y, TILE / 2u);
        if (row >= rows) { continue; }
        for (var half = 0u; half < 2u; half++) {
            store_transposed_run(wid.z, row, block_col(n0, half, lid3.x, TILE / 2u), block_acc(i, half));
        }
    }
}

// Four results of A's row `row` (output channel o, tap (ky, kx)) from input pixel col0 on, plus the bias, each at
// its output pixel; the pixels past the map skipped.
fn store_transposed_run(batch: u32, row: u32, col0: u32, v4: vec4<f32>) {
    let taps = cv.kh * cv.kw;
    let o = row / taps;
    let ky = (row % taps) / cv.kw;
    let kx = row % cv.kw;
    for (var j = 0u; j < 4u; j++) {
        let col = col0 + j;
        if (col >= cv.h * cv.w) { continue; }
        var v = v4[j];
        if (cv.has_bias == 1u) { v += f32(bias[o]); }
        let oy = (col / cv.w) * cv.stride_h + ky;
        let ox = (col % cv.w) * cv.stride_w + kx;
        c[((batch * cv.o + o) * cv.oh + oy) * cv.ow + ox] = S(v);
    }
}

// The same convolution on the 128 x 128 tiles of matmul_vec4_128, for the large maps of high-resolution views: the
// same registers, the next K step gathered while this one multiplies. Any shape (the loads are scalar).
// Dispatch: (ceil(OH*OW / 128), ceil(O / 128), batch).
fn load_conv_large(lid: u32, m0: u32, n0: u32, k0: u32, x_base: u32, kdim: u32) {
    let r = lid / 4u;
    let k = k0 + (lid % 4u) * 4u;
    next_a0 = conv_weights(m0 + r, k, kdim);
    next_a1 = conv_weights(m0 + 64u + r, k, kdim);
    let kb = k0 + lid / 32u;
    let col = n0 + (lid % 32u) * 4u;
    next_b0 = im2col_run(x_base, kb, col);
    next_b1 = im2col_run(x_base, kb + 8u, col);
}

@compute @workgroup_size(16, 16)
fn conv2d_gemm_128(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid3: vec3<u32>,
                   @builtin(local_invocation_index) lid: u32) {
    let m0 = wid.y * TILE_L;
    let n0 = wid.x * TILE_L;
    let x_base = wid.z * cv.c * cv.h * cv.w;
    let kdim = cv.c * cv.kh * cv.kw;
    clear_block();
    load_conv_large(lid, m0, n0, 0u, x_base, kdim);
    for (var k0 = 0u; k0 < kdim; k0 += TILE_K) {
        store_large(lid, false);
        workgroupBarrier();
        if (k0 + TILE_K < kdim) { load_conv_large(lid, m0, n0, k0 + TILE_K, x_base, kdim); }
        multiply_large(lid3.x, lid3.y);
        workgroupBarrier();
    }
    for (var i = 0u; i < 8u; i++) {
        let row = block_row(m0, i, lid3.y, TILE_L / 2u);
        if (row >= cv.o) { continue; }
        for (var half = 0u; half < 2u; half++) {
            store_conv_run(wid.z, row, block_col(n0, half, lid3.x, TILE_L / 2u), block_acc(i, half));
        }
    }
}
