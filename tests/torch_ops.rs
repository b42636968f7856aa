//! The CPU backend (and the GPU through it) against PyTorch: tests/fixtures/ops.safetensors holds inputs and
//! torch.nn.functional's outputs, written by tools/fixtures/gen_op_fixtures.py. Relative L2 error at most 1e-5 on the
//! CPU and 1e-4 on the GPU.

mod common;

use imitdiff::graph::{Activation, Graph, Sinusoidal, TensorId};
use imitdiff::tensor::Tensor;
use imitdiff::Result;
use safetensors::SafeTensors;

struct Fixture {
    bytes: Vec<u8>,
}

impl Fixture {
    fn load() -> Fixture {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/ops.safetensors");
        Fixture {
            bytes: std::fs::read(path).expect("tests/fixtures/ops.safetensors (run tools/fixtures/gen_op_fixtures.py)"),
        }
    }
    fn get(&self, name: &str) -> Tensor {
        let st = SafeTensors::deserialize(&self.bytes).unwrap();
        let view = st.tensor(name).unwrap_or_else(|_| panic!("fixture has no tensor {name}"));
        assert_eq!(view.dtype(), safetensors::Dtype::F32);
        let data = view.data().chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
        Tensor::new(view.shape().to_vec(), data).unwrap()
    }
}

/// Runs `build` on the case's tensors: `inp` declares a fixture tensor as a graph input.
fn check(
    fx: &Fixture,
    case: &str,
    build: impl FnOnce(&mut Graph, &mut dyn FnMut(&mut Graph, &str) -> TensorId) -> Result<TensorId>,
) {
    let mut g = Graph::new();
    let mut inputs = Vec::new();
    let mut inp = |g: &mut Graph, name: &str| {
        let t = fx.get(&format!("{case}.{name}"));
        let id = g.input(name, t.shape.clone()).unwrap();
        inputs.push(t);
        id
    };
    let out = build(&mut g, &mut inp).unwrap();
    g.output(out);
    let want = fx.get(&format!("{case}.out"));
    common::check_against_reference(case, g, &inputs, &[&want], 1e-5, 1e-4);
}

#[test]
fn linear_with_each_activation_matches_torch() {
    let fx = Fixture::load();
    for (case, act) in [
        ("linear_gelu", Activation::GeluErf),
        ("linear_gelu_tanh", Activation::GeluTanh),
        ("linear_quick_gelu", Activation::QuickGelu),
        ("linear_silu", Activation::Silu),
        ("linear_mish", Activation::Mish),
        ("linear_relu", Activation::Relu),
    ] {
        check(&fx, case, |g, inp| {
            let (x, w, b) = (inp(g, "x"), inp(g, "w"), inp(g, "b"));
            g.linear(x, w, Some(b), Some(act))
        });
    }
}

#[test]
fn convolutions_match_torch() {
    let fx = Fixture::load();
    check(&fx, "conv_patchify", |g, inp| {
        let (x, w) = (inp(g, "x"), inp(g, "w"));
        g.conv2d(x, w, None, [16, 16], [0, 0], 1)
    });
    for (case, stride, pad, groups) in [
        ("conv_depthwise", 1, 3, 10),
        ("conv_downsample", 2, 0, 1),
        ("conv_3x3_groups2", 1, 1, 2),
        ("conv_1x1", 1, 0, 1),
    ] {
        check(&fx, case, |g, inp| {
            let (x, w, b) = (inp(g, "x"), inp(g, "w"), inp(g, "b"));
            g.conv2d(x, w, Some(b), [stride, stride], [pad, pad], groups)
        });
    }
}

#[test]
fn transposed_convolutions_match_torch() {
    let fx = Fixture::load();
    for (case, stride, pad, bias) in [
        ("conv_transpose_2x2_s2", [2, 2], [0, 0], true),
        ("conv_transpose_3x3_s2_p1", [2, 2], [1, 1], false),
        ("conv_transpose_4x3_s3x1_p1x2", [3, 1], [1, 2], true),
    ] {
        check(&fx, case, |g, inp| {
            let (x, w) = (inp(g, "x"), inp(g, "w"));
            let b = bias.then(|| inp(g, "b"));
            g.conv_transpose2d(x, w, b, stride, pad)
        });
    }
}

#[test]
fn norms_and_softmax_match_torch() {
    let fx = Fixture::load();
    check(&fx, "layer_norm", |g, inp| {
        let (x, w, b) = (inp(g, "x"), inp(g, "w"), inp(g, "b"));
        g.layer_norm(x, Some(w), Some(b), 1e-5)
    });
    check(&fx, "layer_norm2d", |g, inp| {
        let (x, w, b) = (inp(g, "x"), inp(g, "w"), inp(g, "b"));
        g.layer_norm2d(x, Some(w), Some(b), 1e-6)
    });
    check(&fx, "softmax", |g, inp| {
        let x = inp(g, "x");
        g.softmax(x)
    });
    check(&fx, "mean_axis1", |g, inp| {
        let x = inp(g, "x");
        g.mean(x, 1)
    });
}

#[test]
fn attention_matches_torch_sdpa() {
    let fx = Fixture::load();
    check(&fx, "attention", |g, inp| {
        let (q, k, v, m) = (inp(g, "q"), inp(g, "k"), inp(g, "v"), inp(g, "mask"));
        g.attention(q, k, v, Some(m), 2, 0.3)
    });
    check(&fx, "attention_head_bias", |g, inp| {
        let (q, k, v, b) = (inp(g, "q"), inp(g, "k"), inp(g, "v"), inp(g, "bias"));
        g.attention(q, k, v, Some(b), 5, 0.25)
    });
    check(&fx, "grouped_attention", |g, inp| {
        let (q, k, v) = (inp(g, "q"), inp(g, "k"), inp(g, "v"));
        g.grouped_attention(q, k, v, 4, 1.0 / 8f32.sqrt())
    });
}

#[test]
fn upsampling_and_embedding_match_torch() {
    let fx = Fixture::load();
    check(&fx, "upsample_2x", |g, inp| {
        let x = inp(g, "x");
        g.upsample_nearest(x, [10, 14])
    });
    check(&fx, "upsample_odd", |g, inp| {
        let x = inp(g, "x");
        g.upsample_nearest(x, [12, 9])
    });
    for (case, size) in
        [("bilinear_2x", [10, 14]), ("bilinear_odd", [12, 9]), ("bilinear_down", [3, 4]), ("bilinear_to_one", [1, 1])]
    {
        check(&fx, case, |g, inp| {
            let x = inp(g, "x");
            g.resize_bilinear(x, size)
        });
    }
    check(&fx, "sinusoidal_dit", |g, inp| {
        let t = inp(g, "t");
        g.sinusoidal(t, Sinusoidal { dim: 256, max_period: 10000.0, cos_first: true, denominator_shift: 0, scale: 1.0 })
    });
}
