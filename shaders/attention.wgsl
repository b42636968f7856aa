// Fused multi-head attention with an online softmax (flash-attention style, one pass over the keys), and the
// patch-grouped attention of the dual-resolution fusion. The keys may come in two segments (k, v then k2, v2),
// read as one concatenated sequence.
//
// Rows whose keys are all masked (-inf) produce zeros, as the CPU backend's softmax does.

const MAX_HEAD_DIM: u32 = 128u; // src/graph/mod.rs MAX_HEAD_DIM
const BLOCK_Q: u32 = 8u;        // queries of one head per workgroup
const MAX_BLOCK_K: u32 = 64u;   // keys per tile: 64 up to head dim 32, 32 up to 64, 16 up to 128 (key_tile)
const COLS: u32 = 16u;          // threads that share one query's output row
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
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}
@group(0) @binding(0) var<uniform> p: AttentionParams;
@group(0) @binding(1) var<storage, read_write> q: array<S>;    // [batch, lq, d]
@group(0) @binding(2) var<storage, read_write> k: array<S>;    // [batch, lk, d]
@group(0) @binding(3) var<storage, read_write> v: array<S>;    // [batch, lk, d]
@group(0) @binding(4) var<storage, read_write> mask: array<S>; // [(batch,) (heads,) lq, lk] (dummy if none)
@group(0) @binding(5) var<storage, read_write> o: array<S>;    // [batch, lq, d]
@group(0) @binding(6) var<storage, read_write> k2: array<S>;   // [batch, lk - lk1, d] (dummy if lk == lk1)
@group(0) @binding(7) var<storage, read_write> v2: array<S>;   // [batch, lk - lk1, d]

// Rows of the tiles are head_dim + 1 floats apart, so the threads of a score (one query, 16 keys) read different
// banks. 14.4 KiB in all, under WebGPU's default 16 KiB.
var<workgroup> tile_q: array<f32, 1032>;   // [BLOCK_Q][MAX_HEAD_DIM + 1], pre-scaled
var<workgroup> tile_kv: array<f32, 2112>;  // [key_tile][head_dim + 1]: a tile's keys, then its values
var<workgroup> weights: array<f32, 512>;   // [BLOCK_Q][MAX_BLOCK_K]: scores, then softmax weights
var<workgroup> row_max: array<f32, 8>;     // running max of each query's scores
var<workgroup> row_sum: array<f32, 8>;     // running sum of its weights
var<workgroup> row_rescale: array<f32, 8>; // this tile's correction of the accumulators

// Element j of key (or value) `key` of this head: the two key segments read as one sequence.
fn load_kv(batch: u32, key: u32, col: u32, values: bool) -> f32 {
    // Branches, not select(): select reads both of its operands, so every tile load would read keys and values.
    if (key < p.lk1) {
        let i = (batch * p.lk1 + key) * p.d + col;
        if (values) { return f32(v[i]); }
        return f32(k[i]);
    }
    if (key < p.lk) {
        let i = (batch * (p.lk - p.lk1) + key - p.lk1) * p.d + col;
        if (values) { return f32(v2[i]); }
        return f32(k2[i]);
    }
    return 0.0;
}

// Keys per tile for a head dim: as many as the key tile holds (16 to 64), so that short heads (a ViT's 16 to 64
// dims, TinyViT's 32) pass their keys in fewer tiles, each barrier shared by more work.
fn key_tile(hd: u32) -> u32 {
    if (hd <= 32u) { return 64u; }
    if (hd <= 64u) { return 32u; }
    return 16u;
}

