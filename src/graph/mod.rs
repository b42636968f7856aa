//! The graph IR: tensors with static shapes and the ops between them.
//!
//! A [`Graph`] is a complete program: its inputs (written at every run), its weights (constants, uploaded once at
//! load), the ops in the order they were built, and the outputs to read back. Every builder method infers the
//! output shape and rejects inputs that do not fit, naming the op and the shapes, so a bad model fails when it is
//! built and never when it runs. Both backends execute the same graph; the CPU backend is the reference.

pub mod planner;

use crate::error::{shape_err, unsupported, Result};
use crate::tensor::{Shape, Tensor, MAX_ELEMENTS, MAX_RANK};

/// Largest radius of [`Op::Dilate`]: its kernel visits (2 r + 1)^2 / 2 pixels per output.
pub const MAX_DILATE_RADIUS: usize = 64;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct TensorId(pub usize);

#[derive(Clone, Debug, PartialEq)]
pub enum TensorKind {
    /// Written by the caller at every run, in declaration order.
    Input,
    /// A constant uploaded once at load.
    Weight(Tensor),
    /// Produced by an op.
    Intermediate,
}

#[derive(Clone, Debug)]
pub struct TensorInfo {
    pub name: String,
    pub shape: Shape,
    pub kind: TensorKind,
}

/// Activations, standalone or fused into a linear layer. Codes match `act` in shaders/elementwise.wgsl.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Activation {
    /// x * Phi(x) with the exact erf (PyTorch's default GELU).
    GeluErf = 1,
    /// The tanh approximation (DiT's MLP).
    GeluTanh = 2,
    /// x * sigmoid(1.702 x) (OpenAI CLIP).
    QuickGelu = 3,
    Silu = 4,
    Mish = 5,
    /// max(x, 0) (SAM's mask decoder).
    Relu = 6,
}

/// Parameters of a sinusoidal embedding. Sources disagree (../shared/SPEC.md, parity hazard 1), so all of them are
/// explicit: freq_i = exp(-ln(max_period) * i / (half - denominator_shift)), i < half = dim / 2, and
/// emb = [cos(scale t f), sin(scale t f)] when `cos_first` (DiT), else [sin, cos] (Diffusion Policy, shift 1).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Sinusoidal {
    pub dim: usize,
    pub max_period: f32,
    pub cos_first: bool,
    pub denominator_shift: usize,
    pub scale: f32,
}

#[derive(Clone, Debug, PartialEq)]
pub enum Op {
    /// y = x W^T + b, then the optional activation, then plus r when `residual`: inputs x [..., K], W [N, K]
    /// (PyTorch layout), optional b [N], and r [..., N] last when `residual`. Graphs are built without r; the
    /// backends fold a residual add into the linear that feeds it at load ([`crate::backend::fuse_epilogues`]).
    Linear {
        act: Option<Activation>,
        residual: bool,
    },
    /// Batched matmul a [..., M, K] x b [..., K, N] (or b [..., N, K] when `trans_b`); equal batch dims, or b
    /// without batch dims (shared by every batch).
    MatMul {
        trans_b: bool,
    },
    /// NCHW convolution, weight [C_out, C_in / groups, kh, kw], optional bias [C_out], then the optional activation,
    /// then plus r [N, C_out, H_out, W_out] (last) when `residual`. Graphs are built with neither; the backends fold
    /// an activation or an add that follows a dense convolution (groups 1) into it at load, as for a linear.
    Conv2d {
        stride: [usize; 2],
        padding: [usize; 2],
        groups: usize,
        act: Option<Activation>,
        residual: bool,
    },
    /// NCHW transposed convolution (PyTorch's ConvTranspose2d, groups 1, no output padding), weight
    /// [C_in, C_out, kh, kw], optional bias [C_out]; output side (in - 1) * stride - 2 * padding + kernel.
    ConvTranspose2d {
        stride: [usize; 2],
        padding: [usize; 2],
    },
    /// Over the last dim, optional affine weight and bias.
    LayerNorm {
        eps: f32,
    },
    /// Over the channels of an NCHW map (timm's LayerNorm2d), optional affine weight and bias [C].
    LayerNorm2d {
        eps: f32,
    },
    Unary(Activation),
    /// alpha * a + beta * b, elementwise with numpy broadcasting. The samplers' update steps are this op with
    /// per-step constants.
    Add {
        alpha: f32,
        beta: f32,
    },
    /// a * b, elementwise with numpy broadcasting.
    Mul,
    /// x * factor.
    Scale(f32),
    /// min(max(x, lo), hi).
    Clamp {
        lo: f32,
        hi: f32,
    },
    /// 1 where x > threshold (x >= threshold when `inclusive`), else 0: a mask from logits, a flag from a score.
    Step {
        threshold: f32,
        inclusive: bool,
    },
    /// NCHW grey dilation by a diamond: each output is the largest input within `radius` steps (up, down, left,
    /// right) of it, inside the map; a binary mask grown by `radius` pixels.
    Dilate {
        radius: usize,
    },
    /// Over the last dim.
    Softmax,
    /// Fused multi-head attention with an online softmax. q [B, Lq, D], k and v [B, Lk, D], optional additive mask
    /// [Lq, Lk], [B, Lq, Lk], or per head [1, H, Lq, Lk] or [B, H, Lq, Lk] (TinyViT's learned attention biases);
    /// D = heads * head_dim, the output's width. With `split`, the keys come in two segments, inputs
    /// q, k, v, k2, v2 (no mask): attention over their concatenation without materialising it.
    Attention {
        heads: usize,
        scale: f32,
        split: bool,
        cols: AttentionCols,
    },
    /// Patch-grouped attention: query g of batch b attends only to its own group of S keys.
    /// q [B, G, D], k and v [B, G, S, D].
    GroupedAttention {
        heads: usize,
        scale: f32,
    },
    /// NCHW nearest upsampling with PyTorch's legacy rule src = floor(dst * in / out).
    UpsampleNearest {
        size: [usize; 2],
    },
    /// NCHW bilinear resize (up or down) with PyTorch's align_corners=False rule: source coordinate
    /// (dst + 0.5) * in / out - 0.5, clamped at 0; no antialiasing.
    ResizeBilinear {
        size: [usize; 2],
    },
    /// Resampling of one axis (2 or 3) of an NCHW map to `size` by the image crate's triangle filter (its
    /// `imageops::resize` with `FilterType::Triangle`: support 1, widened by the ratio when shrinking, weights
    /// normalised to sum 1); both axes, rows first, are antialiased bilinear resizing, as PyTorch's
    /// interpolate(mode="bilinear", antialias=True).
    Resample {
        axis: usize,
        size: usize,
    },
    /// A view with the same elements; costs nothing (the output aliases the input's storage).
    Reshape,
    Permute {
        perm: Vec<usize>,
    },
    Concat {
        axis: usize,
    },
    Slice {
        axis: usize,
        start: usize,
        end: usize,
    },
    /// Mean over one axis, which is removed.
    Mean {
        axis: usize,
    },
    /// t [B] -> [B, dim].
    Sinusoidal(Sinusoidal),
}

