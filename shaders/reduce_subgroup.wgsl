// few_rows.wgsl's entry point where the adapter has subgroups (compiled on a device opened with SUBGROUP): each subgroup
// adds its threads' partial vectors with subgroupAdd, its first thread puts the eight sums in workgroup memory, and
// 32 threads each add one (column, row) sum over the subgroups. Any subgroup size works: there are 64 / size of them.

var<workgroup> fr_part: array<vec4<f32>, 512>; // accumulator j of subgroup g at j * 64 + g

@compute @workgroup_size(64)
fn linear_few_rows(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                   @builtin(local_invocation_index) lid: u32, @builtin(subgroup_id) sg: u32,
                   @builtin(num_subgroups) sgs: u32, @builtin(subgroup_invocation_id) lane: u32) {
    let wg = wid.y * nwg.x + wid.x;
    let s = few_rows_partials(wg, lid);
    for (var j = 0u; j < 8u; j++) {
        let total = subgroupAdd(partial(s, j));
        if (lane == 0u) { fr_part[j * FR_THREADS + sg] = total; }
    }
    workgroupBarrier();
    if (lid < 32u) {
        let j = lid / 4u;
        let i = lid % 4u;
        var sum = 0.0;
        for (var g = 0u; g < sgs; g++) { sum += fr_part[j * FR_THREADS + g][i]; }
        few_rows_store(wg, j, i, sum);
    }
}