// FlashAttention-2's split for one workgroup: BLOCK_Q queries of one head against tiles of key_tile(head_dim) keys,
// with the online softmax. The head dim is spread over threads instead of held in per-thread arrays sized to the
// maximum: a score is one thread's dot product over the tiles in workgroup memory (each of the 128 threads takes
// one query and every 16th key of the tile: 1, 2 or 4 scores), and each query's output row is split over COLS
// threads, each accumulating at most MAX_HEAD_DIM / COLS = 8 columns. Per tile: load the keys; scores; softmax
// bookkeeping (one thread per query) while the values load over the keys; accumulate.
// Dispatch (ceil(lq / BLOCK_Q), heads, batch).
@compute @workgroup_size(128)
fn attention(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let head = wid.y;
    let batch = wid.z;
    let q0 = wid.x * BLOCK_Q;
    let hd = p.head_dim;
    let ld = hd + 1u;
    let col0 = head * hd;
    for (var e = lid; e < BLOCK_Q * hd; e += 128u) {
        let row = q0 + e / hd;
        let x = select(0.0, f32(q[(batch * p.lq + row) * p.d + col0 + e % hd]), row < p.lq);
        tile_q[(e / hd) * ld + e % hd] = x * p.scale;
    }
    if (lid < BLOCK_Q) {
        row_max[lid] = NEG_BIG;
        row_sum[lid] = 0.0;
    }
    let bk = key_tile(hd);
    // Thread roles: scores (sq, sk + 16 j) of the tile; output row `oq`, columns oc, oc + COLS, ...
    let sq = lid / 16u;
    let sk = lid % 16u;
    let oq = lid / COLS;
    let oc = lid % COLS;
    // The thread's (at most 8) output columns oc, oc + 16, ..., as named registers.
    var a0 = 0.0;
    var a1 = 0.0;
    var a2 = 0.0;
    var a3 = 0.0;
    var a4 = 0.0;
    var a5 = 0.0;
    var a6 = 0.0;
    var a7 = 0.0;
    let score_row = min(q0 + sq, p.lq - 1u); // a row past lq scores as the last, and is never stored
    for (var t0 = 0u; t0 < p.lk; t0 += bk) {
        for (var e = lid; e < bk * hd; e += 128u) {
            tile_kv[(e / hd) * ld + e % hd] = load_kv(batch, t0 + e / hd, col0 + e % hd, false);
        }
        workgroupBarrier();
        for (var kk = sk; kk < bk; kk += 16u) {
            let key = t0 + kk;
            var s = NEG_BIG;
            if (key < p.lk) {
                var dot = 0.0;
                for (var j = 0u; j < hd; j++) { dot += tile_q[sq * ld + j] * tile_kv[kk * ld + j]; }
                if (p.has_mask == 1u) {
                    dot += f32(mask[batch * p.mask_batch_stride + head * p.mask_head_stride + score_row * p.lk + key]);
                }
                s = max(dot, NEG_BIG); // -inf from the mask stays finite, so exp() below gives 0, not NaN
            }
            weights[sq * MAX_BLOCK_K + kk] = s;
        }
        workgroupBarrier();
        for (var e = lid; e < bk * hd; e += 128u) {
            tile_kv[(e / hd) * ld + e % hd] = load_kv(batch, t0 + e / hd, col0 + e % hd, true);
        }
        if (lid < BLOCK_Q) {
            let m_old = row_max[lid];
            var m_new = m_old;
            for (var kk = 0u; kk < bk; kk++) { m_new = max(m_new, weights[lid * MAX_BLOCK_K + kk]); }
            var sum = 0.0;
            for (var kk = 0u; kk < bk; kk++) {
                let sc = weights[lid * MAX_BLOCK_K + kk];
                let w = select(exp(sc - m_new), 0.0, sc <= NEG_BIG);
                weights[lid * MAX_BLOCK_K + kk] = w;
                sum += w;
            }
            let correction = exp(m_old - m_new);
            row_rescale[lid] = correction;
            row_sum[lid] = row_sum[lid] * correction + sum;
            row_max[lid] = m_new;
        }
        workgroupBarrier();
        let correction = row_rescale[oq];
        a0 = accumulate(a0, correction, oq, oc, hd, ld, bk);
        a1 = accumulate(a1, correction, oq, oc + COLS, hd, ld, bk);
        a2 = accumulate(a2, correction, oq, oc + 2u * COLS, hd, ld, bk);
        a3 = accumulate(a3, correction, oq, oc + 3u * COLS, hd, ld, bk);
        a4 = accumulate(a4, correction, oq, oc + 4u * COLS, hd, ld, bk);
        a5 = accumulate(a5, correction, oq, oc + 5u * COLS, hd, ld, bk);
        a6 = accumulate(a6, correction, oq, oc + 6u * COLS, hd, ld, bk);
        a7 = accumulate(a7, correction, oq, oc + 7u * COLS, hd, ld, bk);
        workgroupBarrier();
    }
    let row = q0 + oq;
    if (row < p.lq) {
        let l = row_sum[oq];
        let inv = select(1.0 / l, 0.0, l == 0.0);
        let out = (batch * p.lq + row) * p.d + col0 + oc;
        store_column(out, 0u, a0 * inv, oc, hd);
        store_column(out, 1u, a1 * inv, oc, hd);
        store_column(out, 2u, a2 * inv, oc, hd);
        store_column(out, 3u, a3 * inv, oc, hd);
        store_column(out, 4u, a4 * inv, oc, hd);
        store_column(out, 5u, a5 * inv, oc, hd);
        store_column(out, 6u, a6 * inv, oc, hd);
        store_column(out, 7u, a7 * inv, oc, hd);
    }
}

