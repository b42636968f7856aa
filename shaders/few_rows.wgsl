// Few-row linear, for the action head's 16 queries (llama.cpp's mul_mat_vec design for small batches):
// y [M, N] = act(x [M, K] W^T + b) (+ r) for M <= 16 and K % 4 == 0. matmul.wgsl's 64 x 64 tiles would leave three
// quarters of their rows empty here and give a 512-wide layer only 8 workgroups to fill the GPU with. Instead one
// workgroup of 64 threads computes two output columns for all M rows: its threads split K in vec4 steps, each keeping
// the 16 x 2 partial sums in eight vec4 registers, and the entry point adds those across the workgroup. That entry
// is in the reduction file assembled after this one (src/backend/gpu/kernels.rs): reduce_subgroup.wgsl where the
// adapter has subgroups, reduce_workgroup.wgsl (through workgroup memory) elsewhere. Each weight row is read once,
// coalesced; x (M x K) is read by every workgroup, from cache. Dispatch: ceil(N / 2) workgroups, folded past 65535.

const FR_THREADS: u32 = 64u;

// The same layout as matmul.wgsl's params (the host builds both alike); batch, strides and trans_b are unused here.
struct MatmulParams {
    m: u32,
    n: u32,
    k: u32,
    batch: u32,
    a_batch_stride: u32,
    b_batch_stride: u32,
    trans_b: u32,
    bias_mode: u32,       // 0 none, 1 one per column
    act: u32,             // activation code (common.wgsl)
    residual: u32,        // 1: add r after the activation
    _pad1: u32,
    _pad2: u32,
}
@group(0) @binding(0) var<uniform> p: MatmulParams;
@group(0) @binding(1) var<storage, read_write> x4: array<vec4<S>>; // [M, K]
@group(0) @binding(2) var<storage, read_write> w4: array<vec4<S>>; // [N, K]
@group(0) @binding(3) var<storage, read_write> bias: array<S>;     // [N] (a dummy when bias_mode 0)
@group(0) @binding(4) var<storage, read_write> y: array<S>;        // [M, N]
@group(0) @binding(5) var<storage, read_write> res: array<S>;      // [M, N] (a dummy unless residual)

// One thread's partial sums: column a (the workgroup's first) in a0..a3, column b in b0..b3, rows 4q..4q+3 in
// vector q. Named registers, as in matmul.wgsl.
struct Partials {
    a0: vec4<f32>, a1: vec4<f32>, a2: vec4<f32>, a3: vec4<f32>,
    b0: vec4<f32>, b1: vec4<f32>, b2: vec4<f32>, b3: vec4<f32>,
}

fn partial(s: Partials, j: u32) -> vec4<f32> {
    switch j {
        case 0u: { return s.a0; }
        case 1u: { return s.a1; }
        case 2u: { return s.a2; }
        case 3u: { return s.a3; }
        case 4u: { return s.b0; }
        case 5u: { return s.b1; }
        case 6u: { return s.b2; }
        default: { return s.b3; }
    }
}

// Rows r0..r0+3 of x at vec4 kv as the columns of a matrix (zero past M), so that `w * rows` is their four dot
// products with w.
fn rows4(r0: u32, kv: u32, kvn: u32) -> mat4x4<f32> {
    var m = mat4x4<f32>();
    for (var i = 0u; i < 4u; i++) {
        if (r0 + i < p.m) { m[i] = vec4<f32>(x4[(r0 + i) * kvn + kv]); }
    }
    return m;
}

fn weight4(col: u32, kv: u32, kvn: u32) -> vec4<f32> {
    if (col >= p.n) { return vec4<f32>(0.0); }
    return vec4<f32>(w4[col * kvn + kv]);
}

// This thread's share of workgroup `wg`'s two columns: every FR_THREADS-th vec4 of K from `lid`.
fn few_rows_partials(wg: u32, lid: u32) -> Partials {
    let kvn = p.k / 4u;
    let col = wg * 2u;
    var s = Partials();
    for (var kv = lid; kv < kvn; kv += FR_THREADS) {
        let wa = weight4(col, kv, kvn);
        let wb = weight4(col + 1u, kv, kvn);
        let m0 = rows4(0u, kv, kvn);
        s.a0 += wa * m0;
        s.b0 += wb * m0;
        if (p.m > 4u) {
            let m1 = rows4(4u, kv, kvn);
            s.a1 += wa * m1;
            s.b1 += wb * m1;
        }
        if (p.m > 8u) {
            let m2 = rows4(8u, kv, kvn);
            s.a2 += wa * m2;
            s.b2 += wb * m2;
        }
        if (p.m > 12u) {
            let m3 = rows4(12u, kv, kvn);
            s.a3 += wa * m3;
            s.b3 += wb * m3;
        }
    }
    return s;
}

// Where the reduction puts its partial vectors: accumulator j of contributor g (a thread, or a subgroup's sum) at
// j * FR_THREADS + g, for `few_rows_finish`.
var<workgroup> fr_part: array<vec4<f32>, 512>;

// After the reduction's barrier: 32 threads each add one (column, row) sum over the `contributors` entries of
// fr_part, and store it.
fn few_rows_finish(wg: u32, lid: u32, contributors: u32) {
    if (lid >= 32u) { return; }
    let j = lid / 4u;
    let i = lid % 4u;
    var sum = 0.0;
    for (var g = 0u; g < contributors; g++) { sum += fr_part[j * FR_THREADS + g][i]; }
    few_rows_store(wg, j, i, sum);
}

// Writes the workgroup's sum for accumulator j, component i: column wg * 2 + j / 4, row (j % 4) * 4 + i.
fn few_rows_store(wg: u32, j: u32, i: u32, sum: f32) {
    let col = wg * 2u + j / 4u;
    let row = (j % 4u) * 4u + i;
    if (col >= p.n || row >= p.m) { return; }
    var v = sum;
    if (p.bias_mode == 1u) { v += f32(bias[col]); }
    if (p.act != 0u) { v = activate(v, p.act, 1.0); }
    let at = row * p.n + col;
    if (p.residual == 1u) { v += f32(res[at]); }
    y[at] = S(v);
}
