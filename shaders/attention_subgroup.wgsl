// attention.wgsl's subgroup kernel, appended to it after block.wgsl and block_subgroup.wgsl on a device whose
// subgroups have 8 threads or more (kernels::SUBGROUP_EXTENSIONS): FlashAttention-2's one pass over the keys with
// the online softmax, for 16 queries of one head a subgroup, with no workgroup memory and no barriers. Both
// products are block_subgroup.wgsl's broadcast step, as in the subgroup matmul:
// - scores, a block of 32 keys at a time: lanes 0-7 hold four keys each (lanes past the eighth repeat lane % 8's),
//   16 queries x those keys in block.wgsl's accumulators; the queries' rows come from lanes r % 8 along the head
//   dim, each lane reads its keys' rows and transposes them;
// - each query's block max by subgroupMax, the scores made weights in place, the running output and sum rescaled;
// - output: lane l < head_dim / 4 owns columns 4l..+3 of the 16 rows (o0-o15); the weights of keys 4j..+3 come
//   from lane j by subgroupShuffle, against the four value rows at the lane's columns; every lane sums the weights.
// Heads up to 8 x the smallest subgroup wide take the wide form (p.wide): 8 queries a subgroup, each lane owning
// two runs of four columns, 4l..+3 and 4(l + subgroup size)..+3 (o0-o7 and o8-o15), so that the registers stay
// the same. Needs head_dim % 4 == 0 and no key split (kernels.rs keeps the tiled kernel otherwise). A workgroup of
// 64 threads gives its first p.sg_blocks subgroups (64 / the largest subgroup) a block of queries each.
// Dispatch: (ceil(lq / (16 or 8 x sg_blocks)), heads, batch).

const SG_KEYS: u32 = 32u;

// q, k, v, o, k2 and v2 four at a time: head_dim % 4 == 0, so every run of four columns this kernel reads or writes
// is whole and 16-byte aligned (packed inputs too: their row widths and columns are multiples of d).
@group(0) @binding(1) var<storage, read_write> q_runs: array<vec4<S>>;
@group(0) @binding(2) var<storage, read_write> k_runs: array<vec4<S>>;
@group(0) @binding(3) var<storage, read_write> v_runs: array<vec4<S>>;
@group(0) @binding(5) var<storage, read_write> o_runs: array<vec4<S>>;
@group(0) @binding(6) var<storage, read_write> k2_runs: array<vec4<S>>;
@group(0) @binding(7) var<storage, read_write> v2_runs: array<vec4<S>>;

var<private> o0: vec4<f32>;
var<private> o1: vec4<f32>;
var<private> o2: vec4<f32>;
var<private> o3: vec4<f32>;
var<private> o4: vec4<f32>;
var<private> o5: vec4<f32>;
var<private> o6: vec4<f32>;
var<private> o7: vec4<f32>;
var<private> o8: vec4<f32>;
var<private> o9: vec4<f32>;
var<private> o10: vec4<f32>;
var<private> o11: vec4<f32>;
var<private> o12: vec4<f32>;
var<private> o13: vec4<f32>;
var<private> o14: vec4<f32>;
var<private> o15: vec4<f32>;
var<private> spare: vec4<f32>; // softmax_row's second output where a row has one: rescaled, never read
var<private> query_max: array<f32, 16>;
var<private> query_sum: array<f32, 16>;

// Four columns from col of query `row` (scaled; zero past lq).
fn query_run(batch: u32, row: u32, col: u32) -> vec4<f32> {
    if (row >= p.lq) { return vec4<f32>(0.0); }
    let at = (batch * p.lq + row) * p.q_stride + p.q_col + col;
    return vec4<f32>(q_runs[at / 4u]) * p.scale;
}

