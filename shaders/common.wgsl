// Prepended to every kernel file in shaders/ (WGSL has no includes), by the runtime and by the naga test.
//
// Conventions of all kernels:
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
        default: { return x * factor; }
    }
}

// Abramowitz & Stegun 7.1.26, absolute error below 1.5e-7 (WGSL has no erf; the CPU backend uses the same formula).
fn erf(x: f32) -> f32 {
    let t = 1.0 / (1.0 + 0.3275911 * abs(x));
    let poly = ((((1.061405429 * t - 1.453152027) * t + 1.421413741) * t - 0.284496736) * t + 0.254829592) * t;
    let y = 1.0 - poly * exp(-x * x);
    return select(-y, y, x >= 0.0);
}
