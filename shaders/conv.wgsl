// NCHW convolutions that are not GEMMs: the depthwise kernel (ConvNeXt's 7x7), tiled through workgroup memory (or,
// barrier-free, by runs of four outputs), a direct kernel for whatever else (grouped convolutions, a depthwise window
// too large for the tile), and the transposed convolution. Dense convolutions go through matmul.wgsl: 1x1 as a
// matmul, the rest as an implicit GEMM (conv2d_gemm).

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
    _pad0: u32,
    _pad1: u32,
}
@group(0) @binding(0) var<uniform> p: ConvParams;
@group(0) @binding(1) var<storage, read_write> x: array<S>;    // [batch, c, h, w]
@group(0) @binding(2) var<storage, read_write> wt: array<S>;   // [o, cg, kh, kw]
@group(0) @binding(3) var<storage, read_write> bias: array<S>; // [o] (a dummy when has_bias is 0)
@group(0) @binding(4) var<storage, read_write> y: array<S>;    // [batch, o, oh, ow]

// Direct: one thread per output element, the window read straight from the input.
@compute @workgroup_size(256)
fn conv2d(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
          @builtin(local_invocation_index) lid: u32) {
    let i = (wid.y * nwg.x + wid.x) * WG + lid;
    if (i >= p.n) { return; }
    let ox = i % p.ow;
    let oy = (i / p.ow) % p.oh;
    let oc = (i / (p.ow * p.oh)) % p.o;
    let batch = i / (p.ow * p.oh * p.o);
    let c0 = (oc / p.og) * p.cg;
    var s = select(0.0, f32(bias[oc]), p.has_bias == 1u);
    for (var ci = 0u; ci < p.cg; ci++) {
        let x_plane = (batch * p.c + c0 + ci) * p.h;
        let w_base = (oc * p.cg + ci) * p.kh;
        for (var ky = 0u; ky < p.kh; ky++) {
            // Unsigned arithmetic: a row in the top padding wraps around to a huge value and fails `< h`.
            let iy = oy * p.stride_h + ky - p.pad_h;
            if (iy >= p.h) { continue; }
            for (var kx = 0u; kx < p.kw; kx++) {
                let ix = ox * p.stride_w + kx - p.pad_w;
                if (ix >= p.w) { continue; }
                s += f32(x[(x_plane + iy) * p.w + ix]) * f32(wt[(w_base + ky) * p.kw + kx]);
            }
        }
    }
    y[i] = S(s);
}

// Transposed (SAM's output upscaling): one thread per output element, gathering the input pixels whose windows
// cover it. Output row oy takes input row iy through tap ky where oy = iy * stride + ky - pad, so
// iy = (oy + pad - ky) / stride wherever that divides exactly. Here wt is [c, o, kh, kw] (PyTorch's layout for a
// transposed weight) and cg = c, og = o.
@compute @workgroup_size(256)
fn conv_transpose2d(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                    @builtin(local_invocation_index) lid: u32) {
    let i = (wid.y * nwg.x + wid.x) * WG + lid;
    if (i >= p.n) { return; }
    let ox = i % p.ow;
    let oy = (i / p.ow) % p.oh;
    let oc = (i / (p.ow * p.oh)) % p.o;
    let batch = i / (p.ow * p.oh * p.o);
    var s = select(0.0, f32(bias[oc]), p.has_bias == 1u);
    for (var ky = 0u; ky < p.kh; ky++) {
        let ty = i32(oy + p.pad_h) - i32(ky);
        if (ty < 0 || ty % i32(p.stride_h) != 0) { continue; }
        let iy = u32(ty) / p.stride_h;
        if (iy >= p.h) { continue; }
        for (var kx = 0u; kx < p.kw; kx++) {
            let tx = i32(ox + p.pad_w) - i32(kx);
            if (tx < 0 || tx % i32(p.stride_w) != 0) { continue; }
            let ix = u32(tx) / p.stride_w;
            if (ix >= p.w) { continue; }
            for (var ci = 0u; ci < p.c; ci++) {
                s += f32(x[((batch * p.c + ci) * p.h + iy) * p.w + ix]) * f32(wt[((ci * p.o + oc) * p.kh + ky) * p.kw + kx]);
            }
        }
    }
    y[i] = S(s);
}