// Four columns from col of key (or value) `key`, the two key segments read as one sequence; zero past lk.
// Branches, not select(), which would read keys and values both.
fn key_run(batch: u32, key: u32, col: u32, values: bool) -> vec4<f32> {
    var x = vec4<f32>(0.0);
    let c = col + select(p.k_col, p.v_col, values);
    if (key < p.lk1) {
        let at = ((batch * p.lk1 + key) * p.kv_stride + c) / 4u;
        if (values) { x = vec4<f32>(v_runs[at]); } else { x = vec4<f32>(k_runs[at]); }
    } else if (key < p.lk) {
        let at = ((batch * (p.lk - p.lk1) + key - p.lk1) * p.kv_stride + c) / 4u;
        if (values) { x = vec4<f32>(v2_runs[at]); } else { x = vec4<f32>(k2_runs[at]); }
    }
    return x;
}

// Row r's scores x at keys key0..+3 made weights: the mask added, keys past lk at NEG_BIG, the block's max taken
// over the subgroup, the row's running max, sum and outputs o and o2 rescaled to it.
fn softmax_row(x: vec4<f32>, batch: u32, head: u32, q0: u32, r: u32, key0: u32, o: ptr<private, vec4<f32>>,
               o2: ptr<private, vec4<f32>>) -> vec4<f32> {
    var s = vec4<f32>(NEG_BIG);
    let mrow = min(q0 + r, p.lq - 1u); // a row past lq scores as the last, never stored
    for (var u = 0u; u < 4u; u++) {
        let key = key0 + u;
        if (key < p.lk) {
            var score = x[u];
            if (p.has_mask == 1u) {
                score += f32(mask[batch * p.mask_batch_stride + head * p.mask_head_stride + mrow * p.lk + key]);
            }
            s[u] = max(score, NEG_BIG); // -inf from the mask stays finite, so exp() below gives 0, not NaN
        }
    }
    let m_new = max(query_max[r], subgroupMax(max(max(s.x, s.y), max(s.z, s.w))));
    let rescale = exp(query_max[r] - m_new);
    query_max[r] = m_new;
    query_sum[r] *= rescale;
    *o *= rescale;
    *o2 *= rescale;
    return select(exp(s - m_new), vec4<f32>(0.0), s <= vec4<f32>(NEG_BIG));
}

// The weights of keys 4j..+3 (lane j's) against their value rows v0..v3 at the thread's columns, into every row's
// output and weight sum.
fn accumulate_values(j: u32, v0: vec4<f32>, v1: vec4<f32>, v2: vec4<f32>, v3: vec4<f32>) {
    var w = subgroupShuffle(lo0, j);
    o0 += w.x * v0 + w.y * v1 + w.z * v2 + w.w * v3;
    query_sum[0] += w.x + w.y + w.z + w.w;
    w = subgroupShuffle(lo1, j);
    o1 += w.x * v0 + w.y * v1 + w.z * v2 + w.w * v3;
    query_sum[1] += w.x + w.y + w.z + w.w;
    w = subgroupShuffle(lo2, j);
    o2 += w.x * v0 + w.y * v1 + w.z * v2 + w.w * v3;
    query_sum[2] += w.x + w.y + w.z + w.w;
    w = subgroupShuffle(lo3, j);
    o3 += w.x * v0 + w.y * v1 + w.z * v2 + w.w * v3;
    query_sum[3] += w.x + w.y + w.z + w.w;
    w = subgroupShuffle(lo4, j);
    o4 += w.x * v0 + w.y * v1 + w.z * v2 + w.w * v3;
    query_sum[4] += w.x + w.y + w.z + w.w;
    w = subgroupShuffle(lo5, j);
    o5 += w.x * v0 + w.y * v1 + w.z * v2 + w.w * v3;
    query_sum[5] += w.x + w.y + w.z + w.w;
    w = subgroupShuffle(lo6, j);
    o6 += w.x * v0 + w.y * v1 + w.z * v2 + w.w * v3;
    query_sum[6] += w.x + w.y + w.z + w.w;
    w = subgroupShuffle(lo7, j);
    o7 += w.x * v0 + w.y * v1 + w.z * v2 + w.w * v3;
    query_sum[7] += w.x + w.y + w.z + w.w;
    w = subgroupShuffle(hi0, j);
    o8 += w.x * v0 + w.y * v1 + w.z * v2 + w.w * v3;
    query_sum[8] += w.x + w.y + w.z + w.w;
    w = subgroupShuffle(hi1, j);
    o9 += w.x * v0 + w.y * v1 + w.z * v2 + w.w * v3;
    query_sum[9] += w.x + w.y + w.z + w.w;
    w = subgroupShuffle(hi2, j);
    o10 += w.x * v0 + w.y * v1 + w.z * v2 + w.w * v3;
    query_sum[10] += w.x + w.y + w.z + w.w;
    w = subgroupShuffle(hi3, j);
    o11 += w.x * v0 + w.y * v1 + w.z * v2 + w.w * v3;
    query_sum[11] += w.x + w.y + w.z + w.w;
    w = subgroupShuffle(hi4, j);
    o12 += w.x * v0 + w.y * v1 + w.z * v2 + w.w * v3;
    query_sum[12] += w.x + w.y + w.z + w.w;
    w = subgroupShuffle(hi5, j);
    o13 += w.x * v0 + w.y * v1 + w.z * v2 + w.w * v3;
    query_sum[13] += w.x + w.y + w.z + w.w;
    w = subgroupShuffle(hi6, j);
    o14 += w.x * v0 + w.y * v1 + w.z * v2 + w.w * v3;
    query_sum[14] += w.x + w.y + w.z + w.w;
    w = subgroupShuffle(hi7, j);
    o15 += w.x * v0 + w.y * v1 + w.z * v2 + w.w * v3;
    query_sum[15] += w.x + w.y + w.z + w.w;
}