impl Op {
    pub fn kind_name(&self) -> &'static str {
        match self {
            Op::Linear { .. } => "linear",
            Op::MatMul { .. } => "matmul",
            Op::Conv2d { .. } => "conv2d",
            Op::ConvTranspose2d { .. } => "conv_transpose2d",
            Op::LayerNorm { .. } => "layer_norm",
            Op::LayerNorm2d { .. } => "layer_norm2d",
            Op::Unary(_) => "unary",
            Op::Add { .. } => "add",
            Op::Mul => "mul",
            Op::Scale(_) => "scale",
            Op::Clamp { .. } => "clamp",
            Op::Step { .. } => "step",
            Op::Dilate { .. } => "dilate",
            Op::Softmax => "softmax",
            Op::Attention { .. } => "attention",
            Op::GroupedAttention { .. } => "grouped_attention",
            Op::UpsampleNearest { .. } => "upsample_nearest",
            Op::ResizeBilinear { .. } => "resize_bilinear",
            Op::Resample { .. } => "resample",
            Op::Reshape => "reshape",
            Op::Permute { .. } => "permute",
            Op::Concat { .. } => "concat",
            Op::Slice { .. } => "slice",
            Op::Mean { .. } => "mean",
            Op::Sinusoidal(_) => "sinusoidal",
        }
    }
}

/// Where an attention's q, k and v start in their inputs' rows: D columns from these, each row as wide as its
/// input's last dim. One linear's packed output (q | k | v, or k | v) is read in place, so a projection is one
/// product, not three. Both key segments of a split attention share k's and v's. Dense inputs are all 0. (The
/// grouped attention's keys stay dense: see `model::perception`'s `KeysValues`.)
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct AttentionCols {
    pub q: usize,
    pub k: usize,
    pub v: usize,
}

/// The element strides of an attention mask (checked by `Graph::attention`) between batches and between heads:
/// [Lq, Lk] none, [B, Lq, Lk] Lq * Lk between batches, [1, H, Lq, Lk] Lq * Lk between heads, [B, H, Lq, Lk] both.
pub fn attention_mask_strides(mask: &[usize]) -> [usize; 2] {
    match *mask {
        [_, lq, lk] => [lq * lk, 0],
        [1, _, lq, lk] => [0, lq * lk],
        [_, h, lq, lk] => [h * lq * lk, lq * lk],
        _ => [0, 0],
    }
}

/// What one op costs, for roofline figures: floating-point operations (a multiply-add counts two) and the bytes
/// of its inputs and output (a lower bound of its memory traffic).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct OpCost {
    pub flops: u64,
    pub bytes: u64,
}

