// The 16 vec4 accumulators a thread of the matmul kernels keeps, prepended to matmul.wgsl and part of
// attention.wgsl's subgroup kernel: named registers, so no compiler has to unroll a loop or promote an indexed array
// to keep them out of memory. matmul.wgsl's tiles hold an 8 x 8 block of C in them (the classic SGEMM blocking, as
// in ORT WebGPU's and llama.cpp's matmul tiles): rows ty*4..+3 and half a tile on, by columns tx*4..+3 and half a
// tile on, row i's first four columns in lo{i} and the other four in hi{i}. The subgroup kernels hold 16 rows of
// four columns: row r in lo{r}, row 8 + r in hi{r}.
var<private> lo0: vec4<f32>;
var<private> hi0: vec4<f32>;
var<private> lo1: vec4<f32>;
var<private> hi1: vec4<f32>;
var<private> lo2: vec4<f32>;
var<private> hi2: vec4<f32>;
var<private> lo3: vec4<f32>;
var<private> hi3: vec4<f32>;
var<private> lo4: vec4<f32>;
var<private> hi4: vec4<f32>;
var<private> lo5: vec4<f32>;
var<private> hi5: vec4<f32>;
var<private> lo6: vec4<f32>;
var<private> hi6: vec4<f32>;
var<private> lo7: vec4<f32>;
var<private> hi7: vec4<f32>;

fn clear_block() {
    lo0 = vec4<f32>(0.0);
    hi0 = vec4<f32>(0.0);
    lo1 = vec4<f32>(0.0);
    hi1 = vec4<f32>(0.0);
    lo2 = vec4<f32>(0.0);
    hi2 = vec4<f32>(0.0);
    lo3 = vec4<f32>(0.0);
    hi3 = vec4<f32>(0.0);
    lo4 = vec4<f32>(0.0);
    hi4 = vec4<f32>(0.0);
    lo5 = vec4<f32>(0.0);
    hi5 = vec4<f32>(0.0);
    lo6 = vec4<f32>(0.0);
    hi6 = vec4<f32>(0.0);
    lo7 = vec4<f32>(0.0);
    hi7 = vec4<f32>(0.0);
}

// Row i (0..7) of the thread's block, its first four columns (half 0) or the four half a tile on (half 1).
fn block_acc(i: u32, half: u32) -> vec4<f32> {
    switch i {
        case 0u: { return select(lo0, hi0, half == 1u); }
        case 1u: { return select(lo1, hi1, half == 1u); }
        case 2u: { return select(lo2, hi2, half == 1u); }
        case 3u: { return select(lo3, hi3, half == 1u); }
        case 4u: { return select(lo4, hi4, half == 1u); }
        case 5u: { return select(lo5, hi5, half == 1u); }
        case 6u: { return select(lo6, hi6, half == 1u); }
        default: { return select(lo7, hi7, half == 1u); }
    }
}

