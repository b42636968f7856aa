//! Bad input gets a typed error naming the culprit, never a panic: shape mismatches and unsupported parameters
//! when the graph is built, wrong or non-finite inputs at run time, adapters lacking a limit, and (debug mode) the
//! first op whose GPU output departs from the CPU.

mod common;

use imitdiff::backend::gpu::{required_limits, AdapterChoice};
use imitdiff::graph::{Activation, Graph};
use imitdiff::tensor::{Rng, Tensor};
use imitdiff::{CpuExecutable, Error, Executable, Gpu, GpuOptions};

fn shape_error(r: imitdiff::Result<imitdiff::TensorId>, op: &str, needle: &str) {
    match r {
        Err(Error::Shape { op: o, msg }) => {
            assert_eq!(o, op);
            assert!(msg.contains(needle), "`{msg}` should mention `{needle}`");
        }
        other => panic!("expected a shape error from {op}, got {other:?}"),
    }
}

#[test]
fn mismatched_shapes_are_refused_when_the_graph_is_built() {
    let mut g = Graph::new();
    let x = g.input("x", [2, 5, 7]).unwrap();
    let w = g.weight("proj.weight", Tensor::zeros([3, 8])).unwrap();
    shape_error(g.linear(x, w, None, None), "linear", "proj.weight [3, 8]");
    let a = g.input("a", [4, 3]).unwrap();
    let b = g.input("b", [5, 2]).unwrap();
    shape_error(g.matmul(a, b, false), "matmul", "[5, 2]");
    shape_error(g.add(a, b), "add", "cannot broadcast");
    let img = g.input("img", [1, 6, 8, 8]).unwrap();
    let cw = g.weight("conv.weight", Tensor::zeros([4, 4, 3, 3])).unwrap();
    shape_error(g.conv2d(img, cw, None, [1, 1], [1, 1], 1), "conv2d", "groups 1");
    let q = g.input("q", [1, 4, 30]).unwrap();
    shape_error(g.attention(q, q, q, None, 4, 1.0), "attention", "not divisible by 4 heads");
    shape_error(g.reshape(q, [7, 7]), "reshape", "[7, 7]");
    shape_error(g.slice(q, 2, 10, 40), "slice", "[10, 40)");
    shape_error(g.permute(q, &[0, 0, 1]), "permute", "not a permutation");
    let k = g.input("k", [1, 4, 9, 31]).unwrap();
    shape_error(g.grouped_attention(q, k, k, 2, 1.0), "grouped_attention", "k and v [B, G, S, D]");
    // Packed projections: rows exactly as wide as the runs they pack, named with their columns.
    let qkv = g.input("qkv", [1, 4, 91]).unwrap();
    shape_error(g.attention_qkv(qkv, None, 2, 1.0), "attention", "qkv [1, 4, 91]");
    let kv = g.input("kv", [1, 6, 50]).unwrap();
    shape_error(g.attention_kv(q, kv, None, 2, 1.0), "attention", "v from 30");
    let kv2 = g.input("kv2", [2, 3, 60]).unwrap();
    let kv = g.input("kv_ok", [1, 6, 60]).unwrap();
    shape_error(g.attention_split_kv(q, kv, kv2, 2, 1.0), "attention", "two segments");
    let tw = g.weight("upscale.weight", Tensor::zeros([4, 2, 2, 2])).unwrap();
    shape_error(g.conv_transpose2d(img, tw, None, [2, 2], [0, 0]), "conv_transpose2d", "upscale.weight [4, 2, 2, 2]");
    let small = g.input("small", [1, 4, 1, 1]).unwrap();
    shape_error(g.conv_transpose2d(small, tw, None, [1, 1], [1, 1]), "conv_transpose2d", "leaves no output");
    let tb = g.weight("upscale.bias", Tensor::zeros([4])).unwrap();
    shape_error(g.conv_transpose2d(small, tw, Some(tb), [2, 2], [0, 0]), "conv_transpose2d", "bias must be [2]");
    shape_error(g.resize_bilinear(q, [4, 4]), "resize_bilinear", "NCHW");
    shape_error(g.resize_bilinear(img, [0, 4]), "resize_bilinear", "positive size");
}

#[test]
fn unsupported_parameters_are_refused() {
    let mut g = Graph::new();
    let q = g.input("q", [1, 4, 512]).unwrap();
    match g.attention(q, q, q, None, 2, 1.0) {
        Err(Error::Unsupported { op, msg }) => {
            assert!(op == "attention" && msg.contains("head dim 256"), "{msg}")
        }
        other => panic!("{other:?}"),
    }
    let img = g.input("img", [1, 3, 8, 8]).unwrap();
    let cw = g.weight("w", Tensor::zeros([4, 3, 3, 3])).unwrap();
    assert!(matches!(g.conv2d(img, cw, None, [0, 1], [0, 0], 1), Err(Error::Unsupported { .. })));
    assert!(matches!(g.input("deep", [1, 1, 1, 1, 1, 1, 2]), Err(Error::Unsupported { .. })));
    assert!(matches!(g.input("empty", [3, 0]), Err(Error::Shape { .. })));
}