impl Graph {
    /// The cost of `node`: multiply-adds of the matrix ops counted exactly, about one operation per element
    /// elsewhere (those ops are bound by memory, where the bytes are what counts).
    pub fn cost(&self, node: &Node) -> OpCost {
        let numel = |t: TensorId| self.shape(t).numel() as u64;
        let out = numel(node.output);
        // Each input once: a packed attention names one tensor as q, k and v.
        let mut inputs = node.inputs.clone();
        inputs.sort_unstable_by_key(|t| t.0);
        inputs.dedup();
        let bytes = 4 * (inputs.iter().map(|&t| numel(t)).sum::<u64>() + out);
        let dims = |i: usize| self.shape(node.inputs[i]).dims().to_vec();
        let flops = match &node.op {
            Op::Linear { .. } => 2 * out * dims(1)[1] as u64,
            Op::MatMul { .. } => 2 * out * *dims(0).last().unwrap_or(&1) as u64,
            Op::Conv2d { .. } => {
                let w = dims(1);
                2 * out * (w[1] * w[2] * w[3]) as u64
            }
            // Every input element times every weight of its output channels' windows.
            Op::ConvTranspose2d { .. } => {
                let w = dims(1);
                2 * numel(node.inputs[0]) * (w[1] * w[2] * w[3]) as u64
            }
            // QK^T and PV, 2 flops each per query, key and channel.
            Op::Attention { split, .. } => {
                let keys =
                    self.shape(node.inputs[1]).dim(-2) + if *split { self.shape(node.inputs[3]).dim(-2) } else { 0 };
                4 * out * keys as u64
            }
            Op::GroupedAttention { .. } => 4 * out * dims(1)[2] as u64,
            Op::LayerNorm { .. } | Op::LayerNorm2d { .. } | Op::Softmax => 5 * out,
            Op::Reshape => 0,
            _ => out,
        };
        OpCost { flops, bytes: if node.op == Op::Reshape { 0 } else { bytes } }
    }
}

#[derive(Clone, Debug)]
pub struct Node {
    /// `scope/kind#index`, the name debug mode and errors report.
    pub name: String,
    pub op: Op,
    pub inputs: Vec<TensorId>,
    pub output: TensorId,
}

impl Node {
    /// A linear's or a convolution's bias and residual inputs (None for other ops).
    pub fn bias_and_residual(&self) -> (Option<TensorId>, Option<TensorId>) {
        match self.op {
            Op::Linear { residual, .. } | Op::Conv2d { residual, .. } => {
                let r = residual.then(|| *self.inputs.last().expect("a residual op has its r"));
                let bias_at = self.inputs.len() - residual as usize;
                (if bias_at > 2 { Some(self.inputs[2]) } else { None }, r)
            }
            _ => (None, None),
        }
    }
}

#[derive(Clone, Debug, Default)]
pub struct Graph {
    pub tensors: Vec<TensorInfo>,
    pub nodes: Vec<Node>,
    pub inputs: Vec<TensorId>,
    pub outputs: Vec<TensorId>,
    scope: String,
}

/// Numpy broadcasting of two shapes.
pub fn broadcast_shapes(a: &Shape, b: &Shape) -> Option<Shape> {
    let rank = a.rank().max(b.rank());
    let mut out = vec![0; rank];
    for i in 0..rank {
        let da = if i + a.rank() >= rank { a.dims()[i + a.rank() - rank] } else { 1 };
        let db = if i + b.rank() >= rank { b.dims()[i + b.rank() - rank] } else { 1 };
        out[i] = match (da, db) {
            (x, y) if x == y => x,
            (1, y) => y,
            (x, 1) => x,
            _ => return None,
        };
    }
    Some(Shape::new(out))
}

impl Graph {
    pub fn new() -> Self {
        Self::default()
    }

    /// Prefix for the names of the ops built from now on (for example `vit.blocks.3`).
    pub fn set_scope(&mut self, scope: impl Into<String>) {
        self.scope = scope.into();
    }

    pub fn shape(&self, t: TensorId) -> &Shape {
        &self.tensors[t.0].shape
    }

    pub fn info(&self, t: TensorId) -> &TensorInfo {
        &self.tensors[t.0]
    }

    fn add_tensor(&mut self, name: String, shape: Shape, kind: TensorKind) -> TensorId {
        self.tensors.push(TensorInfo { name, shape, kind });
        TensorId(self.tensors.len() - 1)
    }

    fn check_rank(op: &str, shape: &Shape) -> Result<()> {
        if shape.rank() > MAX_RANK {
            return unsupported(op, format!("rank {} exceeds the maximum {MAX_RANK} (shape {shape})", shape.rank()));
        }
        match crate::budget::checked_numel(shape.dims()) {
            Some(0) => shape_err(op, format!("shape {shape} is empty")),
            Some(n) if n <= MAX_ELEMENTS => Ok(()),
            _ => unsupported(
                op,
                format!("shape {shape} has more than {MAX_ELEMENTS} elements, the most one tensor may hold"),
            ),
        }
    }

    pub fn input(&mut self, name: &str, shape: impl Into<Shape>) -> Result<TensorId> {
        let shape = shape.into();
        Self::check_rank(name, &shape)?;
        let id = self.add_tensor(name.to_string(), shape, TensorKind::Input);
        self.inputs.push(id);
        Ok(id)
    }

