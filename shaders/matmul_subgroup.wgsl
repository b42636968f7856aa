// matmul.wgsl's subgroup matmul, appended to it after block_subgroup.wgsl on a device whose subgroups have 8
// threads or more (kernels::SUBGROUP_EXTENSIONS): the same C = A . op(B) (+ bias, activation, residual) with no
// workgroup memory and no barriers. It is the design of Intel's subgroup SGEMM (cl_intel_subgroups'
// sub_group_broadcast, as in clBLAST's and oneDNN's gen9 GEMMs): operands are shared through registers, not through
// workgroup memory.
//
// A workgroup of 64 threads is G = p.row_groups groups (1, 2, 4 or 8) of 64 / G threads, each a whole number of
// subgroups; group g computes rows m0 + 16g..+15 of C over 256 / G columns, so the workgroup's tile is 16G x 256 / G
// (16 x 256 for wide products, 64 x 64 for 64 columns). Thread t of a group owns columns 4t..+3 of its 16 rows, in
// block.wgsl's accumulators. K advances four at a time. Each thread reads the four k rows of B at its columns, and
// one vec4 of A along k for each of rows lane % 8 and 8 + lane % 8; block_subgroup.wgsl broadcasts row r's from
// lane r % 8. Lanes past the eighth read the same A again, from cache. Every thread runs the whole loop, its
// columns past N reading zeros, so each broadcast has every lane of the subgroup. Threads are placed by subgroup
// and lane, never by local index, so no subgroup spans two groups whatever the driver's order.
// Vec4 loads only: K % 4 == 0, and N % 4 == 0 when B is not transposed.
// Dispatch: (ceil(N / (256 / G)), ceil(M / 16G), batch).

// Four values of A's row `row` along k from k (zero past M).
fn a_run(a_base: u32, row: u32, k: u32) -> vec4<f32> {
    if (row >= p.m) { return vec4<f32>(0.0); }
    return vec4<f32>(a4[(a_base + row * p.k + k) / 4u]);
}

// Where a thread's block of C lies: its first row and its first column.
struct BlockAt {
    m0: u32,
    col: u32,
}

// The product into the thread's accumulators, for either epilogue below.
fn multiply_subgroup(wid: vec3<u32>, sg: u32, sg_size: u32, lane: u32) -> BlockAt {
    let threads = 64u / p.row_groups; // a group's, a multiple of the subgroup size (kernels.rs)
    let q = sg * sg_size + lane;
    let m0 = (wid.y * p.row_groups + q / threads) * SG_ROWS;
    let col = (wid.x * threads + q % threads) * 4u;
    let a_base = wid.z * p.a_batch_stride;
    let b_base = wid.z * p.b_batch_stride;
    let row_lo = m0 + lane % 8u;
    let in_n = col < p.n;
    let zero = vec4<f32>(0.0);
    clear_block();
    for (var k = 0u; k < p.k; k += 4u) {
        let a_lo = a_run(a_base, row_lo, k);
        let a_hi = a_run(a_base, row_lo + 8u, k);
        var b0 = zero;
        var b1 = zero;
        var b2 = zero;
        var b3 = zero;
        if (p.trans_b == 1u) {
            // B is [N, K]: each of the four columns' runs along k, transposed into rows of k.
            var t0 = zero;
            var t1 = zero;
            var t2 = zero;
            var t3 = zero;
            let at = b_base + col * p.k + k;
            if (col < p.n) { t0 = vec4<f32>(b4[at / 4u]); }
            if (col + 1u < p.n) { t1 = vec4<f32>(b4[(at + p.k) / 4u]); }
            if (col + 2u < p.n) { t2 = vec4<f32>(b4[(at + 2u * p.k) / 4u]); }
            if (col + 3u < p.n) { t3 = vec4<f32>(b4[(at + 3u * p.k) / 4u]); }
            b0 = vec4<f32>(t0.x, t1.x, t2.x, t3.x);
            b1 = vec4<f32>(t0.y, t1.y, t2.y, t3.y);
            b2 = vec4<f32>(t0.z, t1.z, t2.z, t3.z);
            b3 = vec4<f32>(t0.w, t1.w, t2.w, t3.w);
        } else if (in_n) {
            let at = (b_base + k * p.n + col) / 4u;
            let row = p.n / 4u;
            b0 = vec4<f32>(b4[at]);
            b1 = vec4<f32>(b4[at + row]);
            b2 = vec4<f32>(b4[at + 2u * row]);
            b3 = vec4<f32>(b4[at + 3u * row]);
        }
        fma_broadcast_rows(a_lo, a_hi, b0, b1, b2, b3);
    }
    return BlockAt(m0, col);
}