// The wide form's: the weights of keys 4j..+3 of rows 0-7 against their value rows at both of the thread's column
// runs (v0..v3, u0..u3).
fn accumulate_values_wide(j: u32, v0: vec4<f32>, v1: vec4<f32>, v2: vec4<f32>, v3: vec4<f32>, u0: vec4<f32>,
                          u1: vec4<f32>, u2: vec4<f32>, u3: vec4<f32>) {
    var w = subgroupShuffle(lo0, j);
    o0 += w.x * v0 + w.y * v1 + w.z * v2 + w.w * v3;
    o8 += w.x * u0 + w.y * u1 + w.z * u2 + w.w * u3;
    query_sum[0] += w.x + w.y + w.z + w.w;
    w = subgroupShuffle(lo1, j);
    o1 += w.x * v0 + w.y * v1 + w.z * v2 + w.w * v3;
    o9 += w.x * u0 + w.y * u1 + w.z * u2 + w.w * u3;
    query_sum[1] += w.x + w.y + w.z + w.w;
    w = subgroupShuffle(lo2, j);
    o2 += w.x * v0 + w.y * v1 + w.z * v2 + w.w * v3;
    o10 += w.x * u0 + w.y * u1 + w.z * u2 + w.w * u3;
    query_sum[2] += w.x + w.y + w.z + w.w;
    w = subgroupShuffle(lo3, j);
    o3 += w.x * v0 + w.y * v1 + w.z * v2 + w.w * v3;
    o11 += w.x * u0 + w.y * u1 + w.z * u2 + w.w * u3;
    query_sum[3] += w.x + w.y + w.z + w.w;
    w = subgroupShuffle(lo4, j);
    o4 += w.x * v0 + w.y * v1 + w.z * v2 + w.w * v3;
    o12 += w.x * u0 + w.y * u1 + w.z * u2 + w.w * u3;
    query_sum[4] += w.x + w.y + w.z + w.w;
    w = subgroupShuffle(lo5, j);
    o5 += w.x * v0 + w.y * v1 + w.z * v2 + w.w * v3;
    o13 += w.x * u0 + w.y * u1 + w.z * u2 + w.w * u3;
    query_sum[5] += w.x + w.y + w.z + w.w;
    w = subgroupShuffle(lo6, j);
    o6 += w.x * v0 + w.y * v1 + w.z * v2 + w.w * v3;
    o14 += w.x * u0 + w.y * u1 + w.z * u2 + w.w * u3;
    query_sum[6] += w.x + w.y + w.z + w.w;
    w = subgroupShuffle(lo7, j);
    o7 += w.x * v0 + w.y * v1 + w.z * v2 + w.w * v3;
    o15 += w.x * u0 + w.y * u1 + w.z * u2 + w.w * u3;
    query_sum[7] += w.x + w.y + w.z + w.w;
}