    pub fn weight(&mut self, name: &str, value: Tensor) -> Result<TensorId> {
        Self::check_rank(name, &value.shape)?;
        let shape = value.shape.clone();
        Ok(self.add_tensor(name.to_string(), shape, TensorKind::Weight(value)))
    }

    /// Marks a tensor as an output: it stays live to the end of a run and is read back.
    pub fn output(&mut self, t: TensorId) {
        if !self.outputs.contains(&t) {
            self.outputs.push(t);
        }
    }

    fn push(&mut self, op: Op, inputs: Vec<TensorId>, shape: Shape) -> Result<TensorId> {
        let kind = op.kind_name();
        let name = if self.scope.is_empty() {
            format!("{kind}#{}", self.nodes.len())
        } else {
            format!("{}/{kind}#{}", self.scope, self.nodes.len())
        };
        Self::check_rank(&name, &shape)?;
        let output = self.add_tensor(name.clone(), shape, TensorKind::Intermediate);
        self.nodes.push(Node { name, op, inputs, output });
        Ok(output)
    }

    fn describe(&self, ts: &[TensorId]) -> String {
        ts.iter().map(|t| format!("{} {}", self.info(*t).name, self.shape(*t))).collect::<Vec<_>>().join(", ")
    }

    pub fn linear(
        &mut self,
        x: TensorId,
        w: TensorId,
        b: Option<TensorId>,
        act: Option<Activation>,
    ) -> Result<TensorId> {
        let (xs, ws) = (self.shape(x).clone(), self.shape(w).clone());
        let mut ins = vec![x, w];
        ins.extend(b);
        if ws.rank() != 2 || xs.last() != ws.dims()[1] {
            return shape_err("linear", format!("x [.., K] and weight [N, K] needed, got {}", self.describe(&ins)));
        }
        if let Some(b) = b {
            if self.shape(b).dims() != [ws.dims()[0]] {
                return shape_err("linear", format!("bias must be [{}], got {}", ws.dims()[0], self.describe(&ins)));
            }
        }
        let mut out = xs.dims().to_vec();
        *out.last_mut().unwrap() = ws.dims()[0];
        self.push(Op::Linear { act, residual: false }, ins, Shape::new(out))
    }

    pub fn matmul(&mut self, a: TensorId, b: TensorId, trans_b: bool) -> Result<TensorId> {
        let (sa, sb) = (self.shape(a).clone(), self.shape(b).clone());
        let bad = || shape_err("matmul", format!("cannot multiply {} (trans_b {trans_b})", self.describe(&[a, b])));
        if sa.rank() < 2 || sb.rank() < 2 {
            return bad();
        }
        let (m, k) = (sa.dim(-2), sa.dim(-1));
        let (kb, n) = if trans_b { (sb.dim(-1), sb.dim(-2)) } else { (sb.dim(-2), sb.dim(-1)) };
        let (batch_a, batch_b) = (&sa.dims()[..sa.rank() - 2], &sb.dims()[..sb.rank() - 2]);
        if k != kb || !(batch_b.is_empty() || batch_a == batch_b) {
            return bad();
        }
        let mut out = batch_a.to_vec();
        out.extend([m, n]);
        self.push(Op::MatMul { trans_b }, vec![a, b], Shape::new(out))
    }

    pub fn conv2d(
        &mut self,
        x: TensorId,
        w: TensorId,
        b: Option<TensorId>,
        stride: [usize; 2],
        padding: [usize; 2],
        groups: usize,
    ) -> Result<TensorId> {
        let (xs, ws) = (self.shape(x).clone(), self.shape(w).clone());
        let mut ins = vec![x, w];
        ins.extend(b);
        if stride.contains(&0) || groups == 0 {
            return unsupported("conv2d", format!("stride {stride:?} and groups {groups} must be positive"));
        }
        if xs.rank() != 4 || ws.rank() != 4 {
            return shape_err(
                "conv2d",
                format!("x [N, C, H, W] and weight [O, C/g, kh, kw] needed, got {}", self.describe(&ins)),
            );
        }
        let (n, c, h, wd) = (xs.dims()[0], xs.dims()[1], xs.dims()[2], xs.dims()[3]);
        let (o, cg, kh, kw) = (ws.dims()[0], ws.dims()[1], ws.dims()[2], ws.dims()[3]);
        if c % groups != 0 || o % groups != 0 || cg != c / groups {
            return shape_err("conv2d", format!("groups {groups} do not fit {}", self.describe(&ins)));
        }
        if let Some(b) = b {
            if self.shape(b).dims() != [o] {
                return shape_err("conv2d", format!("bias must be [{o}], got {}", self.describe(&ins)));
            }
        }
        if h + 2 * padding[0] < kh || wd + 2 * padding[1] < kw {
            return shape_err("conv2d", format!("kernel larger than the padded input: {}", self.describe(&ins)));
        }
        let ho = (h + 2 * padding[0] - kh) / stride[0] + 1;
        let wo = (wd + 2 * padding[1] - kw) / stride[1] + 1;
        self.push(Op::Conv2d { stride, padding, groups, act: None, residual: false }, ins, Shape::new([n, o, ho, wo]))
    }

