// Row reductions: layer norm over the last dim (Welford per thread, then a tree of Chan merges across the
// workgroup), layer norm over the channels of NCHW maps, softmax over the last dim, and the mean over one axis.
//
// Conventions (read_write bindings, 2-D folding) are in common.wgsl.

var<workgroup> red_count: array<f32, 256>;
var<workgroup> red_mean: array<f32, 256>;
var<workgroup> red_m2: array<f32, 256>;

struct LayerNormParams {
    rows: u32,
    n: u32,        // normalised length (last dim)
    has_w: u32,
    has_b: u32,
    eps: f32,
    lanes: u32,    // threads per row, a power of two <= 256 chosen from n by the host; 256 / lanes rows a group
    _pad0: u32,
    _pad1: u32,
}
@group(0) @binding(0) var<uniform> lp: LayerNormParams;
@group(0) @binding(1) var<storage, read_write> lx: array<S>; // [rows, n]
@group(0) @binding(2) var<storage, read_write> lw: array<S>; // [n] (unused unless has_w)
@group(0) @binding(3) var<storage, read_write> lb: array<S>; // [n] (unused unless has_b)
@group(0) @binding(4) var<storage, read_write> ly: array<S>; // [rows, n]

// `lanes` threads per row, so that a short row (ConvNeXt's 16-channel pixels, the head's 96-wide tokens) does not
// hold a 256-thread workgroup and its eight barriers to itself: each thread folds every lanes-th element with
// Welford, then the row's lanes merge pairwise (Chan) in log2(lanes) steps. Dispatch: ceil(rows / (256 / lanes))
// workgroups, folded past 65535.
@compute @workgroup_size(256)
fn layer_norm(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
              @builtin(local_invocation_index) lid: u32) {
    let lanes = lp.lanes;
    let lane = lid % lanes;
    let row = (wid.y * nwg.x + wid.x) * (WG / lanes) + lid / lanes;
    // No early return: every thread reaches the barriers below (lanes is uniform, so is the loop around them).
    let live = row < lp.rows;
    let base = row * lp.n;
    var count = 0.0;
    var mean = 0.0;
    var m2 = 0.0;
    if (live) {
        for (var i = lane; i < lp.n; i += lanes) {
            let v = f32(lx[base + i]);
            count += 1.0;
            let delta = v - mean;
            mean += delta / count;
            m2 += delta * (v - mean);
        }
    }
    red_count[lid] = count;
    red_mean[lid] = mean;
    red_m2[lid] = m2;
    workgroupBarrier();
    for (var stride = lanes / 2u; stride > 0u; stride /= 2u) {
        if (lane < stride) {
            let nb = red_count[lid + stride];
            let na = red_count[lid];
            let total = na + nb;
            if (nb > 0.0) {
                let delta = red_mean[lid + stride] - red_mean[lid];
                red_mean[lid] += delta * nb / total;
                red_m2[lid] += red_m2[lid + stride] + delta * delta * na * nb / total;
                red_count[lid] = total;
            }
        }
        workgroupBarrier();
    }
    if (!live) { return; }
    let head = lid - lane;
    let mu = red_mean[head];
    let inv = inverseSqrt(red_m2[head] / f32(lp.n) + lp.eps);
    for (var i = lane; i < lp.n; i += lanes) {
        var y = (f32(lx[base + i]) - mu) * inv;
        if (lp.has_w == 1u) { y *= f32(lw[i]); }
        if (lp.has_b == 1u) { y += f32(lb[i]); }
        ly[base + i] = S(y);
    }
}

struct LayerNorm2dParams {
    pixels: u32,   // batch * h * w
    c: u32,
    hw: u32,
    has_w: u32,
    has_b: u32,
    eps: f32,
    _pad0: u32,
    _pad1: u32,
}
@group(0) @binding(0) var<uniform> cp: LayerNorm2dParams;
@group(0) @binding(1) var<storage, read_write> cx: array<S>; // [batch, c, h, w]
@group(0) @binding(2) var<storage, read_write> cw: array<S>; // [c]
@group(0) @binding(3) var<storage, read_write> cb: array<S>; // [c]
@group(0) @binding(4) var<storage, read_write> cy: array<S>; // [batch, c, h, w]