// Any N: each element through store_run.
@compute @workgroup_size(64)
fn matmul_subgroup(@builtin(workgroup_id) wid: vec3<u32>, @builtin(subgroup_id) sg: u32,
                   @builtin(subgroup_size) sg_size: u32, @builtin(subgroup_invocation_id) lane: u32) {
    let at = multiply_subgroup(wid, sg, sg_size, lane);
    if (at.col >= p.n) { return; }
    for (var r = 0u; r < 8u; r++) {
        if (at.m0 + r < p.m) { store_run(wid.z, at.m0 + r, at.col, block_acc(r, 0u)); }
        if (at.m0 + 8u + r < p.m) { store_run(wid.z, at.m0 + 8u + r, at.col, block_acc(r, 1u)); }
    }
}

// N % 4 == 0: a thread's runs are whole and 16-byte aligned, so its column bias is one load and each row's run one
// vec4 through the epilogue, read and stored through the vec4 views (an entry point of its own: no entry point may
// use a binding's two views).
@compute @workgroup_size(64)
fn matmul_subgroup_runs(@builtin(workgroup_id) wid: vec3<u32>, @builtin(subgroup_id) sg: u32,
                        @builtin(subgroup_size) sg_size: u32, @builtin(subgroup_invocation_id) lane: u32) {
    let at = multiply_subgroup(wid, sg, sg_size, lane);
    if (at.col >= p.n) { return; }
    var col_bias = vec4<f32>(0.0);
    if (p.bias_mode == 1u) { col_bias = vec4<f32>(bias4[at.col / 4u]); }
    for (var r = 0u; r < 8u; r++) {
        if (at.m0 + r < p.m) { store_run4(wid.z, at.m0 + r, at.col, block_acc(r, 0u) + col_bias); }
        if (at.m0 + 8u + r < p.m) { store_run4(wid.z, at.m0 + 8u + r, at.col, block_acc(r, 1u) + col_bias); }
    }
}

// store_run for a whole run with its column bias added: a row's bias, the activation, one vec4 of the residual,
// one vec4 store.
fn store_run4(batch: u32, row: u32, col: u32, v4: vec4<f32>) {
    var v = v4;
    if (p.bias_mode == 2u) { v += f32(bias4[row / 4u][row % 4u]); }
    if (p.act != 0u) { v = activate4(v, p.act); }
    let at = ((batch * p.m + row) * p.n + col) / 4u;
    if (p.residual == 1u) { v += vec4<f32>(res4[at]); }
    c4[at] = vec4<S>(v);
}

// The implicit-GEMM convolution (matmul.wgsl's conv2d_gemm: groups = 1, NCHW) on the same threads and broadcasts:
// A is the weight [O, C*KH*KW] (rows: output channels), B the im2col matrix gathered from the input, each thread's
// four output pixels decoded once into the corners of their input windows. Any shape (the loads are
// scalar). Dispatch: (ceil(OH*OW / (256 / G)), ceil(O / 16G), batch).

// Four values of the im2col matrix along its row k (one (channel, ky, kx)) at the thread's pixels, whose windows'
// corners are (iy0, ix0) (unsigned: a corner in the top or left padding wraps around, and so does k's offset back
// into range); zero in the padding, past the map and past the rows.
fn im2col_gather(x_base: u32, k: u32, iy0: vec4<u32>, ix0: vec4<u32>, on_map: vec4<bool>) -> vec4<f32> {
    var v = vec4<f32>(0.0);
    let window = cv.kh * cv.kw;
    if (k >= cv.c * window) { return v; }
    let ci = k / window;
    let iy = iy0 + (k % window) / cv.kw;
    let ix = ix0 + k % cv.kw;
    for (var j = 0u; j < 4u; j++) {
        if (on_map[j] && iy[j] < cv.h && ix[j] < cv.w) { v[j] = f32(b[x_base + (ci * cv.h + iy[j]) * cv.w + ix[j]]); }
    }
    return v;
}