    /// PyTorch's ConvTranspose2d (groups 1, dilation 1, no output padding): x [N, C_in, H, W], weight
    /// [C_in, C_out, kh, kw], optional bias [C_out].
    pub fn conv_transpose2d(
        &mut self,
        x: TensorId,
        w: TensorId,
        b: Option<TensorId>,
        stride: [usize; 2],
        padding: [usize; 2],
    ) -> Result<TensorId> {
        let (xs, ws) = (self.shape(x).clone(), self.shape(w).clone());
        let mut ins = vec![x, w];
        ins.extend(b);
        if stride.contains(&0) {
            return unsupported("conv_transpose2d", format!("stride {stride:?} must be positive"));
        }
        if xs.rank() != 4 || ws.rank() != 4 || xs.dims()[1] != ws.dims()[0] {
            return shape_err(
                "conv_transpose2d",
                format!("x [N, C, H, W] and weight [C, O, kh, kw] needed, got {}", self.describe(&ins)),
            );
        }
        let (n, h, wd) = (xs.dims()[0], xs.dims()[2], xs.dims()[3]);
        let (o, kh, kw) = (ws.dims()[1], ws.dims()[2], ws.dims()[3]);
        if let Some(b) = b {
            if self.shape(b).dims() != [o] {
                return shape_err("conv_transpose2d", format!("bias must be [{o}], got {}", self.describe(&ins)));
            }
        }
        let side = |len: usize, s: usize, p: usize, k: usize| ((len.max(1) - 1) * s + k).checked_sub(2 * p);
        match (side(h, stride[0], padding[0], kh), side(wd, stride[1], padding[1], kw)) {
            (Some(ho), Some(wo)) if ho > 0 && wo > 0 && h > 0 && wd > 0 => {
                self.push(Op::ConvTranspose2d { stride, padding }, ins, Shape::new([n, o, ho, wo]))
            }
            _ => {
                shape_err("conv_transpose2d", format!("padding {padding:?} leaves no output: {}", self.describe(&ins)))
            }
        }
    }

    fn check_affine(&self, op: &str, x: TensorId, c: usize, wb: [Option<TensorId>; 2]) -> Result<Vec<TensorId>> {
        let mut ins = vec![x];
        for t in wb.into_iter().flatten() {
            ins.push(t);
            if self.shape(t).dims() != [c] {
                return shape_err(op, format!("affine parameters must be [{c}], got {}", self.describe(&ins)));
            }
        }
        if wb[0].is_none() && wb[1].is_some() {
            return unsupported(op, "a bias without a weight");
        }
        Ok(ins)
    }

    pub fn layer_norm(&mut self, x: TensorId, w: Option<TensorId>, b: Option<TensorId>, eps: f32) -> Result<TensorId> {
        let s = self.shape(x).clone();
        let ins = self.check_affine("layer_norm", x, s.last(), [w, b])?;
        self.push(Op::LayerNorm { eps }, ins, s)
    }

    pub fn layer_norm2d(
        &mut self,
        x: TensorId,
        w: Option<TensorId>,
        b: Option<TensorId>,
        eps: f32,
    ) -> Result<TensorId> {
        let s = self.shape(x).clone();
        if s.rank() != 4 {
            return shape_err("layer_norm2d", format!("needs an NCHW map, got {}", self.describe(&[x])));
        }
        let ins = self.check_affine("layer_norm2d", x, s.dims()[1], [w, b])?;
        self.push(Op::LayerNorm2d { eps }, ins, s)
    }

    pub fn unary(&mut self, x: TensorId, act: Activation) -> Result<TensorId> {
        let s = self.shape(x).clone();
        self.push(Op::Unary(act), vec![x], s)
    }

