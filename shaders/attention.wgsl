// Fused multi-head attention with an online softmax (flash-attention style, one pass over the keys), and the
// patch-grouped attention of the dual-resolution fusion. The keys may come in two segments (k, v then k2, v2),
// read as one concatenated sequence.
//
// Rows whose keys are all masked (-inf) produce zeros, as the CPU backend's softmax does.

const MAX_HEAD_DIM: u32 = 128u; // src/graph/mod.rs MAX_HEAD_DIM
const NEG_BIG: f32 = -3.4028235e38;

struct AttentionParams {
    lq: u32,
    lk: u32,              // keys in all: lk1 in k / v, then lk - lk1 in k2 / v2
    d: u32,               // heads * head_dim
    head_dim: u32,
    scale: f32,
    has_mask: u32,
    mask_batch_stride: u32, // 0: one mask for all batches
    lk1: u32,
    mask_head_stride: u32,  // 0: one mask for all heads
    lane_shift: u32,        // log2 of the lanes of a row: ceil(head_dim / 4) rounded up to a power of two
    splits: u32,            // 1, or (the few-query split) workgroups that share one query tile's keys
    split_keys: u32,        // keys of each split, a multiple of the tile
    sg_blocks: u32,         // attention_subgroup only: the subgroups of a workgroup that take query blocks
    wide: u32,              // attention_subgroup only: 1 for 8 queries a subgroup, two column runs a thread
    // Where q, k and v sit in their rows (graph::AttentionCols): rows q_stride (q) and kv_stride (k, v, k2, v2)
    // wide, the head's d columns from q_col, k_col and v_col. Dense: d, d, 0, 0, 0; one linear's packed q | k | v
    // binds it as q, k and v, read in place.
    q_stride: u32,
    kv_stride: u32,
    q_col: u32,
    k_col: u32,
    v_col: u32,
    _pad: u32,
}
@group(0) @binding(0) var<uniform> p: AttentionParams;
@group(0) @binding(1) var<storage, read_write> q: array<S>;    // [batch, lq, q_stride]
@group(0) @binding(2) var<storage, read_write> k: array<S>;    // [batch, lk, kv_stride]
@group(0) @binding(3) var<storage, read_write> v: array<S>;    // [batch, lk, kv_stride]
@group(0) @binding(4) var<storage, read_write> mask: array<S>; // [(batch,) (heads,) lq, lk] (dummy if none)
@group(0) @binding(5) var<storage, read_write> o: array<S>;    // [batch, lq, d]
@group(0) @binding(6) var<storage, read_write> k2: array<S>;   // [batch, lk - lk1, kv_stride] (dummy if lk == lk1)
@group(0) @binding(7) var<storage, read_write> v2: array<S>;   // [batch, lk - lk1, kv_stride]
// The few-query split's partial results, f32 at every precision: per (batch, head, split) and query row of the
// tile, the unnormalised output row (head_dim), then the row's running max and weight sum (a dummy unless split).
@group(0) @binding(8) var<storage, read_write> partial: array<f32>;

