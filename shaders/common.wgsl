// Prepended to every kernel file in shaders/ (WGSL has no includes), by the runtime and by the naga test, after
// the storage precision's header (src/backend/gpu/kernels.rs): `alias S = f32;` or `enable f16; alias S = f16;`.
//
// Conventions of all kernels:
// - Tensors are stored as S (`array<S>`, `array<vec4<S>>`) and computed in f32: every read is wrapped in
//   `f32(...)` and every write in `S(...)`, so that no abstract literal silently makes an accumulator f16.
//   Uniform params and workgroup tiles are f32 at both precisions.
// - Every storage binding is read_write, inputs included: intermediates live in shared arena buffers, and wgpu
//   forbids using one buffer both read-only and read-write in one dispatch.
// - Bindings are tensor ranges, so index 0 is the tensor's first element; binding 0 is the kernel's uniform params.
// - 1-D kernels use 256 threads and fold into 2-D past 65535 workgroups: the linear workgroup index is
//   wid.y * num_workgroups.x + wid.x.

const WG: u32 = 256u;

// Activation codes, as `Activation` in src/graph/mod.rs; 0 scales by `factor`.
fn activate(x: f32, act: u32, factor: f32) -> f32 {
    switch act {
        case 1u: { return 0.5 * x * (1.0 + erf(x * 0.70710678118654752)); }
        case 2u: {
            let z = 0.7978845608028654 * (x + 0.044715 * x * x * x);
            return 0.5 * x * (1.0 + tanh(clamp(z, -15.0, 15.0)));
        }
        case 3u: { return x / (1.0 + exp(-1.702 * x)); }
        case 4u: { return x / (1.0 + exp(-x)); }
        case 5u: {
            let sp = select(log(1.0 + exp(x)), x, x > 20.0);
            return x * tanh(clamp(sp, -15.0, 15.0));
        }
        case 6u: { return max(x, 0.0); }
        default: { return x * factor; }
    }
}

// `activate` on four values (factor 1): the vec4 epilogues'.
fn activate4(x: vec4<f32>, act: u32) -> vec4<f32> {
    return vec4<f32>(activate(x.x, act, 1.0), activate(x.y, act, 1.0), activate(x.z, act, 1.0),
                     activate(x.w, act, 1.0));
}

// Abramowitz & Stegun 7.1.28, absolute error below 3e-7 (WGSL has no erf; the CPU backend uses the same formula).
fn erf(x: f32) -> f32 {
    let a = abs(x);
    let p = 1.0 + a * (0.07052308 + a * (0.04228201 + a * (0.009270527 + a * (0.0001520143 + a * (0.0002765672 + a * 0.0000430638)))));
    let p2 = p * p;
    let p4 = p2 * p2;
    let p8 = p4 * p4;
    let y = 1.0 - 1.0 / (p8 * p8);
    return select(-y, y, x >= 0.0);
}