    fn binary(&mut self, op: Op, a: TensorId, b: TensorId) -> Result<TensorId> {
        let name = op.kind_name();
        match broadcast_shapes(self.shape(a), self.shape(b)) {
            Some(s) => self.push(op, vec![a, b], s),
            None => shape_err(name, format!("cannot broadcast {}", self.describe(&[a, b]))),
        }
    }
    pub fn add(&mut self, a: TensorId, b: TensorId) -> Result<TensorId> {
        self.binary(Op::Add { alpha: 1.0, beta: 1.0 }, a, b)
    }
    /// alpha * a + beta * b.
    pub fn axpby(&mut self, alpha: f32, a: TensorId, beta: f32, b: TensorId) -> Result<TensorId> {
        self.binary(Op::Add { alpha, beta }, a, b)
    }
    pub fn clamp(&mut self, x: TensorId, lo: f32, hi: f32) -> Result<TensorId> {
        if !(lo <= hi) {
            return unsupported("clamp", format!("lo {lo} must not exceed hi {hi}"));
        }
        let s = self.shape(x).clone();
        self.push(Op::Clamp { lo, hi }, vec![x], s)
    }
    /// 1 where x > threshold (x >= threshold when `inclusive`), else 0.
    pub fn step(&mut self, x: TensorId, threshold: f32, inclusive: bool) -> Result<TensorId> {
        if !threshold.is_finite() {
            return unsupported("step", format!("threshold {threshold} must be finite"));
        }
        let s = self.shape(x).clone();
        self.push(Op::Step { threshold, inclusive }, vec![x], s)
    }
    /// The largest value within `radius` steps of each pixel of an NCHW map ([`Op::Dilate`]).
    pub fn dilate(&mut self, x: TensorId, radius: usize) -> Result<TensorId> {
        let s = self.shape(x).clone();
        if s.rank() != 4 || radius > MAX_DILATE_RADIUS {
            return shape_err(
                "dilate",
                format!(
                    "needs an NCHW map and a radius up to {MAX_DILATE_RADIUS}, got {} by {radius}",
                    self.describe(&[x])
                ),
            );
        }
        self.push(Op::Dilate { radius }, vec![x], s)
    }
    pub fn mul(&mut self, a: TensorId, b: TensorId) -> Result<TensorId> {
        self.binary(Op::Mul, a, b)
    }
    pub fn scale(&mut self, x: TensorId, factor: f32) -> Result<TensorId> {
        let s = self.shape(x).clone();
        self.push(Op::Scale(factor), vec![x], s)
    }
    pub fn softmax(&mut self, x: TensorId) -> Result<TensorId> {
        let s = self.shape(x).clone();
        self.push(Op::Softmax, vec![x], s)
    }

    /// Attention of q over (k, v), all [B, L, D] (Op::Attention).
    pub fn attention(
        &mut self,
        q: TensorId,
        k: TensorId,
        v: TensorId,
        mask: Option<TensorId>,
        heads: usize,
        scale: f32,
    ) -> Result<TensorId> {
        let d = self.shape(q).last();
        self.attention_at(q, (k, v), None, mask, AttentionCols::default(), d, heads, scale)
    }

    /// Self-attention over one linear's packed output qkv [B, L, 3D] (q | k | v, torch's in_proj order), read in
    /// place.
    pub fn attention_qkv(
        &mut self,
        qkv: TensorId,
        mask: Option<TensorId>,
        heads: usize,
        scale: f32,
    ) -> Result<TensorId> {
        let d = self.shape(qkv).last() / 3;
        self.attention_at(qkv, (qkv, qkv), None, mask, AttentionCols { q: 0, k: d, v: 2 * d }, d, heads, scale)
    }

    /// Attention of q [B, Lq, D] over one linear's packed output kv [B, Lk, 2D] (k | v), read in place.
    pub fn attention_kv(
        &mut self,
        q: TensorId,
        kv: TensorId,
        mask: Option<TensorId>,
        heads: usize,
        scale: f32,
    ) -> Result<TensorId> {
        let d = self.shape(q).last();
        self.attention_at(q, (kv, kv), None, mask, AttentionCols { q: 0, k: 0, v: d }, d, heads, scale)
    }

    /// Attention over the keys (k, v) followed by (k2, v2), as if they were concatenated along the tokens.
    pub fn attention_split(
        &mut self,
        q: TensorId,
        (k, v): (TensorId, TensorId),
        (k2, v2): (TensorId, TensorId),
        heads: usize,
        scale: f32,
    ) -> Result<TensorId> {
        let d = self.shape(q).last();
        self.attention_at(q, (k, v), Some((k2, v2)), None, AttentionCols::default(), d, heads, scale)
    }

    /// `attention_split` over two packed segments kv and kv2 [B, Lk_i, 2D] (k | v each).
    pub fn attention_split_kv(
        &mut self,
        q: TensorId,
        kv: TensorId,
        kv2: TensorId,
        heads: usize,
        scale: f32,
    ) -> Result<TensorId> {
        let d = self.shape(q).last();
        self.attention_at(q, (kv, kv), Some((kv2, kv2)), None, AttentionCols { q: 0, k: 0, v: d }, d, heads, scale)
    }