// Four values rows from key at the head's column col (zeros past the head dim).
fn value_rows(batch: u32, key: u32, col0: u32, col: u32, rows: ptr<function, array<vec4<f32>, 4>>) {
    for (var u = 0u; u < 4u; u++) { (*rows)[u] = vec4<f32>(0.0); }
    if (col >= p.head_dim) { return; }
    for (var u = 0u; u < 4u; u++) { (*rows)[u] = key_run(batch, key + u, col0 + col, true); }
}

// Row r's output at the thread's four columns from col, normalised by its weight sum (zeros for a row whose keys
// were all masked); nothing past lq or the head dim (`mine` false).
fn store_query(batch: u32, row: u32, col: u32, mine: bool, x: vec4<f32>, sum: f32) {
    if (row >= p.lq || !mine) { return; }
    let inv = select(1.0 / sum, 0.0, sum == 0.0);
    o_runs[((batch * p.lq + row) * p.d + col) / 4u] = vec4<S>(x * inv);
}

@compute @workgroup_size(64)
fn attention_subgroup(@builtin(workgroup_id) wid: vec3<u32>, @builtin(subgroup_id) sg: u32,
                      @builtin(subgroup_size) sg_size: u32, @builtin(subgroup_invocation_id) lane: u32) {
    let head = wid.y;
    let batch = wid.z;
    let wide = p.wide == 1u;
    // No return before the subgroup operations, not even one that whole subgroups take: WGSL counts subgroup_id
    // as non-uniform, so the operations after it would be in non-uniform control flow (lavapipe lost outputs of
    // grouped_attention_subgroup below to such returns). A subgroup past the work takes rows from lq on, which
    // load zeros and store nothing.
    let q0 = select(p.lq, (wid.x * p.sg_blocks + sg) * select(SG_ROWS, 8u, wide), sg < p.sg_blocks);
    let col0 = head * p.head_dim;
    let key_lane = lane % 8u;
    let out_col = 4u * lane; // the thread's output columns in the head, if below head_dim
    let out_col2 = 4u * (lane + sg_size); // and, in the wide form, its second run
    clear_block();
    for (var r = 0u; r < 16u; r++) {
        query_max[r] = NEG_BIG;
        query_sum[r] = 0.0;
    }
    o0 = vec4<f32>(0.0); o1 = o0; o2 = o0; o3 = o0; o4 = o0; o5 = o0; o6 = o0; o7 = o0;
    o8 = o0; o9 = o0; o10 = o0; o11 = o0; o12 = o0; o13 = o0; o14 = o0; o15 = o0;
    for (var k0 = 0u; k0 < p.lk; k0 += SG_KEYS) {
        let key0 = k0 + 4u * key_lane;
        clear_block();
        for (var c = 0u; c < p.head_dim; c += 4u) {
            let a_lo = query_run(batch, q0 + key_lane, col0 + c);
            let t0 = key_run(batch, key0, col0 + c, false);
            let t1 = key_run(batch, key0 + 1u, col0 + c, false);
            let t2 = key_run(batch, key0 + 2u, col0 + c, false);
            let t3 = key_run(batch, key0 + 3u, col0 + c, false);
            let b0 = vec4<f32>(t0.x, t1.x, t2.x, t3.x);
            let b1 = vec4<f32>(t0.y, t1.y, t2.y, t3.y);
            let b2 = vec4<f32>(t0.z, t1.z, t2.z, t3.z);
            let b3 = vec4<f32>(t0.w, t1.w, t2.w, t3.w);
            if (wide) {
                fma_broadcast_8rows(a_lo, b0, b1, b2, b3);
            } else {
                fma_broadcast_rows(a_lo, query_run(batch, q0 + 8u + key_lane, col0 + c), b0, b1, b2, b3);
            }
        }
        if (wide) {
            lo0 = softmax_row(lo0, batch, head, q0, 0u, key0, &o0, &o8);
            lo1 = softmax_row(lo1, batch, head, q0, 1u, key0, &o1, &o9);
            lo2 = softmax_row(lo2, batch, head, q0, 2u, key0, &o2, &o10);
            lo3 = softmax_row(lo3, batch, head, q0, 3u, key0, &o3, &o11);
            lo4 = softmax_row(lo4, batch, head, q0, 4u, key0, &o4, &o12);
            lo5 = softmax_row(lo5, batch, head, q0, 5u, key0, &o5, &o13);
            lo6 = softmax_row(lo6, batch, head, q0, 6u, key0, &o6, &o14);
            lo7 = softmax_row(lo7, batch, head, q0, 7u, key0, &o7, &o15);
        } else {
            lo0 = softmax_row(lo0, batch, head, q0, 0u, key0, &o0, &spare);
            lo1 = softmax_row(lo1, batch, head, q0, 1u, key0, &o1, &spare);
            lo2 = softmax_row(lo2, batch, head, q0, 2u, key0, &o2, &spare);
            lo3 = softmax_row(lo3, batch, head, q0, 3u, key0, &o3, &spare);
            lo4 = softmax_row(lo4, batch, head, q0, 4u, key0, &o4, &spare);
            lo5 = softmax_row(lo5, batch, head, q0, 5u, key0, &o5, &spare);
            lo6 = softmax_row(lo6, batch, head, q0, 6u, key0, &o6, &spare);
            lo7 = softmax_row(lo7, batch, head, q0, 7u, key0, &o7, &spare);
            hi0 = softmax_row(hi0, batch, head, q0, 8u, key0, &o8, &spare);
            hi1 = softmax_row(hi1, batch, head, q0, 9u, key0, &o9, &spare);
            hi2 = softmax_row(hi2, batch, head, q0, 10u, key0, &o10, &spare);
            hi3 = softmax_row(hi3, batch, head, q0, 11u, key0, &o11, &spare);
            hi4 = softmax_row(hi4, batch, head, q0, 12u, key0, &o12, &spare);
            hi5 = softmax_row(hi5, batch, head, q0, 13u, key0, &o13, &spare);
            hi6 = softmax_row(hi6, batch, head, q0, 14u, key0, &o14, &spare);
            hi7 = softmax_row(hi7, batch, head, q0, 15u, key0, &o15, &spare);
        }
        // Lanes past the head dim read zeros.
        for (var j = 0u; j < 8u; j++) {
            let key = k0 + 4u * j;
            var v: array<vec4<f32>, 4>;
            value_rows(batch, key, col0, out_col, &v);
            if (wide) {
                var u: array<vec4<f32>, 4>;
                value_rows(batch, key, col0, out_col2, &u);
                accumulate_values_wide(j, v[0], v[1], v[2], v[3], u[0], u[1], u[2], u[3]);
            } else {
                accumulate_values(j, v[0], v[1], v[2], v[3]);
            }
        }
    }
    let col = col0 + out_col;
    let mine = out_col < p.head_dim;
    if (wide) {
        let col2 = col0 + out_col2;
        let mine2 = out_col2 < p.head_dim;
        store_query(batch, q0, col, mine, o0, query_sum[0]);
        store_query(batch, q0, col2, mine2, o8, query_sum[0]);
        store_query(batch, q0 + 1u, col, mine, o1, query_sum[1]);
        store_query(batch, q0 + 1u, col2, mine2, o9, query_sum[1]);
        store_query(batch, q0 + 2u, col, mine, o2, query_sum[2]);
        store_query(batch, q0 + 2u, col2, mine2, o10, query_sum[2]);
        store_query(batch, q0 + 3u, col, mine, o3, query_sum[3]);
        store_query(batch, q0 + 3u, col2, mine2, o11, query_sum[3]);
        store_query(batch, q0 + 4u, col, mine, o4, query_sum[4]);
        store_query(batch, q0 + 4u, col2, mine2, o12, query_sum[4]);
        store_query(batch, q0 + 5u, col, mine, o5, query_sum[5]);
        store_query(batch, q0 + 5u, col2, mine2, o13, query_sum[5]);
        store_query(batch, q0 + 6u, col, mine, o6, query_sum[6]);
        store_query(batch, q0 + 6u, col2, mine2, o14, query_sum[6]);
        store_query(batch, q0 + 7u, col, mine, o7, query_sum[7]);
        store_query(batch, q0 + 7u, col2, mine2, o15, query_sum[7]);
        return;
    }
    store_query(batch, q0, col, mine, o0, query_sum[0]);
    store_query(batch, q0 + 1u, col, mine, o1, query_sum[1]);
    store_query(batch, q0 + 2u, col, mine, o2, query_sum[2]);
    store_query(batch, q0 + 3u, col, mine, o3, query_sum[3]);
    store_query(batch, q0 + 4u, col, mine, o4, query_sum[4]);
    store_query(batch, q0 + 5u, col, mine, o5, query_sum[5]);
    store_query(batch, q0 + 6u, col, mine, o6, query_sum[6]);
    store_query(batch, q0 + 7u, col, mine, o7, query_sum[7]);
    store_query(batch, q0 + 8u, col, mine, o8, query_sum[8]);
    store_query(batch, q0 + 9u, col, mine, o9, query_sum[9]);
    store_query(batch, q0 + 10u, col, mine, o10, query_sum[10]);
    store_query(batch, q0 + 11u, col, mine, o11, query_sum[11]);
    store_query(batch, q0 + 12u, col, mine, o12, query_sum[12]);
    store_query(batch, q0 + 13u, col, mine, o13, query_sum[13]);
    store_query(batch, q0 + 14u, col, mine, o14, query_sum[14]);
    store_query(batch, q0 + 15u, col, mine, o15, query_sum[15]);
}