// The convolution's product into the thread's accumulators, for either epilogue below.
fn convolve_subgroup(wid: vec3<u32>, sg: u32, sg_size: u32, lane: u32) -> BlockAt {
    let groups = cv.row_groups;
    let threads = 64u / groups;
    let q = sg * sg_size + lane;
    let m0 = (wid.y * groups + q / threads) * SG_ROWS;
    let col = (wid.x * threads + q % threads) * 4u;
    let x_base = wid.z * cv.c * cv.h * cv.w;
    let kdim = cv.c * cv.kh * cv.kw;
    let pixels = cv.oh * cv.ow;
    let pixel = vec4<u32>(col, col + 1u, col + 2u, col + 3u);
    let iy0 = (pixel / cv.ow) * cv.stride_h - cv.pad_h;
    let ix0 = (pixel % cv.ow) * cv.stride_w - cv.pad_w;
    let on_map = pixel < vec4<u32>(pixels);
    let row_lo = m0 + lane % 8u;
    clear_block();
    for (var k = 0u; k < kdim; k += 4u) {
        let a_lo = conv_weights(row_lo, k, kdim);
        let a_hi = conv_weights(row_lo + 8u, k, kdim);
        fma_broadcast_rows(a_lo, a_hi, im2col_gather(x_base, k, iy0, ix0, on_map),
                           im2col_gather(x_base, k + 1u, iy0, ix0, on_map),
                           im2col_gather(x_base, k + 2u, iy0, ix0, on_map),
                           im2col_gather(x_base, k + 3u, iy0, ix0, on_map));
    }
    return BlockAt(m0, col);
}

// Any output size: each element through store_conv_run.
@compute @workgroup_size(64)
fn conv2d_gemm_subgroup(@builtin(workgroup_id) wid: vec3<u32>, @builtin(subgroup_id) sg: u32,
                        @builtin(subgroup_size) sg_size: u32, @builtin(subgroup_invocation_id) lane: u32) {
    let at = convolve_subgroup(wid, sg, sg_size, lane);
    if (at.col >= cv.oh * cv.ow) { return; }
    for (var r = 0u; r < 8u; r++) {
        if (at.m0 + r < cv.o) { store_conv_run(wid.z, at.m0 + r, at.col, block_acc(r, 0u)); }
        if (at.m0 + 8u + r < cv.o) { store_conv_run(wid.z, at.m0 + 8u + r, at.col, block_acc(r, 1u)); }
    }
}

// Output maps of a multiple of four pixels: matmul_subgroup_runs' epilogue, a vec4 per row's run.
@compute @workgroup_size(64)
fn conv2d_gemm_subgroup_runs(@builtin(workgroup_id) wid: vec3<u32>, @builtin(subgroup_id) sg: u32,
                             @builtin(subgroup_size) sg_size: u32, @builtin(subgroup_invocation_id) lane: u32) {
    let at = convolve_subgroup(wid, sg, sg_size, lane);
    if (at.col >= cv.oh * cv.ow) { return; }
    for (var r = 0u; r < 8u; r++) {
        if (at.m0 + r < cv.o) { store_conv_run4(wid.z, at.m0 + r, at.col, block_acc(r, 0u)); }
        if (at.m0 + 8u + r < cv.o) { store_conv_run4(wid.z, at.m0 + 8u + r, at.col, block_acc(r, 1u)); }
    }
}

// store_conv_run for a whole run of four pixels: the output channel's bias, the activation, one vec4 of the
// residual, one vec4 store.
fn store_conv_run4(batch: u32, row: u32, col: u32, v4: vec4<f32>) {
    var v = v4;
    if (cv.has_bias == 1u) { v += f32(bias[row]); }
    if (cv.act != 0u) { v = activate4(v, cv.act); }
    let at = ((batch * cv.o + row) * cv.oh * cv.ow + col) / 4u;
    if (cv.residual == 1u) { v += vec4<f32>(res4[at]); }
    c4[at] = vec4<S>(v);
}
