// Direct NCHW conv2d with stride, padding and groups: one thread per output element, the window read straight
// from the input. It covers the patchify (16x16/16), the ConvNeXt stem (4x4/4), the downsamples (2x2/2), the 7x7
// depthwise and the 3x3 convs; 1x1 stride-1 convolutions go through matmul.wgsl instead.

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
}
@group(0) @binding(0) var<uniform> p: ConvParams;
@group(0) @binding(1) var<storage, read_write> x: array<f32>;    // [batch, c, h, w]
@group(0) @binding(2) var<storage, read_write> wt: array<f32>;   // [o, cg, kh, kw]
@group(0) @binding(3) var<storage, read_write> bias: array<f32>; // [o] (a dummy when has_bias is 0)
@group(0) @binding(4) var<storage, read_write> y: array<f32>;    // [batch, o, oh, ow]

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
    var s = select(0.0, bias[oc], p.has_bias == 1u);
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
                s += x[(x_plane + iy) * p.w + ix] * wt[(w_base + ky) * p.kw + kx];
            }
        }
    }
    y[i] = s;
}