// The fusion's grouped attention (attention.wgsl's grouped_attention: each query over its own group of keys) with
// the head dim split across a subgroup, as llama.cpp's Vulkan flash attention splits it: lane l holds columns
// 4l..+3 of the query, each key's score is the subgroup's sum of the lanes' partial dot products, and the online
// softmax runs on every lane alike. A subgroup per (query, head), the first gp.sg_blocks of a workgroup's. Needs
// head_dim % 4 == 0 and head_dim <= 4 x the smallest subgroup. 1-D dispatch over ceil(n / sg_blocks), folded.
@compute @workgroup_size(64)
fn grouped_attention_subgroup(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                              @builtin(subgroup_id) sg: u32, @builtin(subgroup_size) sg_size: u32,
                              @builtin(subgroup_invocation_id) lane: u32) {
    // No return anywhere (see attention_subgroup; on lavapipe one even after the loop lost other subgroups'
    // outputs): a subgroup past the work computes the last (query, head) again and stores nothing.
    let i = (wid.y * nwg.x + wid.x) * gp.sg_blocks + sg;
    let live = sg < gp.sg_blocks && i < gp.n;
    let item = min(i, gp.n - 1u);
    let head = item % gp.heads;
    let g = item / gp.heads;
    let col = head * gp.head_dim + 4u * lane;
    let mine = 4u * lane < gp.head_dim;
    var query = vec4<f32>(0.0);
    if (mine) {
        for (var u = 0u; u < 4u; u++) { query[u] = f32(gq[g * gp.d + col + u]) * gp.scale; }
    }
    var acc = vec4<f32>(0.0);
    var l = 0.0;
    var m = NEG_BIG;
    for (var s = 0u; s < gp.keys; s++) {
        let at = (g * gp.keys + s) * gp.d + col;
        var key = vec4<f32>(0.0);
        var value = vec4<f32>(0.0);
        if (mine) {
            for (var u = 0u; u < 4u; u++) {
                key[u] = f32(gk[at + u]);
                value[u] = f32(gv[at + u]);
            }
        }
        // The lanes' sum as a butterfly of shuffles: Mesa 22.3's lavapipe summed only 8 of 16 lanes in the
        // subgroupAdd that stood here (25.0 sums all 16).
        var score = dot(query, key);
        for (var offset = 1u; offset < sg_size; offset *= 2u) { score += subgroupShuffleXor(score, offset); }
        let m_new = max(m, score);
        let correction = exp(m - m_new);
        let w = exp(score - m_new);
        acc = acc * correction + w * value;
        l = l * correction + w;
        m = m_new;
    }
    if (live && mine) {
        for (var u = 0u; u < 4u; u++) { go[g * gp.d + col + u] = S(acc[u] / l); }
    }
}
