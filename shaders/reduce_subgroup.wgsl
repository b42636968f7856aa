// few_rows.wgsl's entry point where the adapter has subgroups (compiled on a device opened with SUBGROUP): each
// subgroup adds its threads' partial vectors with subgroupAdd, its first thread puts the eight sums in workgroup
// memory, and few_rows_finish adds them over the subgroups. Any subgroup size works: there are 64 / size of them.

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
    few_rows_finish(wg, lid, sgs);
}