// One output column c of query oq: the old sum rescaled, plus this tile's bk weights times its values.
fn accumulate(a: f32, correction: f32, oq: u32, c: u32, hd: u32, ld: u32, bk: u32) -> f32 {
    if (c >= hd) { return 0.0; }
    var acc = a * correction;
    for (var kk = 0u; kk < bk; kk++) { acc += weights[oq * MAX_BLOCK_K + kk] * tile_kv[kk * ld + c]; }
    return acc;
}

fn store_column(out: u32, j: u32, value: f32, oc: u32, hd: u32) {
    if (oc + j * COLS < hd) { o[out + j * COLS] = S(value); }
}

struct GroupedParams {
    n: u32,          // workgroups = batch * groups * heads
    heads: u32,
    keys: u32,       // S = M * M keys per group
    d: u32,
    head_dim: u32,
    scale: f32,
    _pad0: u32,
    _pad1: u32,
}
@group(0) @binding(0) var<uniform> gp: GroupedParams;
@group(0) @binding(1) var<storage, read_write> gq: array<S>; // [batch * groups, d]
@group(0) @binding(2) var<storage, read_write> gk: array<S>; // [batch * groups, keys, d]
@group(0) @binding(3) var<storage, read_write> gv: array<S>; // [batch * groups, keys, d]
@group(0) @binding(4) var<storage, read_write> go: array<S>; // [batch * groups, d]

const GROUP_WG: u32 = 64u;
var<workgroup> g_query: array<f32, 128>;   // [MAX_HEAD_DIM], pre-scaled
var<workgroup> g_weight: array<f32, 64>;   // one chunk of GROUP_WG keys: scores, then weights
var<workgroup> g_stats: array<f32, 2>;     // running max, this chunk's correction

// One workgroup of 64 threads per (query, head), over the query's own group of keys in chunks of 64: a thread
// scores one key of the chunk, one thread does the online softmax's bookkeeping, then each thread accumulates
// its columns (c and c + 64) of the output. 1-D dispatch, folded past 65535.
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
    if (lid == 0u) { g_stats[0] = NEG_BIG; }
    var acc0 = 0.0;
    var acc1 = 0.0;
    var l = 0.0;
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
        g_weight[lid] = score;
        workgroupBarrier();
        if (lid == 0u) {
            let m_old = g_stats[0];
            var m_new = m_old;
            for (var kk = 0u; kk < GROUP_WG; kk++) { m_new = max(m_new, g_weight[kk]); }
            for (var kk = 0u; kk < GROUP_WG; kk++) {
                let sc = g_weight[kk];
                g_weight[kk] = select(exp(sc - m_new), 0.0, sc <= NEG_BIG);
            }
            g_stats[0] = m_new;
            g_stats[1] = exp(m_old - m_new);
        }
        workgroupBarrier();
        let correction = g_stats[1];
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