// One thread per pixel, Welford over the channels (neighbouring threads read neighbouring pixels).
@compute @workgroup_size(256)
fn layer_norm2d(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                @builtin(local_invocation_index) lid: u32) {
    let p = (wid.y * nwg.x + wid.x) * WG + lid;
    if (p >= cp.pixels) { return; }
    let base = (p / cp.hw) * cp.c * cp.hw + p % cp.hw;
    var mean = 0.0;
    var m2 = 0.0;
    for (var ch = 0u; ch < cp.c; ch++) {
        let v = f32(cx[base + ch * cp.hw]);
        let delta = v - mean;
        mean += delta / f32(ch + 1u);
        m2 += delta * (v - mean);
    }
    let inv = inverseSqrt(m2 / f32(cp.c) + cp.eps);
    for (var ch = 0u; ch < cp.c; ch++) {
        var y = (f32(cx[base + ch * cp.hw]) - mean) * inv;
        if (cp.has_w == 1u) { y *= f32(cw[ch]); }
        if (cp.has_b == 1u) { y += f32(cb[ch]); }
        cy[base + ch * cp.hw] = S(y);
    }
}

struct SoftmaxParams {
    rows: u32,
    n: u32,
    _pad0: u32,
    _pad1: u32,
}
@group(0) @binding(0) var<uniform> sp: SoftmaxParams;
@group(0) @binding(1) var<storage, read_write> sx: array<S>; // [rows, n]
@group(0) @binding(2) var<storage, read_write> sy: array<S>; // [rows, n]

// One workgroup per row: max, then sum of exponentials, then normalise. A row of -inf gives zeros.
@compute @workgroup_size(256)
fn softmax(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
           @builtin(local_invocation_index) lid: u32) {
    let row = wid.y * nwg.x + wid.x;
    if (row >= sp.rows) { return; }
    let base = row * sp.n;
    var m = -3.4028235e38;
    for (var i = lid; i < sp.n; i += WG) { m = max(m, f32(sx[base + i])); }
    red_mean[lid] = m;
    workgroupBarrier();
    for (var stride = WG / 2u; stride > 0u; stride /= 2u) {
        if (lid < stride) { red_mean[lid] = max(red_mean[lid], red_mean[lid + stride]); }
        workgroupBarrier();
    }
    let row_max = red_mean[0];
    var s = 0.0;
    for (var i = lid; i < sp.n; i += WG) { s += exp(f32(sx[base + i]) - row_max); }
    workgroupBarrier();
    red_count[lid] = s;
    workgroupBarrier();
    for (var stride = WG / 2u; stride > 0u; stride /= 2u) {
        if (lid < stride) { red_count[lid] += red_count[lid + stride]; }
        workgroupBarrier();
    }
    let total = red_count[0];
    let inv = select(1.0 / total, 0.0, row_max <= -3.4028235e38);
    for (var i = lid; i < sp.n; i += WG) { sy[base + i] = S(exp(f32(sx[base + i]) - row_max) * inv); }
}

struct MeanParams {
    n: u32,      // outputs = outer * inner
    axis: u32,   // length of the reduced axis
    inner: u32,
    _pad: u32,
}
@group(0) @binding(0) var<uniform> mp: MeanParams;
@group(0) @binding(1) var<storage, read_write> mx: array<S>; // [outer, axis, inner]
@group(0) @binding(2) var<storage, read_write> my: array<S>; // [outer, inner]

@compute @workgroup_size(256)
fn mean_axis(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
             @builtin(local_invocation_index) lid: u32) {
    let i = (wid.y * nwg.x + wid.x) * WG + lid;
    if (i >= mp.n) { return; }
    let base = (i / mp.inner) * mp.axis * mp.inner + i % mp.inner;
    var s = 0.0;
    for (var a = 0u; a < mp.axis; a++) { s += f32(mx[base + a * mp.inner]); }
    my[i] = S(s / f32(mp.axis));
}
