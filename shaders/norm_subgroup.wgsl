// norm.wgsl's layer norm with no workgroup memory, appended to it on a device whose subgroups have 8 threads or
// more (kernels::SUBGROUP_EXTENSIONS), for the barrier-free kernels: a row's lp.lanes threads (at most the smallest
// subgroup, so that a row never spans two) sum it by subgroupShuffleXor butterflies, the mean first and then the
// squared deviations from it (a second pass over the row, from cache). Threads are placed by subgroup and lane.
// Dispatch: ceil(rows / (256 / lanes)) workgroups, folded past 65535.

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
    let base = row * lp.n;
    var s = 0.0;
    if (live) {
        for (var i = lane; i < lp.n; i += lanes) { s += f32(lx[base + i]); }
    }
    let mu = row_sum(s, lanes) / f32(lp.n);
    var d2 = 0.0;
    if (live) {
        for (var i = lane; i < lp.n; i += lanes) {
            let d = f32(lx[base + i]) - mu;
            d2 += d * d;
        }
    }
    let inv = inverseSqrt(row_sum(d2, lanes) / f32(lp.n) + lp.eps);
    if (!live) { return; }
    for (var i = lane; i < lp.n; i += lanes) {
        var y = (f32(lx[base + i]) - mu) * inv;
        if (lp.has_w == 1u) { y *= f32(lw[i]); }
        if (lp.has_b == 1u) { y += f32(lb[i]); }
        ly[base + i] = S(y);
    }
}
