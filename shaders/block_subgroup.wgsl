// The subgroup kernels' step (matmul_subgroup.wgsl, attention_subgroup.wgsl): 16 rows of A, shared through
// subgroupBroadcast (whose lane must be a constant, hence the 16 written out), against four k rows of B, into
// block.wgsl's accumulators (row r in lo{r}, row 8 + r in hi{r}).

const SG_ROWS: u32 = 16u;

// Row r's four k values of A for r = 0..7, from a_lo of lane r, each against the four k rows of B at the thread's
// columns, into lo0-lo7.
fn fma_broadcast_8rows(a_lo: vec4<f32>, b0: vec4<f32>, b1: vec4<f32>, b2: vec4<f32>, b3: vec4<f32>) {
    var r = subgroupBroadcast(a_lo, 0u);
    lo0 += r.x * b0 + r.y * b1 + r.z * b2 + r.w * b3;
    r = subgroupBroadcast(a_lo, 1u);
    lo1 += r.x * b0 + r.y * b1 + r.z * b2 + r.w * b3;
    r = subgroupBroadcast(a_lo, 2u);
    lo2 += r.x * b0 + r.y * b1 + r.z * b2 + r.w * b3;
    r = subgroupBroadcast(a_lo, 3u);
    lo3 += r.x * b0 + r.y * b1 + r.z * b2 + r.w * b3;
    r = subgroupBroadcast(a_lo, 4u);
    lo4 += r.x * b0 + r.y * b1 + r.z * b2 + r.w * b3;
    r = subgroupBroadcast(a_lo, 5u);
    lo5 += r.x * b0 + r.y * b1 + r.z * b2 + r.w * b3;
    r = subgroupBroadcast(a_lo, 6u);
    lo6 += r.x * b0 + r.y * b1 + r.z * b2 + r.w * b3;
    r = subgroupBroadcast(a_lo, 7u);
    lo7 += r.x * b0 + r.y * b1 + r.z * b2 + r.w * b3;
}

// The same for 16 rows: rows 0..7 as above, rows 8..15 from a_hi of lane r - 8 into hi0-hi7.
fn fma_broadcast_rows(a_lo: vec4<f32>, a_hi: vec4<f32>, b0: vec4<f32>, b1: vec4<f32>, b2: vec4<f32>,
                      b3: vec4<f32>) {
    fma_broadcast_8rows(a_lo, b0, b1, b2, b3);
    var r = subgroupBroadcast(a_hi, 0u);
    hi0 += r.x * b0 + r.y * b1 + r.z * b2 + r.w * b3;
    r = subgroupBroadcast(a_hi, 1u);
    hi1 += r.x * b0 + r.y * b1 + r.z * b2 + r.w * b3;
    r = subgroupBroadcast(a_hi, 2u);
    hi2 += r.x * b0 + r.y * b1 + r.z * b2 + r.w * b3;
    r = subgroupBroadcast(a_hi, 3u);
    hi3 += r.x * b0 + r.y * b1 + r.z * b2 + r.w * b3;
    r = subgroupBroadcast(a_hi, 4u);
    hi4 += r.x * b0 + r.y * b1 + r.z * b2 + r.w * b3;
    r = subgroupBroadcast(a_hi, 5u);
    hi5 += r.x * b0 + r.y * b1 + r.z * b2 + r.w * b3;
    r = subgroupBroadcast(a_hi, 6u);
    hi6 += r.x * b0 + r.y * b1 + r.z * b2 + r.w * b3;
    r = subgroupBroadcast(a_hi, 7u);
    hi7 += r.x * b0 + r.y * b1 + r.z * b2 + r.w * b3;
}