    /// Every attention: q, k and v as `d` columns of their inputs' rows from `cols`, an optional second key
    /// segment (k2, v2) read at k's and v's columns, an optional mask (none with two segments).
    #[allow(clippy::too_many_arguments)]
    fn attention_at(
        &mut self,
        q: TensorId,
        (k, v): (TensorId, TensorId),
        second: Option<(TensorId, TensorId)>,
        mask: Option<TensorId>,
        cols: AttentionCols,
        d: usize,
        heads: usize,
        scale: f32,
    ) -> Result<TensorId> {
        let mut ins = vec![q, k, v];
        if let Some((k2, v2)) = second {
            ins.extend([k2, v2]);
        }
        ins.extend(mask);
        let (sq, sk) = (self.shape(q).clone(), self.shape(k).clone());
        let batch = sq.dims().first().copied().unwrap_or(0);
        // Keys and values of one segment: [B, Lk, W] alike, W wide enough for both runs of d columns.
        let segment = |k: TensorId, v: TensorId| {
            let (a, b) = (self.shape(k), self.shape(v));
            a == b && a.rank() == 3 && a.dims()[0] == batch && a.last() == sk.last()
        };
        // Rows exactly as wide as their runs: q's ends with q's unless q is packed with k and v.
        let fits = sq.rank() == 3
            && d > 0
            && (cols.q + d == sq.last() || (q == k && cols.q + d <= sq.last()))
            && segment(k, v)
            && second.is_none_or(|(k2, v2)| segment(k2, v2))
            && cols.k.max(cols.v) + d == sk.last();
        if !fits {
            let packed = if cols == AttentionCols::default() {
                String::new()
            } else {
                format!(" (q from column {}, k from {}, v from {})", cols.q, cols.k, cols.v)
            };
            let keys = if second.is_some() { "two segments k, v [B, Lk_i, D]" } else { "k and v [B, Lk, D]" };
            return shape_err(
                "attention",
                format!("q [B, Lq, D] and {keys} needed{packed}, D = {d}, got {}", self.describe(&ins)),
            );
        }
        let (lq, lk) = (sq.dims()[1], sk.dims()[1]);
        check_heads("attention", d, heads)?;
        if let Some(m) = mask {
            let ms = self.shape(m).dims();
            let b = batch;
            let fits = ms == [lq, lk] || ms == [b, lq, lk] || ms == [1, heads, lq, lk] || ms == [b, heads, lq, lk];
            if !fits {
                return shape_err(
                    "attention",
                    format!(
                        "mask must be [{lq}, {lk}], [{b}, {lq}, {lk}], [1, {heads}, {lq}, {lk}] or \
                         [{b}, {heads}, {lq}, {lk}], got {}",
                        self.describe(&ins)
                    ),
                );
            }
        }
        let op = Op::Attention { heads, scale, split: second.is_some(), cols };
        self.push(op, ins, Shape::new([batch, lq, d]))
    }

    pub fn grouped_attention(
        &mut self,
        q: TensorId,
        k: TensorId,
        v: TensorId,
        heads: usize,
        scale: f32,
    ) -> Result<TensorId> {
        let ins = vec![q, k, v];
        let (sq, sk, sv) = (self.shape(q).clone(), self.shape(k).clone(), self.shape(v).clone());
        let ok = sq.rank() == 3
            && sk.rank() == 4
            && sk == sv
            && sk.dims()[0] == sq.dims()[0]
            && sk.dims()[1] == sq.dims()[1]
            && sk.dims()[3] == sq.dims()[2];
        if !ok {
            return shape_err(
                "grouped_attention",
                format!("q [B, G, D], k and v [B, G, S, D] needed, got {}", self.describe(&ins)),
            );
        }
        check_heads("grouped_attention", sq.dims()[2], heads)?;
        self.push(Op::GroupedAttention { heads, scale }, ins, sq)
    }

    pub fn upsample_nearest(&mut self, x: TensorId, size: [usize; 2]) -> Result<TensorId> {
        let s = self.shape(x).clone();
        if s.rank() != 4 || size.contains(&0) {
            return shape_err(
                "upsample_nearest",
                format!("needs an NCHW map and a positive size, got {} to {size:?}", self.describe(&[x])),
            );
        }
        self.push(Op::UpsampleNearest { size }, vec![x], Shape::new([s.dims()[0], s.dims()[1], size[0], size[1]]))
    }

    /// PyTorch's F.interpolate(x, size, mode="bilinear", align_corners=False) of an NCHW map.
    pub fn resize_bilinear(&mut self, x: TensorId, size: [usize; 2]) -> Result<TensorId> {
        let s = self.shape(x).clone();
        if s.rank() != 4 || size.contains(&0) || s.numel() == 0 {
            return shape_err(
                "resize_bilinear",
                format!("needs a non-empty NCHW map and a positive size, got {} to {size:?}", self.describe(&[x])),
            );
        }
        self.push(Op::ResizeBilinear { size }, vec![x], Shape::new([s.dims()[0], s.dims()[1], size[0], size[1]]))
    }

    /// One axis (2 or 3) of an NCHW map resampled to `size` by the triangle filter ([`Op::Resample`]).
    pub fn resample(&mut self, x: TensorId, axis: usize, size: usize) -> Result<TensorId> {
        let s = self.shape(x).clone();
        if s.rank() != 4 || !(axis == 2 || axis == 3) || size == 0 || s.numel() == 0 {
            return shape_err(
                "resample",
                format!(
                    "needs a non-empty NCHW map, axis 2 or 3 and a positive size, got {} axis {axis} to {size}",
                    self.describe(&[x])
                ),
            );
        }
        let mut out = s.dims().to_vec();
        out[axis] = size;
        self.push(Op::Resample { axis, size }, vec![x], Shape::new(out))
    }

    /// An NCHW map resized to `size` by the image crate's triangle filter, rows first (antialiased bilinear, as
    /// PyTorch's interpolate(mode="bilinear", antialias=True)); an axis already at its size is left alone.
    pub fn resize_antialiased(&mut self, x: TensorId, size: [usize; 2]) -> Result<TensorId> {
        let mut y = x;
        for (axis, side) in [(2, size[0]), (3, size[1])] {
            if self.shape(y).rank() != 4 || self.shape(y).dims()[axis] != side {
                y = self.resample(y, axis, side)?;
            }
        }
        Ok(y)
    }