// FlashAttention-2's work split for one workgroup of 128 threads: a tile of T queries of one head against tiles of
// T keys, with the online softmax, where T is 32, 16 or 8 for head dims up to 32, 64 and 128 (one entry point
// each, so that T is a constant the compiler unrolls by). Both products are small register-blocked GEMMs through
// workgroup memory, as a tiled matmul's: rows are stored as vec4s, `lanes` = 2^lane_shift of them (zero past the
// head dim) plus one of padding, so that the threads of a score read different banks. A thread scores up to 4
// queries x 2 keys (6 vec4 loads for 8 dot products) and accumulates up to 2 queries x one vec4 of the output (a
// vec4 and 2 weights loaded for 8 FMAs); no per-thread array is sized to the maximum head dim. Per key tile: load
// the keys; scores; the softmax's bookkeeping while the values load over the keys; accumulate. The bookkeeping
// takes every thread, 128 / T a query: each finds the query's new max from the scoring threads' partial maxes and
// weighs its share of the tile's keys; each accumulating thread sums its query's weights itself.
// 15.4 KiB of workgroup memory at every T, under WebGPU's default 16 KiB. Dispatch (ceil(lq / T), heads, batch).
// With p.splits > 1, the few-query split (flash-decoding's): a head with one tile of queries (the action head's 16)
// and many keys would be one workgroup, so each of wid.x's splits takes `split_keys` of its keys and writes its
// partial rows, and attention_combine merges them. Dispatch (splits, heads, batch).
const TILE_VEC4S: u32 = 288u; // T * (lanes + 1) at most: 32 * 9, 16 * 17, 8 * 33
var<workgroup> tile_q: array<vec4<f32>, TILE_VEC4S>;  // [T][lanes + 1], pre-scaled
var<workgroup> tile_kv: array<vec4<f32>, TILE_VEC4S>; // [T][lanes + 1]: a tile's keys, then its values
var<workgroup> weights: array<f32, 1024>;             // [T][T]: scores, then softmax weights
var<workgroup> part_max: array<f32, 512>;             // [T][16]: each scoring thread's max of a query's scores
var<workgroup> row_max: array<f32, 64>;               // [2][32]: each query's running max, by tile parity
var<workgroup> row_rescale: array<f32, 32>;           // this tile's correction of the accumulators

@compute @workgroup_size(128)
fn attention_32(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    attend(32u, wid, lid);
}

@compute @workgroup_size(128)
fn attention_16(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    attend(16u, wid, lid);
}

@compute @workgroup_size(128)
fn attention_8(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    attend(8u, wid, lid);
}

// Element j of key (or value) `key` of this head: the two key segments read as one sequence; 0 past the keys.
fn load_kv(batch: u32, key: u32, col: u32, values: bool) -> f32 {
    // Branches, not select(): select reads both of its operands, so every tile load would read keys and values.
    let c = col + select(p.k_col, p.v_col, values);
    if (key < p.lk1) {
        let i = (batch * p.lk1 + key) * p.kv_stride + c;
        if (values) { return f32(v[i]); }
        return f32(k[i]);
    }
    if (key < p.lk) {
        let i = (batch * (p.lk - p.lk1) + key - p.lk1) * p.kv_stride + c;
        if (values) { return f32(v2[i]); }
        return f32(k2[i]);
    }
    return 0.0;
}

// Four consecutive columns (from 4 * lane) of row `row` of this head in `src`: the queries (pre-scaled, 0 past lq),
// keys or values (0 past lk); 0 past the head dim.
fn load_vec4(src: u32, batch: u32, row: u32, col0: u32, lane: u32) -> vec4<f32> {
    var x = vec4<f32>(0.0);
    for (var u = 0u; u < 4u; u++) {
        let j = 4u * lane + u;
        if (j < p.head_dim) {
            if (src == 0u) {
                if (row < p.lq) { x[u] = f32(q[(batch * p.lq + row) * p.q_stride + p.q_col + col0 + j]) * p.scale; }
            } else {
                x[u] = load_kv(batch, row, col0 + j, src == 2u);
            }
        }
    }
    return x;
}

// Rows t0 .. t0 + T of this head from `src` (0 queries, 1 keys, 2 values) into `tile`'s layout: T * lanes <= 256
// vec4s, two per thread, with no division.
fn load_tile(src: u32, t: u32, batch: u32, t0: u32, col0: u32, lid: u32) {
    let lanes = 1u << p.lane_shift;
    let ld = lanes + 1u;
    for (var e = lid; e < t * lanes; e += 128u) {
        let row = e >> p.lane_shift;
        let lane = e & (lanes - 1u);
        let x = load_vec4(src, batch, t0 + row, col0, lane);
        if (src == 0u) { tile_q[row * ld + lane] = x; } else { tile_kv[row * ld + lane] = x; }
    }
}