// Depthwise at stride 1 with no workgroup memory, a barrier-free kernel (kernels.rs): a thread computes a run of four
// outputs along a row, sliding its input window along each kernel row in a vec4 (one new load a tap), so that each
// input a thread reads feeds up to four outputs; neighbouring threads' overlapping reads come from cache.
// p.n counts the runs (batch * channels * oh * ceil(ow / 4)). 1-D dispatch, folded past 65535.
@compute @workgroup_size(256)
fn depthwise_conv2d_runs(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                         @builtin(local_invocation_index) lid: u32) {
    let i = (wid.y * nwg.x + wid.x) * WG + lid;
    if (i >= p.n) { return; }
    let runs = (p.ow + 3u) / 4u;
    let ox0 = (i % runs) * 4u;
    let oy = (i / runs) % p.oh;
    let plane = i / (runs * p.oh); // batch * c + channel
    let ch = plane % p.c;
    var acc = vec4<f32>(select(0.0, f32(bias[ch]), p.has_bias == 1u));
    // Unsigned arithmetic: a position in the padding wraps around and fails `< h` / `< w`.
    let ix0 = ox0 - p.pad_w;
    for (var ky = 0u; ky < p.kh; ky++) {
        let iy = oy + ky - p.pad_h;
        if (iy >= p.h) { continue; }
        let row = (plane * p.h + iy) * p.w;
        var win = vec4<f32>(0.0);
        for (var j = 0u; j < 4u; j++) {
            if (ix0 + j < p.w) { win[j] = f32(x[row + ix0 + j]); }
        }
        let w_row = (ch * p.kh + ky) * p.kw;
        for (var kx = 0u; kx < p.kw; kx++) {
            acc += f32(wt[w_row + kx]) * win;
            let next = ix0 + kx + 4u;
            win = vec4<f32>(win.yzw, select(0.0, f32(x[row + min(next, p.w - 1u)]), next < p.w));
        }
    }
    let at = (plane * p.oh + oy) * p.ow + ox0;
    for (var j = 0u; j < 4u; j++) {
        if (ox0 + j < p.ow) { y[at + j] = S(acc[j]); }
    }
}

const DW_TILE: u32 = 16u;   // outputs per side of a workgroup's tile
const DW_IN: u32 = 48u;     // largest input tile side, (DW_TILE - 1) * stride + kernel (kernels.rs checks it)
var<workgroup> dw_in: array<f32, 2304>; // [in_h][in_w] of one channel, zero outside the padding

// Depthwise (groups = channels = outputs): a 16 x 16 workgroup computes a 16 x 16 output tile of one channel
// plane. The input window under the tile is loaded once into workgroup memory (22 x 22 for a 7x7 kernel at stride
// 1, instead of 49 global reads per output) and each thread sums its window from there.
// Dispatch: (ceil(ow / 16), ceil(oh / 16), batch * channels).
@compute @workgroup_size(16, 16)
fn depthwise_conv2d(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid3: vec3<u32>,
                    @builtin(local_invocation_index) lid: u32) {
    let plane = wid.z; // batch * c + channel
    let ch = plane % p.c;
    let oy0 = wid.y * DW_TILE;
    let ox0 = wid.x * DW_TILE;
    let in_h = (DW_TILE - 1u) * p.stride_h + p.kh;
    let in_w = (DW_TILE - 1u) * p.stride_w + p.kw;
    for (var e = lid; e < in_h * in_w; e += 256u) {
        // Unsigned arithmetic: a position in the padding wraps around and fails `< h` / `< w`.
        let iy = oy0 * p.stride_h + e / in_w - p.pad_h;
        let ix = ox0 * p.stride_w + e % in_w - p.pad_w;
        var v = 0.0;
        if (iy < p.h && ix < p.w) { v = f32(x[(plane * p.h + iy) * p.w + ix]); }
        dw_in[e] = v;
    }
    workgroupBarrier();
    let oy = oy0 + lid3.y;
    let ox = ox0 + lid3.x;
    if (oy >= p.oh || ox >= p.ow) { return; }
    var s = select(0.0, f32(bias[ch]), p.has_bias == 1u);
    let w_base = ch * p.kh * p.kw;
    for (var ky = 0u; ky < p.kh; ky++) {
        let in_row = (lid3.y * p.stride_h + ky) * in_w + lid3.x * p.stride_w;
        for (var kx = 0u; kx < p.kw; kx++) {
            s += dw_in[in_row + kx] * f32(wt[w_base + ky * p.kw + kx]);
        }
    }
    y[(plane * p.oh + oy) * p.ow + ox] = S(s);
}