    pub fn reshape(&mut self, x: TensorId, shape: impl Into<Shape>) -> Result<TensorId> {
        let shape = shape.into();
        if shape.numel() != self.shape(x).numel() {
            return shape_err("reshape", format!("cannot view {} as {shape}", self.describe(&[x])));
        }
        // A reshaped weight is just another weight: no op, and weights keep their own buffers.
        if let TensorKind::Weight(w) = &self.info(x).kind {
            let value = Tensor { shape, data: w.data.clone() };
            let name = format!("{}:reshaped", self.info(x).name);
            return self.weight(&name, value);
        }
        self.push(Op::Reshape, vec![x], shape)
    }

    pub fn permute(&mut self, x: TensorId, perm: &[usize]) -> Result<TensorId> {
        let s = self.shape(x).clone();
        let mut seen = vec![false; s.rank()];
        if perm.len() != s.rank() || perm.iter().any(|&p| p >= s.rank() || std::mem::replace(&mut seen[p], true)) {
            return shape_err(
                "permute",
                format!("{perm:?} is not a permutation of the axes of {}", self.describe(&[x])),
            );
        }
        let out: Vec<usize> = perm.iter().map(|&p| s.dims()[p]).collect();
        // Moving only axes of size 1 leaves the data in place: a free view, not a copy.
        let moved: Vec<usize> = perm.iter().copied().filter(|&p| s.dims()[p] != 1).collect();
        if moved.windows(2).all(|w| w[0] < w[1]) {
            return self.reshape(x, Shape::new(out));
        }
        self.push(Op::Permute { perm: perm.to_vec() }, vec![x], Shape::new(out))
    }

    pub fn concat(&mut self, xs: &[TensorId], axis: usize) -> Result<TensorId> {
        let first = match xs.first() {
            Some(&f) => self.shape(f).clone(),
            None => return shape_err("concat", "no inputs"),
        };
        let mut out = first.dims().to_vec();
        if axis >= first.rank() {
            return shape_err("concat", format!("axis {axis} out of range for {}", self.describe(xs)));
        }
        out[axis] = 0;
        for &x in xs {
            let s = self.shape(x);
            let fits = s.rank() == first.rank() && (0..s.rank()).all(|i| i == axis || s.dims()[i] == first.dims()[i]);
            if !fits {
                return shape_err("concat", format!("shapes differ off axis {axis}: {}", self.describe(xs)));
            }
            out[axis] += s.dims()[axis];
        }
        self.push(Op::Concat { axis }, xs.to_vec(), Shape::new(out))
    }

    pub fn slice(&mut self, x: TensorId, axis: usize, start: usize, end: usize) -> Result<TensorId> {
        let s = self.shape(x).clone();
        if axis >= s.rank() || start >= end || end > s.dims()[axis] {
            return shape_err("slice", format!("[{start}, {end}) on axis {axis} does not fit {}", self.describe(&[x])));
        }
        let mut out = s.dims().to_vec();
        out[axis] = end - start;
        self.push(Op::Slice { axis, start, end }, vec![x], Shape::new(out))
    }

    pub fn mean(&mut self, x: TensorId, axis: usize) -> Result<TensorId> {
        let s = self.shape(x).clone();
        if axis >= s.rank() || s.rank() == 1 {
            return shape_err("mean", format!("axis {axis} cannot be reduced in {}", self.describe(&[x])));
        }
        let mut out = s.dims().to_vec();
        out.remove(axis);
        self.push(Op::Mean { axis }, vec![x], Shape::new(out))
    }

    pub fn sinusoidal(&mut self, t: TensorId, p: Sinusoidal) -> Result<TensorId> {
        let s = self.shape(t).clone();
        if s.rank() != 1 {
            return shape_err("sinusoidal", format!("needs timesteps [B], got {}", self.describe(&[t])));
        }
        if p.dim < 2 || p.dim % 2 != 0 || p.dim / 2 <= p.denominator_shift || p.max_period <= 0.0 {
            return unsupported(
                "sinusoidal",
                format!("dim {} must be even and exceed 2 * shift {}, max_period positive", p.dim, p.denominator_shift),
            );
        }
        self.push(Op::Sinusoidal(p), vec![t], Shape::new([s.dims()[0], p.dim]))
    }
}

/// Widest head the attention kernels hold in registers; ViT-B, ConvNeXt-B and the DiT use 64.
pub const MAX_HEAD_DIM: usize = 128;

fn check_heads(op: &str, d: usize, heads: usize) -> Result<()> {
    if heads == 0 || d % heads != 0 {
        return shape_err(op, format!("width {d} is not divisible by {heads} heads"));
    }
    if d / heads > MAX_HEAD_DIM {
        return unsupported(op, format!("head dim {} exceeds the supported {MAX_HEAD_DIM}", d / heads));
    }
    Ok(())
}