fn attend(t: u32, wid: vec3<u32>, lid: u32) {
    let head = wid.y;
    let batch = wid.z;
    let split = p.splits > 1u;
    let q0 = select(wid.x * t, 0u, split);
    let k_begin = select(0u, wid.x * p.split_keys, split);
    let k_end = select(p.lk, min(p.lk, k_begin + p.split_keys), split);
    let col0 = head * p.head_dim;
    let lanes = 1u << p.lane_shift;
    let ld = lanes + 1u;
    let used = (p.head_dim + 3u) / 4u; // vec4s of a row that hold the head dim
    load_tile(0u, t, batch, q0, col0, lid);
    if (lid < t) { row_max[lid] = NEG_BIG; }
    var parity = 0u; // row_max[parity] holds the running max before this tile, the other half takes it after
    // Scores: queries sq + 8i (i < T / 8) against keys sk and sk + 16 (the second only when T is 32). At T = 8 the
    // threads of sk >= 8 repeat those of sk - 8 and store nothing.
    let sq = lid / 16u;
    let sk = lid % 16u;
    let kr = sk % t;
    let rows = t / 8u;
    let two_keys = t > 16u;
    let parts = min(t, 16u); // scoring threads of a query that hold keys
    // Bookkeeping: query br, keys bpart, bpart + 128 / T, ...
    let per_query = 128u / t;
    let br = lid / per_query;
    let bpart = lid % per_query;
    // Accumulation: queries oq and oq + 128 / lanes (when that is inside the tile), lane `oc` of the output row.
    let oc = lid & (lanes - 1u);
    let oq = lid >> p.lane_shift;
    let oq2 = oq + (128u >> p.lane_shift);
    var acc0 = vec4<f32>(0.0);
    var acc1 = vec4<f32>(0.0);
    var l0 = 0.0; // the weight sums of queries oq and oq2
    var l1 = 0.0;
    for (var t0 = k_begin; t0 < k_end; t0 += t) {
        load_tile(1u, t, batch, t0, col0, lid);
        workgroupBarrier();
        var s = array<f32, 8>(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0); // [i][key]: query sq + 8i, key sk (+ 16)
        for (var c = 0u; c < used; c++) {
            let k0 = tile_kv[kr * ld + c];
            var k1 = vec4<f32>(0.0);
            if (two_keys) { k1 = tile_kv[(kr + 16u) * ld + c]; }
            for (var i = 0u; i < rows; i++) {
                let qv = tile_q[(sq + 8u * i) * ld + c];
                s[2u * i] += dot(qv, k0);
                if (two_keys) { s[2u * i + 1u] += dot(qv, k1); }
            }
        }
        for (var i = 0u; i < rows; i++) {
            var most = NEG_BIG;
            for (var j = 0u; j < select(1u, 2u, two_keys); j++) {
                let kk = sk + 16u * j;
                let key = t0 + kk;
                let row = sq + 8u * i;
                var score = NEG_BIG;
                if (key < p.lk) {
                    var x = s[2u * i + j];
                    if (p.has_mask == 1u) {
                        let mrow = min(q0 + row, p.lq - 1u); // a row past lq scores as the last, never stored
                        x += f32(mask[batch * p.mask_batch_stride + head * p.mask_head_stride + mrow * p.lk + key]);
                    }
                    score = max(x, NEG_BIG); // -inf from the mask stays finite, so exp() below gives 0, not NaN
                }
                if (kk < t) { weights[row * t + kk] = score; }
                most = max(most, score);
            }
            if (sk < parts) { part_max[(sq + 8u * i) * 16u + sk] = most; }
        }
        workgroupBarrier();
        load_tile(2u, t, batch, t0, col0, lid);
        let m_old = row_max[parity * 32u + br];
        var m_new = m_old;
        for (var j = 0u; j < parts; j++) { m_new = max(m_new, part_max[br * 16u + j]); }
        for (var kk = bpart; kk < t; kk += per_query) {
            let sc = weights[br * t + kk];
            weights[br * t + kk] = select(exp(sc - m_new), 0.0, sc <= NEG_BIG);
        }
        if (bpart == 0u) {
            row_rescale[br] = exp(m_old - m_new);
            row_max[(1u - parity) * 32u + br] = m_new;
        }
        parity = 1u - parity;
        workgroupBarrier();
        if (oq < t) {
            let second = oq2 < t; // the same for every thread: 128 / lanes rows or fewer make the tile
            acc0 *= row_rescale[oq];
            l0 *= row_rescale[oq];
            if (second) {
                acc1 *= row_rescale[oq2];
                l1 *= row_rescale[oq2];
            }
            for (var kk = 0u; kk < t; kk++) {
                let vv = tile_kv[kk * ld + oc];
                let w0 = weights[oq * t + kk];
                acc0 += w0 * vv;
                l0 += w0;
                if (second) {
                    let w1 = weights[oq2 * t + kk];
                    acc1 += w1 * vv;
                    l1 += w1;
                }
            }
        }
        workgroupBarrier();
    }
    if (split) {
        store_partial(wid, oq, acc0, l0, parity, oc, t);
        store_partial(wid, oq2, acc1, l1, parity, oc, t);
    } else {
        store_row(batch, q0, oq, acc0, l0, col0, oc, t);
        store_row(batch, q0, oq2, acc1, l1, col0, oc, t);
    }
}

