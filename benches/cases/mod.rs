//! The kernel table's cases, shared by the criterion bench (benches/kernels.rs) and examples/kernel_timing.rs (which
//! tools/bench/compare_kernels.py alternates with PyTorch). compare_kernels.py holds their PyTorch twins under the
//! same names and refuses to run when the two lists differ.

use imitdiff::backend::cpu::{attention, conv, matmul, norm};
use imitdiff::graph::{Graph, TensorId};
use imitdiff::{Rng, Tensor};

/// Matmuls (M, K, N): the square reference size, and the ViT-B MLP shape (197 tokens x 768 -> 3072).
pub const MATMULS: [(usize, usize, usize); 2] = [(1024, 1024, 1024), (197, 768, 3072)];

/// Convolutions (name, x, w, stride, padding, groups) of the perception stack (ConvNeXt depthwise 7x7, an FPN 3x3,
/// the ViT patchify) and the segmenter (TinyViT's MBConv depthwise 3x3 at 1024 px).
pub const CONVS: [(&str, [usize; 4], [usize; 4], usize, usize, usize); 5] = [
    ("depthwise7x7_128x56x56", [1, 128, 56, 56], [128, 1, 7, 7], 1, 3, 128),
    ("depthwise7x7_512x16x16", [1, 512, 16, 16], [512, 1, 7, 7], 1, 3, 512),
    ("depthwise3x3_256x256x256", [1, 256, 256, 256], [256, 1, 3, 3], 1, 1, 256),
    ("3x3_64to64_56x56", [1, 64, 56, 56], [64, 64, 3, 3], 1, 1, 1),
    ("patchify16_3x224x224", [1, 3, 224, 224], [768, 3, 16, 16], 16, 0, 1),
];

/// Attention (queries, keys, width, heads): ViT-B self-attention (197 tokens, 12 heads of 64), a decoder
/// cross-attention over memory, and the demo policy's (16 queries over 129 keys, 4 heads of 16).
pub const ATTENTIONS: [(usize, usize, usize, usize); 3] = [(197, 197, 768, 12), (16, 394, 512, 8), (16, 129, 64, 4)];

/// Layer norm over 768 channels of 8 x 197 tokens.
pub const LAYER_NORM: (usize, usize) = (8 * 197, 768);

/// What a case's rate counts: floating-point operations, or bytes read and written.
#[derive(Clone, Copy, PartialEq, Eq)]
pub enum Work {
    Flops(u64),
    Bytes(u64),
}

/// One case on the CPU backend: `family/id` names it (as the criterion groups do: `cpu/family/id`); `run` calls the
/// kernel function once on seeded random data; `graph` is the same op as a one-op graph with its inputs, for the
/// GPU backend.
pub struct Case {
    pub family: &'static str,
    pub id: String,
    pub work: Work,
    pub run: Box<dyn FnMut()>,
    pub graph: Box<dyn FnOnce() -> (Graph, Vec<Tensor>)>,
}

fn randn(dims: &[usize], rng: &mut Rng) -> Tensor {
    Tensor::randn(dims, 1.0, rng)
}

/// A one-op graph: `build` gets the graph and the inputs declared in order and returns the output.
fn one_op(
    inputs: &[(&str, &[usize])],
    build: impl FnOnce(&mut Graph, &[TensorId]) -> TensorId,
) -> (Graph, Vec<Tensor>) {
    let mut rng = Rng::new(1);
    let mut g = Graph::new();
    let ids: Vec<TensorId> = inputs.iter().map(|(n, d)| g.input(n, *d).unwrap()).collect();
    let out = build(&mut g, &ids);
    g.output(out);
    (g, inputs.iter().map(|(_, d)| randn(d, &mut rng)).collect())
}

/// Every case, its data drawn from one seeded stream.
pub fn cases() -> Vec<Case> {
    let mut rng = Rng::new(0);
    let mut cases = Vec::new();
    for (m, k, n) in MATMULS {
        let (a, b) = (randn(&[m, k], &mut rng), randn(&[k, n], &mut rng));
        let mut out = vec![0.0; m * n];
        cases.push(Case {
            family: "matmul",
            id: format!("{m}x{k}x{n}"),
            work: Work::Flops(2 * (m * k * n) as u64),
            run: Box::new(move || matmul::matmul(&a.data, &b.data, 1, m, k, n, false, false, &mut out)),
            graph: Box::new(move || {
                one_op(&[("a", &[m, k]), ("b", &[k, n])], |g, i| g.matmul(i[0], i[1], false).unwrap())
            }),
        });
    }
    for (name, xs, ws, s, p, groups) in CONVS {
        let (x, w) = (randn(&xs, &mut rng), randn(&ws, &mut rng));
        let shape = conv::ConvShape::new(&xs, &ws, [s, s], [p, p], groups);
        let mut out = vec![0.0; xs[0] * ws[0] * shape.ho * shape.wo];
        let flops = 2 * (xs[0] * ws[0] * shape.ho * shape.wo * ws[1] * ws[2] * ws[3]) as u64;
        // As the executor runs it: a Winograd convolution's filters transformed once, at load.
        let winograd = conv::winograd_fits(&shape);
        let u = if winograd { conv::winograd_filters(&w.data, &shape) } else { Vec::new() };
        cases.push(Case {
            family: "conv2d",
            id: name.to_string(),
            work: Work::Flops(flops),
            run: Box::new(move || {
                if winograd {
                    conv::winograd(&x.data, &u, None, &shape, &mut out)
                } else {
                    conv::conv2d(&x.data, &w.data, None, &shape, &mut out)
                }
            }),
            graph: Box::new(move || {
                one_op(&[("x", &xs), ("w", &ws)], |g, i| g.conv2d(i[0], i[1], None, [s, s], [p, p], groups).unwrap())
            }),
        });
    }
    for (lq, lk, d, heads) in ATTENTIONS {
        let (q, k, v) = (randn(&[1, lq, d], &mut rng), randn(&[1, lk, d], &mut rng), randn(&[1, lk, d], &mut rng));
        let shape = attention::AttentionShape {
            lq,
            lk,
            d,
            heads,
            scale: 0.125,
            mask_strides: [0, 0],
            q_stride: d,
            kv_stride: d,
        };
        let mut out = vec![0.0; lq * d];
        cases.push(Case {
            family: "attention",
            id: format!("q{lq}_k{lk}_d{d}_h{heads}"),
            work: Work::Flops(4 * (lq * lk * d) as u64),
            run: Box::new(move || {
                let keys = [attention::KeySegment { k: &k.data, v: &v.data, len: lk }];
                attention::attention(&q.data, &keys, None, &shape, &mut out)
            }),
            graph: Box::new(move || {
                one_op(&[("q", &[1, lq, d]), ("k", &[1, lk, d]), ("v", &[1, lk, d])], |g, i| {
                    g.attention(i[0], i[1], i[2], None, heads, 0.125).unwrap()
                })
            }),
        });
    }
    let (rows, n) = LAYER_NORM;
    let x = randn(&[rows, n], &mut rng);
    let mut out = vec![0.0; rows * n];
    cases.push(Case {
        family: "layer_norm",
        id: format!("{rows}x{n}"),
        work: Work::Bytes(2 * 4 * (rows * n) as u64),
        run: Box::new(move || norm::layer_norm(&x.data, None, None, n, 1e-5, &mut out)),
        graph: Box::new(move || one_op(&[("x", &[rows, n])], |g, i| g.layer_norm(i[0], None, None, 1e-5).unwrap())),
    });
    cases
}
