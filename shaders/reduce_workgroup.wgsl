// few_rows.wgsl's entry point where the adapter has no subgroups: every thread's eight partial vectors go to
// workgroup memory, and few_rows_finish adds them over the 64 threads.

@compute @workgroup_size(64)
fn linear_few_rows(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                   @builtin(local_invocation_index) lid: u32) {
    let wg = wid.y * nwg.x + wid.x; // the same for the whole workgroup: the barrier stays in uniform control flow
    let s = few_rows_partials(wg, lid);
    for (var j = 0u; j < 8u; j++) { fr_part[j * FR_THREADS + lid] = partial(s, j); }
    workgroupBarrier();
    few_rows_finish(wg, lid, FR_THREADS);
}