// Lane `oc` of the output row of tile row `r`, normalised by the row's weight sum; rows whose keys were all
// masked have none, and store zeros. Nothing for a row past the tile or past lq.
fn store_row(batch: u32, q0: u32, r: u32, acc: vec4<f32>, l: f32, col0: u32, oc: u32, t: u32) {
    let row = q0 + r;
    if (r >= t || row >= p.lq) { return; }
    let inv = select(1.0 / l, 0.0, l == 0.0);
    for (var u = 0u; u < 4u; u++) {
        let j = 4u * oc + u;
        if (j < p.head_dim) { o[(batch * p.lq + row) * p.d + col0 + j] = S(acc[u] * inv); }
    }
}

// Tile row r of split wid.x's partial result: lane oc of the unnormalised output row, and (lane 0) the row's max and
// weight sum. Nothing for a row past the tile or past lq.
fn store_partial(wid: vec3<u32>, r: u32, acc: vec4<f32>, l: f32, parity: u32, oc: u32, t: u32) {
    if (r >= t || r >= p.lq) { return; }
    let stride = p.head_dim + 2u;
    let at = ((((wid.z * p.d / p.head_dim + wid.y) * p.splits + wid.x) * t) + r) * stride;
    for (var u = 0u; u < 4u; u++) {
        let j = 4u * oc + u;
        if (j < p.head_dim) { partial[at + j] = acc[u]; }
    }
    if (oc == 0u) {
        partial[at + p.head_dim] = row_max[parity * 32u + r];
        partial[at + p.head_dim + 1u] = l;
    }
}

struct CombineParams {
    n: u32,        // outputs: batch * lq * d
    lq: u32,
    d: u32,
    head_dim: u32,
    splits: u32,
    tile: u32,     // query rows of each split's partial result
    _pad0: u32,
    _pad1: u32,
}
@group(0) @binding(0) var<uniform> cp: CombineParams;
@group(0) @binding(1) var<storage, read_write> c_partial: array<f32>; // the splits' partial results
@group(0) @binding(2) var<storage, read_write> c_out: array<S>;       // [batch, lq, d]

// The few-query split's merge, one output a thread: each split's row rescaled by exp(its max - the overall max),
// summed, and divided by the rescaled weight sums; a row whose keys were all masked has none, and stores zero.
// 1-D dispatch, folded past 65535.
@compute @workgroup_size(256)
fn attention_combine(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                     @builtin(local_invocation_index) lid: u32) {
    let i = (wid.y * nwg.x + wid.x) * WG + lid;
    if (i >= cp.n) { return; }
    let col = i % cp.d;
    let row = (i / cp.d) % cp.lq;
    let batch = i / (cp.d * cp.lq);
    let head = col / cp.head_dim;
    let j = col % cp.head_dim;
    let stride = cp.head_dim + 2u;
    let first = ((batch * (cp.d / cp.head_dim) + head) * cp.splits) * cp.tile + row;
    var m = NEG_BIG;
    for (var s = 0u; s < cp.splits; s++) { m = max(m, c_partial[(first + s * cp.tile) * stride + cp.head_dim]); }
    var sum = 0.0;
    var acc = 0.0;
    for (var s = 0u; s < cp.splits; s++) {
        let at = (first + s * cp.tile) * stride;
        let scale = exp(c_partial[at + cp.head_dim] - m);
        sum += c_partial[at + cp.head_dim + 1u] * scale;
        acc += c_partial[at + j] * scale;
    }
    c_out[i] = S(select(acc / sum, 0.0, sum == 0.0));
}

