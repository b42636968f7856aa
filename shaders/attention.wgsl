// Fused multi-head attention with an online softmax (flash-attention style, one pass over the keys), and the
// patch-grouped attention of the dual-resolution fusion. The keys may come in two segments (k, v then k2, v2),
// read as one concatenated sequence.
//
// Rows whose keys are all masked (-inf) produce zeros, as the CPU backend's softmax does.

const MAX_HEAD_DIM: u32 = 128u; // src/graph/mod.rs MAX_HEAD_DIM
const KEY_TILE: u32 = 16u;
const NEG_BIG: f32 = -3.4028235e38;

struct AttentionParams {
    lq: u32,
    lk: u32,              // keys in all: lk1 in k / v, then lk - lk1 in k2 / v2
    d: u32,               // heads * head_dim
    head_dim: u32,
    scale: f32,
    has_mask: u32,
    mask_batch_stride: u32, // 0: one [lq, lk] mask for all batches
    lk1: u32,
}
@group(0) @binding(0) var<uniform> p: AttentionParams;
@group(0) @binding(1) var<storage, read_write> q: array<f32>;    // [batch, lq, d]
@group(0) @binding(2) var<storage, read_write> k: array<f32>;    // [batch, lk, d]
@group(0) @binding(3) var<storage, read_write> v: array<f32>;    // [batch, lk, d]
@group(0) @binding(4) var<storage, read_write> mask: array<f32>; // [lq, lk] or [batch, lq, lk] (dummy if none)
@group(0) @binding(5) var<storage, read_write> o: array<f32>;    // [batch, lq, d]
@group(0) @binding(6) var<storage, read_write> k2: array<f32>;   // [batch, lk - lk1, d] (dummy if lk == lk1)
@group(0) @binding(7) var<storage, read_write> v2: array<f32>;   // [batch, lk - lk1, d]

var<workgroup> tile_k: array<f32, 2048>; // [KEY_TILE][MAX_HEAD_DIM]
var<workgroup> tile_v: array<f32, 2048>;

// Dispatch (ceil(lq / 64), heads, batch): 64 threads, one query row each, share tiles of 16 keys of one head.
@compute @workgroup_size(64)
fn attention(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let head = wid.y;
    let batch = wid.z;
    let row = wid.x * 64u + lid;
    let live = row < p.lq;
    let col0 = head * p.head_dim;
    var qv: array<f32, MAX_HEAD_DIM>;
    var acc: array<f32, MAX_HEAD_DIM>;
    for (var j = 0u; j < p.head_dim; j++) {
        qv[j] = select(0.0, q[(batch * p.lq + row) * p.d + col0 + j], live) * p.scale;
        acc[j] = 0.0;
    }
    var m = NEG_BIG;
    var l = 0.0;
    for (var t0 = 0u; t0 < p.lk; t0 += KEY_TILE) {
        // Cooperative load of KEY_TILE keys and values of this head.
        for (var e = lid; e < KEY_TILE * p.head_dim; e += 64u) {
            let kk = e / p.head_dim;
            let j = e % p.head_dim;
            let key = t0 + kk;
            var kv = vec2<f32>(0.0);
            if (key < p.lk1) {
                let src = (batch * p.lk1 + key) * p.d + col0 + j;
                kv = vec2<f32>(k[src], v[src]);
            } else if (key < p.lk) {
                let src = (batch * (p.lk - p.lk1) + key - p.lk1) * p.d + col0 + j;
                kv = vec2<f32>(k2[src], v2[src]);
            }
            tile_k[kk * MAX_HEAD_DIM + j] = kv.x;
            tile_v[kk * MAX_HEAD_DIM + j] = kv.y;
        }
        workgroupBarrier();
        if (live) {
            var s: array<f32, KEY_TILE>;
            var tile_max = NEG_BIG;
            let n_keys = min(KEY_TILE, p.lk - t0);
            for (var kk = 0u; kk < n_keys; kk++) {
                var dot = 0.0;
                for (var j = 0u; j < p.head_dim; j++) { dot += qv[j] * tile_k[kk * MAX_HEAD_DIM + j]; }
                if (p.has_mask == 1u) {
                    dot += mask[batch * p.mask_batch_stride + row * p.lk + t0 + kk];
                }
                dot = max(dot, NEG_BIG); // -inf from the mask stays finite, so exp() below gives 0, not NaN
                s[kk] = dot;
                tile_max = max(tile_max, dot);
            }
            let m_new = max(m, tile_max);
            let correction = exp(m - m_new);
            l *= correction;
            for (var j = 0u; j < p.head_dim; j++) { acc[j] *= correction; }
            for (var kk = 0u; kk < n_keys; kk++) {
                let w = select(exp(s[kk] - m_new), 0.0, s[kk] <= NEG_BIG);
                l += w;
                for (var j = 0u; j < p.head_dim; j++) { acc[j] += w * tile_v[kk * MAX_HEAD_DIM + j]; }
            }
            m = m_new;
        }
        workgroupBarrier();
    }
    if (live) {
        let inv = select(1.0 / l, 0.0, l == 0.0);
        for (var j = 0u; j < p.head_dim; j++) { o[(batch * p.lq + row) * p.d + col0 + j] = acc[j] * inv; }
    }
}

struct GroupedParams {
    n: u32,          // threads = batch * groups * heads
    heads: u32,
    keys: u32,       // S = M * M keys per group
    d: u32,
    head_dim: u32,
    scale: f32,
    _pad0: u32,
    _pad1: u32,
}
@group(0) @binding(0) var<uniform> gp: GroupedParams;
@group(0) @binding(1) var<storage, read_write> gq: array<f32>; // [batch * groups, d]
@group(0) @binding(2) var<storage, read_write> gk: array<f32>; // [batch * groups, keys, d]
@group(0) @binding(3) var<storage, read_write> gv: array<f32>; // [batch * groups, keys, d]
@group(0) @binding(4) var<storage, read_write> go: array<f32>; // [batch * groups, d]

// One thread per (query, head), online softmax over the group's own keys. 1-D dispatch, folded past 65535.
@compute @workgroup_size(256)
fn grouped_attention(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                     @builtin(local_invocation_index) lid: u32) {
    let i = (wid.y * nwg.x + wid.x) * WG + lid;
    if (i >= gp.n) { return; }
    let head = i % gp.heads;
    let g = i / gp.heads;
    let col0 = head * gp.head_dim;
    var acc: array<f32, MAX_HEAD_DIM>;
    for (var j = 0u; j < gp.head_dim; j++) { acc[j] = 0.0; }
    var m = NEG_BIG;
    var l = 0.0;
    for (var s = 0u; s < gp.keys; s++) {
        let kbase = (g * gp.keys + s) * gp.d + col0;
        var dot = 0.0;
        for (var j = 0u; j < gp.head_dim; j++) { dot += gq[g * gp.d + col0 + j] * gk[kbase + j]; }
        dot *= gp.scale;
        let m_new = max(m, dot);
        let correction = exp(m - m_new);
        let w = exp(dot - m_new);
        l = l * correction + w;
        for (var j = 0u; j < gp.head_dim; j++) { acc[j] = acc[j] * correction + w * gv[kbase + j]; }
        m = m_new;
    }
    for (var j = 0u; j < gp.head_dim; j++) { go[g * gp.d + col0 + j] = acc[j] / l; }
}
