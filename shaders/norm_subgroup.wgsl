// norm.wgsl's layer norm with no workgroup memory, appended to it on a device whose subgroups have 8 threads or
// more (kernels::SUBGROUP_EXTENSIONS), for the barrier-free kernels: a row's lp.lanes threads (at most the smallest
// subgroup, so that a row never spans two) sum it by subgroupShuffleXor butterflies, the mean first and then the
// squared deviations from it (a second pass over the row, from cache). Threads are placed by subgroup and lane.
// Rows of a multiple of four (kernels.rs keeps the others on layer_norm) are read and written four at a time.
// Dispatch: ceil(rows / (256 / lanes)) workgroups, folded past 65535.

@group(0) @binding(1) var<storage, read_write> x_runs: array<vec4<S>>; // lx, lw, lb and ly four at a time
@group(0) @binding(2) var<storage, read_write> w_runs: array<vec4<S>>;
@group(0) @binding(3) var<storage, read_write> b_runs: array<vec4<S>>;
@group(0) @binding(4) var<storage, read_write> y_runs: array<vec4<S>>;

// The sum of x over this thread's row (the `lanes` threads around it, aligned within the subgroup).
fn row_sum(x: f32, lanes: u32) -> f32 {
    var s = x;
    for (var m = lanes / 2u; m > 0u; m /= 2u) { s += subgroupShuffleXor(s, m); }
    return s;
}

@compute @workgroup_size(256)
fn layer_norm_subgroup(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                       @builtin(subgroup_id) sg: u32, @builtin(subgroup_size) sg_size: u32,
                       @builtin(subgroup_invocation_id) sg_lane: u32) {
    let lanes = lp.lanes;
    let q = sg * sg_size + sg_lane;
    let lane = q % lanes;
    let row = (wid.y * nwg.x + wid.x) * (WG / lanes) + q / lanes;
    // No early return before the shuffles: every lane of a row takes part in them.
    let live = row < lp.rows;
    let base = row * lp.n / 4u;
    let runs = lp.n / 4u;
    var s = vec4<f32>(0.0);
    if (live) {
        for (var i = lane; i < runs; i += lanes) { s += vec4<f32>(x_runs[base + i]); }
    }
    let mu = row_sum(s.x + s.y + s.z + s.w, lanes) / f32(lp.n);
    var d2 = vec4<f32>(0.0);
    if (live) {
        for (var i = lane; i < runs; i += lanes) {
            let d = vec4<f32>(x_runs[base + i]) - mu;
            d2 += d * d;
        }
    }
    let inv = inverseSqrt(row_sum(d2.x + d2.y + d2.z + d2.w, lanes) / f32(lp.n) + lp.eps);
    if (!live) { return; }
    for (var i = lane; i < runs; i += lanes) {
        var y = (vec4<f32>(x_runs[base + i]) - mu) * inv;
        if (lp.has_w == 1u) { y *= vec4<f32>(w_runs[i]); }
        if (lp.has_b == 1u) { y += vec4<f32>(b_runs[i]); }
        y_runs[base + i] = vec4<S>(y);
    }
}