struct GroupedParams {
    n: u32,          // workgroups = batch * groups * heads
    heads: u32,
    keys: u32,       // S = M * M keys per group
    d: u32,
    head_dim: u32,
    scale: f32,
    sg_blocks: u32,  // grouped_attention_subgroup only: the subgroups of a workgroup that take a (query, head)
    _pad1: u32,
}
@group(0) @binding(0) var<uniform> gp: GroupedParams;
@group(0) @binding(1) var<storage, read_write> gq: array<S>; // [batch * groups, d]
@group(0) @binding(2) var<storage, read_write> gk: array<S>; // [batch * groups, keys, d]
@group(0) @binding(3) var<storage, read_write> gv: array<S>; // [batch * groups, keys, d]
@group(0) @binding(4) var<storage, read_write> go: array<S>; // [batch * groups, d]

const GROUP_WG: u32 = 64u;
var<workgroup> g_query: array<f32, 128>;   // [MAX_HEAD_DIM], pre-scaled
var<workgroup> g_score: array<f32, 64>;    // one chunk of GROUP_WG keys' scores
var<workgroup> g_weight: array<f32, 64>;   // and their weights

// One workgroup of 64 threads per (query, head), over the query's own group of keys in chunks of 64: a thread
// scores one key of the chunk; every thread then finds the chunk's new max itself (the same reads for all) and
// weighs its own key, so no thread walks the chunk alone; then each thread accumulates its columns (c and c + 64)
// of the output and the weight sum. 1-D dispatch, folded past 65535.
@compute @workgroup_size(64)
fn grouped_attention(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                     @builtin(local_invocation_index) lid: u32) {
    let i = wid.y * nwg.x + wid.x;
    // i is the same for the whole workgroup, so returning keeps the barriers below in uniform control flow.
    if (i >= gp.n) { return; }
    let head = i % gp.heads;
    let g = i / gp.heads;
    let hd = gp.head_dim;
    let col0 = head * hd;
    for (var j = lid; j < hd; j += GROUP_WG) { g_query[j] = f32(gq[g * gp.d + col0 + j]) * gp.scale; }
    var acc0 = 0.0;
    var acc1 = 0.0;
    var l = 0.0;
    var m = NEG_BIG;
    workgroupBarrier();
    for (var s0 = 0u; s0 < gp.keys; s0 += GROUP_WG) {
        let s = s0 + lid;
        var score = NEG_BIG;
        if (s < gp.keys) {
            let kbase = (g * gp.keys + s) * gp.d + col0;
            var dot = 0.0;
            for (var j = 0u; j < hd; j++) { dot += g_query[j] * f32(gk[kbase + j]); }
            score = dot;
        }
        g_score[lid] = score;
        workgroupBarrier();
        var m_new = m;
        for (var kk = 0u; kk < GROUP_WG; kk++) { m_new = max(m_new, g_score[kk]); }
        g_weight[lid] = select(exp(score - m_new), 0.0, score <= NEG_BIG);
        let correction = exp(m - m_new);
        m = m_new;
        workgroupBarrier();
        acc0 *= correction;
        acc1 *= correction;
        l *= correction;
        let n_keys = min(GROUP_WG, gp.keys - s0);
        for (var kk = 0u; kk < n_keys; kk++) {
            let w = g_weight[kk];
            let vbase = (g * gp.keys + s0 + kk) * gp.d + col0;
            l += w;
            if (lid < hd) { acc0 += w * f32(gv[vbase + lid]); }
            if (lid + GROUP_WG < hd) { acc1 += w * f32(gv[vbase + lid + GROUP_WG]); }
        }
        workgroupBarrier();
    }
    if (lid < hd) { go[g * gp.d + col0 + lid] = S(acc0 / l); }
    if (lid + GROUP_WG < hd) { go[g * gp.d + col0 + lid + GROUP_WG] = S(acc1 / l); }
}
