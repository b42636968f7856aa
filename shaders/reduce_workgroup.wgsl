// few_rows.wgsl's entry point where the adapter has no subgroups: every thread's eight partial vectors go to
// workgroup memory, and 32 threads each add one (column, row) sum over the 64 threads.

var<workgroup> fr_part: array<vec4<f32>, 512>; // accumulator j of thread t at j * 64 + t

@compute @workgroup_size(64)
fn linear_few_rows(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                   @builtin(local_invocation_index) lid: u32) {
    let wg = wid.y * nwg.x + wid.x; // the same for the whole workgroup: the barrier stays in uniform control flow
    let s = few_rows_partials(wg, lid);
    for (var j = 0u; j < 8u; j++) { fr_part[j * FR_THREADS + lid] = partial(s, j); }
    workgroupBarrier();
    if (lid < 32u) {
        let j = lid / 4u;
        let i = lid % 4u;
        var sum = 0.0;
        for (var t = 0u; t < FR_THREADS; t++) { sum += fr_part[j * FR_THREADS + t][i]; }
        few_rows_store(wg, j, i, sum);
    }
}
