// Data movement: one strided copy serves permute, slice and every part of a concat; nearest upsampling of NCHW
// maps with PyTorch's legacy rule, and bilinear resizing with its align_corners=False rule.
//
// Conventions (read_write bindings, 2-D folding) are in common.wgsl.

// Copies a region of rank 6 (padded on the left with 1s):
//   dst[dst_offset + sum(c_i * dst_strides_i)] = src[src_offset + sum(c_i * src_strides_i)]
// for every coordinate c of `dims`.
struct CopyParams {
    n: u32,            // elements in the region
    src_offset: u32,   // elements
    dst_offset: u32,   // elements
    _pad: u32,
    dims: array<vec4<u32>, 2>,
    src_strides: array<vec4<u32>, 2>,
    dst_strides: array<vec4<u32>, 2>,
}
@group(0) @binding(0) var<uniform> cp: CopyParams;
@group(0) @binding(1) var<storage, read_write> csrc: array<S>; // source tensor
@group(0) @binding(2) var<storage, read_write> cdst: array<S>; // destination tensor

@compute @workgroup_size(256)
fn copy_strided(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                @builtin(local_invocation_index) lid: u32) {
    let i = (wid.y * nwg.x + wid.x) * WG + lid;
    if (i >= cp.n) { return; }
    var rem = i;
    var si = cp.src_offset;
    var di = cp.dst_offset;
    // From the innermost dim out, until the rest of the index is 0 (kernels.rs collapses the dims it can).
    for (var d = 5i; d >= 0i; d--) {
        if (rem == 0u) { break; }
        let size = cp.dims[d / 4][d % 4];
        let c = rem % size;
        rem = rem / size;
        si += c * cp.src_strides[d / 4][d % 4];
        di += c * cp.dst_strides[d / 4][d % 4];
    }
    cdst[di] = csrc[si];
}

struct UpsampleParams {
    n: u32,   // output elements = planes * oh * ow
    h: u32,
    w: u32,
    oh: u32,
    ow: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}
@group(0) @binding(0) var<uniform> upp: UpsampleParams;
@group(0) @binding(1) var<storage, read_write> upx: array<S>; // [planes, h, w]
@group(0) @binding(2) var<storage, read_write> upy: array<S>; // [planes, oh, ow]

@compute @workgroup_size(256)
fn upsample_nearest(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                    @builtin(local_invocation_index) lid: u32) {
    let i = (wid.y * nwg.x + wid.x) * WG + lid;
    if (i >= upp.n) { return; }
    let x = i % upp.ow;
    let y = (i / upp.ow) % upp.oh;
    let plane = i / (upp.ow * upp.oh);
    // src = floor(dst * in / out), clamped: torch's legacy "nearest".
    let sy = min((y * upp.h) / upp.oh, upp.h - 1u);
    let sx = min((x * upp.w) / upp.ow, upp.w - 1u);
    upy[i] = upx[(plane * upp.h + sy) * upp.w + sx];
}

// Grey dilation by a diamond: the largest input within `radius` steps (|dy| + |dx| <= radius) inside the plane;
// a binary mask grown by `radius` pixels. One thread an output; the radius is at most 64 (MAX_DILATE_RADIUS).
struct DilateParams {
    n: u32,   // elements = planes * h * w
    h: u32,
    w: u32,
    radius: u32,
}
@group(0) @binding(0) var<uniform> dlp: DilateParams;
@group(0) @binding(1) var<storage, read_write> dlx: array<S>; // [planes, h, w]
@group(0) @binding(2) var<storage, read_write> dly: array<S>; // [planes, h, w]

@compute @workgroup_size(256)
fn dilate(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
          @builtin(local_invocation_index) lid: u32) {
    let i = (wid.y * nwg.x + wid.x) * WG + lid;
    if (i >= dlp.n) { return; }
    let x = i32(i % dlp.w);
    let y = i32((i / dlp.w) % dlp.h);
    let base = (i / (dlp.w * dlp.h)) * dlp.h * dlp.w;
    let r = i32(dlp.radius);
    var m = f32(dlx[i]);
    for (var yy = max(y - r, 0); yy <= min(y + r, i32(dlp.h) - 1); yy++) {
        let reach = r - abs(yy - y);
        let row = base + u32(yy) * dlp.w;
        for (var xx = max(x - reach, 0); xx <= min(x + reach, i32(dlp.w) - 1); xx++) {
            m = max(m, f32(dlx[row + u32(xx)]));
        }
    }
    dly[i] = S(m);
}