fn small_graph() -> (Graph, Tensor) {
    let mut rng = Rng::new(3);
    let mut g = Graph::new();
    g.set_scope("block");
    let x = g.input("x", [4, 16]).unwrap();
    let w = g.weight("fc.weight", Tensor::randn([24, 16], 0.3, &mut rng)).unwrap();
    let b = g.weight("fc.bias", Tensor::randn([24], 0.3, &mut rng)).unwrap();
    let h = g.linear(x, w, Some(b), Some(Activation::GeluErf)).unwrap();
    let y = g.layer_norm(h, None, None, 1e-5).unwrap();
    let z = g.scale(y, 3.0).unwrap();
    g.output(z);
    (g, Tensor::randn([4, 16], 1.0, &mut rng))
}

#[test]
fn wrong_or_nan_inputs_are_refused_at_run_time() {
    let (g, x) = small_graph();
    let mut cpu = CpuExecutable::new(g.clone()).unwrap();
    let wrong = Tensor::zeros([4, 15]);
    assert!(matches!(cpu.run(&[wrong.clone()]), Err(Error::Input { ref name, .. }) if name == "x"));
    assert!(matches!(cpu.run(&[]), Err(Error::Input { .. })));
    let mut nan = x.clone();
    nan.data[5] = f32::NAN;
    match cpu.run(&[nan.clone()]) {
        Err(Error::Input { name, msg }) => {
            assert!(name == "x" && msg.contains("element 5"), "{msg}")
        }
        other => panic!("{other:?}"),
    }
    let Some(gpu) = common::gpu() else { return };
    let mut exe = gpu.load(g, GpuOptions::default()).unwrap();
    assert!(matches!(exe.run(&[wrong]), Err(Error::Input { .. })));
    assert!(matches!(exe.run(&[nan]), Err(Error::Input { .. })));
    // The executable still works after refusing bad input.
    assert!(exe.run(&[x]).is_ok());
}

#[test]
fn an_adapter_lacking_a_limit_is_refused_with_the_limit_named() {
    let weak = imitdiff::wgpu::Limits { max_storage_buffers_per_shader_stage: 4, ..imitdiff::wgpu::Limits::default() };
    match required_limits("toy adapter", &weak) {
        Err(Error::AdapterLimit { adapter, limit, needed, available }) => {
            assert_eq!(
                (adapter.as_str(), limit, needed, available),
                ("toy adapter", "max_storage_buffers_per_shader_stage", 7, 4)
            );
        }
        other => panic!("{other:?}"),
    }
    let small =
        imitdiff::wgpu::Limits { max_compute_workgroup_storage_size: 8192, ..imitdiff::wgpu::Limits::default() };
    assert!(matches!(
        required_limits("a", &small),
        Err(Error::AdapterLimit { limit: "max_compute_workgroup_storage_size", .. })
    ));
    assert!(required_limits("b", &imitdiff::wgpu::Limits::default()).is_ok());
}

#[test]
fn an_adapter_that_does_not_exist_is_a_typed_error() {
    match Gpu::new(AdapterChoice::Named("no-such-adapter-xyz".into())) {
        Err(Error::NoAdapter(msg)) => assert!(msg.contains("no-such-adapter-xyz"), "{msg}"),
        Err(e) => panic!("{e}"),
        Ok(_) => panic!("found an adapter that cannot exist"),
    }
}

#[test]
fn debug_mode_names_the_first_op_that_departs_from_the_cpu() {
    let Some(gpu) = common::gpu() else { return };
    let (g, x) = small_graph();
    let mut exe = gpu.load(g, GpuOptions { poison: true, ..Default::default() }).unwrap();
    let report = exe.run_debug(std::slice::from_ref(&x), 1e-8).unwrap();
    assert_eq!(report.len(), 3, "{report:?}");
    // Corrupt the linear layer's weight on the device only: the linear op must be named, not a later one.
    exe.set_weight("fc.weight", &Tensor::randn([24, 16], 0.3, &mut Rng::new(99))).unwrap();
    match exe.run_debug(&[x], 1e-8) {
        Err(Error::Divergence { op, nmse, .. }) => {
            assert!(op == "block/linear#0" && nmse > 1e-3, "{op} {nmse}")
        }
        other => panic!("{other:?}"),
    }
}
