// Elementwise kernels: activations and scaling (`unary`), broadcasting add / mul (`binary`), and the sinusoidal
// timestep embedding (`sinusoidal`).
//
// Conventions for all kernel files are in common.wgsl, which is prepended to each of them.

struct UnaryParams {
    n: u32,        // elements
    act: u32,      // activation code, 0 = scale, 255 = clamp, 254 = step x > lo, 253 = step x >= lo
    factor: f32,   // scale factor for act 0
    lo: f32,       // clamp bounds for act 255, the threshold for 253 and 254
    hi: f32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}
@group(0) @binding(0) var<uniform> up: UnaryParams;
@group(0) @binding(1) var<storage, read_write> ux: array<S>; // [n]
@group(0) @binding(2) var<storage, read_write> uy: array<S>; // [n]

@compute @workgroup_size(256)
fn unary(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
         @builtin(local_invocation_index) lid: u32) {
    let i = (wid.y * nwg.x + wid.x) * WG + lid;
    if (i >= up.n) { return; }
    let x = f32(ux[i]);
    if (up.act == 255u) {
        uy[i] = S(clamp(x, up.lo, up.hi));
    } else if (up.act == 254u) {
        uy[i] = S(select(0.0, 1.0, x > up.lo));
    } else if (up.act == 253u) {
        uy[i] = S(select(0.0, 1.0, x >= up.lo));
    } else {
        uy[i] = S(activate(f32(ux[i]), up.act, up.factor));
    }
}

// Shapes are padded on the left to rank 6; a stride of 0 broadcasts.
struct BinaryParams {
    n: u32,        // elements of the output
    op: u32,       // 0: alpha * a + beta * b, 1: a * b
    alpha: f32,
    beta: f32,
    dims: array<vec4<u32>, 2>,       // output dims [6] (+2 unused)
    a_strides: array<vec4<u32>, 2>,  // element strides of a in output coordinates [6]
    b_strides: array<vec4<u32>, 2>,  // element strides of b in output coordinates [6]
}
@group(0) @binding(0) var<uniform> bp: BinaryParams;
@group(0) @binding(1) var<storage, read_write> ba: array<S>; // a, broadcast to dims
@group(0) @binding(2) var<storage, read_write> bb: array<S>; // b, broadcast to dims
@group(0) @binding(3) var<storage, read_write> bo: array<S>; // [dims]

@compute @workgroup_size(256)
fn binary(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
          @builtin(local_invocation_index) lid: u32) {
    let i = (wid.y * nwg.x + wid.x) * WG + lid;
    if (i >= bp.n) { return; }
    var rem = i;
    var ia = 0u;
    var ib = 0u;
    // From the innermost dim out, until the rest of the index is 0 (kernels.rs collapses the dims it can).
    for (var d = 5i; d >= 0i; d--) {
        if (rem == 0u) { break; }
        let size = bp.dims[d / 4][d % 4];
        let c = rem % size;
        rem = rem / size;
        ia += c * bp.a_strides[d / 4][d % 4];
        ib += c * bp.b_strides[d / 4][d % 4];
    }
    let a = f32(ba[ia]);
    let b = f32(bb[ib]);
    bo[i] = S(select(bp.alpha * a + bp.beta * b, a * b, bp.op == 1u));
}

struct SinusoidalParams {
    batch: u32,       // timesteps
    half: u32,        // dim / 2
    cos_first: u32,   // 1: [cos, sin] (DiT), 0: [sin, cos]
    _pad: u32,
    neg_log_period_over_denom: f32, // -ln(max_period) / (half - denominator_shift)
    scale: f32,                     // multiplies t
    _pad1: u32,
    _pad2: u32,
}
@group(0) @binding(0) var<uniform> sp: SinusoidalParams;
@group(0) @binding(1) var<storage, read_write> st: array<S>; // [batch]
@group(0) @binding(2) var<storage, read_write> se: array<S>; // [batch, 2 * half]

@compute @workgroup_size(256)
fn sinusoidal(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
              @builtin(local_invocation_index) lid: u32) {
    let i = (wid.y * nwg.x + wid.x) * WG + lid;
    if (i >= sp.batch * sp.half) { return; }
    let b = i / sp.half;
    let k = i % sp.half;
    let arg = sp.scale * f32(st[b]) * exp(sp.neg_log_period_over_denom * f32(k));
    let first = select(sin(arg), cos(arg), sp.cos_first == 1u);
    let second = select(cos(arg), sin(arg), sp.cos_first == 1u);
    se[b * 2u * sp.half + k] = S(first);
    se[b * 2u * sp.half + sp.half + k] = S(second);
}