// Triangle-filter resampling of the middle axis of [outer, len, inner] to [outer, size, inner]: the image crate's
// `imageops::resize` with FilterType::Triangle along one axis (support 1, widened by the ratio when shrinking,
// weights normalised to sum 1), its taps computed as src/backend/cpu/layout.rs's triangle_taps computes them. Both
// axes in turn are antialiased bilinear resizing. One thread an output; taps at most 2 * ratio + 3.
struct ResampleParams {
    n: u32,      // output elements = outer * size * inner
    len: u32,
    size: u32,
    inner: u32,
}
@group(0) @binding(0) var<uniform> rsp: ResampleParams;
@group(0) @binding(1) var<storage, read_write> rsx: array<S>; // [outer, len, inner]
@group(0) @binding(2) var<storage, read_write> rsy: array<S>; // [outer, size, inner]

@compute @workgroup_size(256)
fn resample(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
            @builtin(local_invocation_index) lid: u32) {
    let i = (wid.y * nwg.x + wid.x) * WG + lid;
    if (i >= rsp.n) { return; }
    let j = i % rsp.inner;
    let o = (i / rsp.inner) % rsp.size;
    let base = (i / (rsp.inner * rsp.size)) * rsp.len * rsp.inner + j;
    let ratio = f32(rsp.len) / f32(rsp.size);
    let support = max(ratio, 1.0);
    let centre = (f32(o) + 0.5) * ratio;
    let left = clamp(i32(floor(centre - support)), 0, i32(rsp.len) - 1);
    let right = clamp(i32(ceil(centre + support)), left + 1, i32(rsp.len));
    let c = centre - 0.5;
    var sum = 0.0;
    for (var t = left; t < right; t++) {
        sum += max(1.0 - abs((f32(t) - c) / support), 0.0);
    }
    var acc = 0.0;
    for (var t = left; t < right; t++) {
        let w = max(1.0 - abs((f32(t) - c) / support), 0.0) / sum;
        acc += f32(rsx[base + u32(t) * rsp.inner]) * w;
    }
    rsy[i] = S(acc);
}

// Bilinear resize (up or down), PyTorch's align_corners=False: source = (dst + 0.5) * in / out - 0.5, clamped at
// 0, between the two nearest source pixels (the second clamped to the edge). Shares UpsampleParams' layout.
@group(0) @binding(0) var<uniform> rbp: UpsampleParams;
@group(0) @binding(1) var<storage, read_write> rbx: array<S>; // [planes, h, w]
@group(0) @binding(2) var<storage, read_write> rby: array<S>; // [planes, oh, ow]

// The source index below and the weight of the one after it, along an axis of `len` pixels resized to `out`.
fn bilinear_tap(d: u32, len: u32, out: u32) -> vec2<f32> {
    let src = max((f32(d) + 0.5) * (f32(len) / f32(out)) - 0.5, 0.0);
    let i0 = min(u32(src), len - 1u);
    return vec2<f32>(f32(i0), clamp(src - f32(i0), 0.0, 1.0));
}

@compute @workgroup_size(256)
fn resize_bilinear(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                   @builtin(local_invocation_index) lid: u32) {
    let i = (wid.y * nwg.x + wid.x) * WG + lid;
    if (i >= rbp.n) { return; }
    let x = i % rbp.ow;
    let y = (i / rbp.ow) % rbp.oh;
    let base = (i / (rbp.ow * rbp.oh)) * rbp.h * rbp.w;
    let ty = bilinear_tap(y, rbp.h, rbp.oh);
    let tx = bilinear_tap(x, rbp.w, rbp.ow);
    let y0 = u32(ty.x);
    let x0 = u32(tx.x);
    let y1 = min(y0 + 1u, rbp.h - 1u);
    let x1 = min(x0 + 1u, rbp.w - 1u);
    let r0 = (1.0 - tx.y) * f32(rbx[base + y0 * rbp.w + x0]) + tx.y * f32(rbx[base + y0 * rbp.w + x1]);
    let r1 = (1.0 - tx.y) * f32(rbx[base + y1 * rbp.w + x0]) + tx.y * f32(rbx[base + y1 * rbp.w + x1]);
    rby[i] = S((1.0 - ty.y) * r0 + ty.y * r1);
}
