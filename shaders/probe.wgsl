// Probes of an adapter's own peaks, the denominators of `imitdiff bench --kernels`' roofline fractions: FMA
// throughput and streaming bandwidth. Not graph kernels: src/backend/gpu/probe.rs dispatches them directly.

struct ProbeParams {
    iters: u32,  // fma_peak: FMA steps per chain
    n: u32,      // stream_copy: vec4 elements
    _pad0: u32,
    _pad1: u32,
}
@group(0) @binding(0) var<uniform> pp: ProbeParams;
@group(0) @binding(1) var<storage, read_write> src: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read_write> dst: array<vec4<f32>>;

// Eight independent vec4 FMA chains a thread, enough to cover the FMA latency on any GPU: 64 flops a step. The sum
// is stored so that no compiler can drop the chains. 1-D dispatch.
@compute @workgroup_size(256)
fn fma_peak(@builtin(global_invocation_id) gid: vec3<u32>) {
    let seed = vec4<f32>(f32(gid.x) * 1e-9);
    var a0 = seed;
    var a1 = seed + 0.1;
    var a2 = seed + 0.2;
    var a3 = seed + 0.3;
    var a4 = seed + 0.4;
    var a5 = seed + 0.5;
    var a6 = seed + 0.6;
    var a7 = seed + 0.7;
    let m = vec4<f32>(0.9999999);
    let c = vec4<f32>(1e-7);
    for (var t = 0u; t < pp.iters; t++) {
        a0 = fma(a0, m, c);
        a1 = fma(a1, m, c);
        a2 = fma(a2, m, c);
        a3 = fma(a3, m, c);
        a4 = fma(a4, m, c);
        a5 = fma(a5, m, c);
        a6 = fma(a6, m, c);
        a7 = fma(a7, m, c);
    }
    dst[gid.x] = a0 + a1 + a2 + a3 + a4 + a5 + a6 + a7;
}

// dst = src, one vec4 a thread: bytes read plus bytes written over the time is the streaming bandwidth.
@compute @workgroup_size(256)
fn stream_copy(@builtin(global_invocation_id) gid: vec3<u32>) {
    if (gid.x < pp.n) { dst[gid.x] = src[gid.x]; }
}
