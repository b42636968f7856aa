//! The CPU backend: every op in plain Rust, multithreaded with rayon, f32 (the GEMMs of linears and convolutions
//! optionally with bf16 operands: [`Precision`]). It is the reference that every GPU kernel is tested against, and
//! the fallback on machines without an adapter.
//!
//! Tensors are freed after their last reader, as the plan's lifetimes say, and their buffers reused by later ops.
//! In debug builds (the tests) every output starts as NaN, so an element a kernel forgets to write shows up in
//! every comparison; release builds skip that pass over a reused buffer (the perception writes 1 GB a step).

/// Defines `fn $name` whose body is compiled three times, for AVX-512, for AVX2 and for the baseline, the variant
/// picked at run time by the tier in use (`simd::Tier::current`): the crate is built for baseline x86-64, whose loops
/// vectorise only 4 lanes wide. Write the body's hot loops as plain `for` loops: an iterator adapter's fold is a
/// function of its own, which was seen not to be inlined, and then runs without the variant's features. Bodies use separate multiplies and adds (never fused),
/// so every variant gives the same bits.
macro_rules! multiversion {
    ($(#[$meta:meta])* $vis:vis fn $name:ident($($arg:ident: $ty:ty),* $(,)?) $body:block) => {
        $(#[$meta])*
        #[allow(clippy::too_many_arguments)]
        $vis fn $name($($arg: $ty),*) {
            #[inline(always)]
            #[allow(clippy::too_many_arguments)]
            fn body($($arg: $ty),*) $body
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f")]
                #[allow(clippy::too_many_arguments)]
                unsafe fn avx512($($arg: $ty),*) {
                    body($($arg),*)
                }
                #[target_feature(enable = "avx2")]
                #[allow(clippy::too_many_arguments)]
                unsafe fn avx2($($arg: $ty),*) {
                    body($($arg),*)
                }
                match $crate::backend::cpu::simd::Tier::current() {
                    // SAFETY: a tier is in use only where the CPU runs it (`simd::Tier::runs_here`).
                    $crate::backend::cpu::simd::Tier::Avx512 => return unsafe { avx512($($arg),*) },
                    // SAFETY: as above.
                    $crate::backend::cpu::simd::Tier::Avx2 => return unsafe { avx2($($arg),*) },
                    _ => {}
                }
            }
            body($($arg),*)
        }
    };
}

// The kernels are public so that benchmarks (and users) can time them without graph overhead.
pub mod attention;
pub mod bf16;
pub mod conv;
pub mod elementwise;
pub mod few_rows;
pub mod layout;
pub mod matmul;
pub mod norm;
pub mod precision;
pub mod probe;
pub mod simd;

pub use elementwise::{activation, broadcast_strides, erf};
pub use precision::Precision;

use super::{check_inputs, DispatchTime, Executable};
use crate::error::Result;
use crate::graph::planner::{self, Plan, PlanLimits};
use crate::graph::{Activation, Graph, Node, Op, TensorKind};
use crate::tensor::{Shape, Tensor};
use std::sync::Arc;

pub struct CpuExecutable {
    /// Weights are read from the graph itself, never copied.
    graph: Graph,
    plan: Plan,
    precision: Precision,
    /// Weights arranged at load for the kernel that reads them (linears, few-row matmuls, Winograd), by tensor id.
    prepared_weights: Vec<Option<PreparedWeight>>,
    /// `IMITDIFF_PROFILE=1`: print the time spent per op kind after every run; `=shapes`: per kind and input shapes.
    profile: Profile,
    /// Buffers of earlier runs, reused for outputs.
    pool: BufferPool,
}

/// A linear weight rearranged for the kernel that will read it.
#[derive(Clone)]
enum PreparedWeight {
    /// `matmul::block_columns`, for gemm.
    Blocks(Arc<Vec<f32>>),
    /// `few_rows::strip_columns`, for a weight only ever applied to a few rows (the action head's 16 queries).
    Strips(Arc<Vec<f32>>),
    /// One `few_rows::strip_columns` arrangement per batch of a matmul's constant b (the action head's per-head
    /// products with its attention weights, [heads, 16, 64] x [heads, 64, 512]).
    BatchStrips(Arc<Vec<Vec<f32>>>),
    /// `conv::winograd_filters` of a constant 3x3 convolution weight that `conv::winograd` runs.
    Winograd(Arc<Vec<f32>>),
    /// A linear weight rounded to bf16 pairs for `bf16::gemm`, at [`Precision::Bf16`].
    Bf16(Arc<bf16::PackedB>),
    /// `BatchStrips` at [`Precision::Bf16`]: each batch's b packed for `bf16::gemm`.
    BatchBf16(Arc<Vec<bf16::PackedB>>),
}

/// Rows from which a weight-streaming pass (all rows at once, `few_rows`) beats gemm here; below, the 16-row pass
/// would mostly compute padding.
const STREAMED_MIN_ROWS: usize = 4;

/// Freed tensor buffers, handed out again for new outputs. A run allocates and frees in the same pattern every
/// time, so from the second run on nothing is allocated: fresh large buffers were mapped and zeroed by the kernel
/// page by page (the perception's 1 GB of intermediates a step), and that cost more than some of the ops.
#[derive(Default)]
struct BufferPool {
    /// Freed buffers by capacity.
    free: std::collections::BTreeMap<usize, Vec<Vec<f32>>>,
}

impl BufferPool {
    /// A buffer of `n` elements: the smallest freed one that holds n and is not more than twice as large, or a new
    /// one. New elements are NaN; a reused buffer keeps its old values, except in debug builds, which poison it.
    fn take(&mut self, n: usize) -> Vec<f32> {
        let best = self.free.range_mut(n..=2 * n.max(1024)).find_map(|(_, bufs)| bufs.pop());
        let mut buf = best.unwrap_or_else(|| Vec::with_capacity(n));
        if cfg!(debug_assertions) {
            buf.clear();
        }
        buf.truncate(n);
        buf.resize(n, f32::NAN);
        buf
    }

    /// Takes the buffer back once no other tensor (a reshape) shares it.
    fn give(&mut self, buf: Arc<Vec<f32>>) {
        if let Ok(buf) = Arc::try_unwrap(buf) {
            self.free.entry(buf.capacity()).or_default().push(buf);
        }
    }
}

type Values = Vec<Option<Arc<Vec<f32>>>>;

/// A tensor's data during a run: a weight from the graph, anything else from the values computed so far.
fn value<'a>(g: &'a Graph, values: &'a Values, t: crate::graph::TensorId) -> &'a [f32] {
    match &g.info(t).kind {
        TensorKind::Weight(w) => &w.data,
        _ => values[t.0].as_deref().expect("computed before use (topological order)"),
    }
}

#[derive(Clone, Copy, PartialEq, Eq)]
enum Profile {
    Off,
    ByKind,
    ByShape,
}

impl CpuExecutable {
    pub fn new(graph: Graph) -> Result<Self> {
        Self::with_precision(graph, Precision::F32)
    }

    /// The graph with its linears' and convolutions' GEMMs at `precision`. Bf16 runs on any CPU, at speed only on
    /// one with AVX512-BF16 ([`Precision::runs_here`]; a policy takes it only there).
    pub fn with_precision(graph: Graph, precision: Precision) -> Result<Self> {
        simd::from_env()?; // a bad IMITDIFF_CPU is an error here, not silently the detected tier
        let graph = super::fuse_epilogues(super::fold_constants(graph));
        // The CPU has no binding limit; the plan is used for order and lifetimes.
        let plan =
            planner::plan(&graph, PlanLimits { max_binding_bytes: u64::MAX / 2, offset_alignment: 4, elem_bytes: 4 })?;
        // The rows each linear weight is applied to, over all its uses: a weight only ever applied to a few rows
        // is streamed by `few_rows`, any other goes to gemm.
        let mut row_range: Vec<Option<(usize, usize)>> = vec![None; graph.tensors.len()];
        for node in graph.nodes.iter().filter(|n| matches!(n.op, Op::Linear { .. })) {
            if let TensorKind::Weight(w) = &graph.info(node.inputs[1]).kind {
                let rows = graph.shape(node.inputs[0]).numel() / w.shape.dims()[1];
                let r = row_range[node.inputs[1].0].get_or_insert((rows, rows));
                *r = (r.0.min(rows), r.1.max(rows));
            }
        }
        let streamed = |(lo, hi): (usize, usize), n, k| {
            lo >= STREAMED_MIN_ROWS && hi <= few_rows::MAX_ROWS && few_rows::worthwhile(n, k)
        };
        let mut prepared_weights: Vec<Option<PreparedWeight>> = (0..graph.tensors.len())
            .map(|i| {
                let (range, TensorKind::Weight(w)) = (row_range[i]?, &graph.tensors[i].kind) else { return None };
                let (n, k) = (w.shape.dims()[0], w.shape.dims()[1]);
                Some(if precision == Precision::Bf16 {
                    PreparedWeight::Bf16(Arc::new(bf16::PackedB::linear_weight(&w.data, n, k)))
                } else if streamed(range, n, k) {
                    PreparedWeight::Strips(Arc::new(few_rows::strip_columns(&w.data, n, k)))
                } else {
                    PreparedWeight::Blocks(Arc::new(matmul::block_columns(&w.data, n, k)))
                })
            })
            .collect();
        // A matmul of few rows against a constant batched b: each batch's b streamed as a few-row linear weight,
        // on the SIMD tiers (the scalar tier leaves it to gemm's own SIMD, as for linears). The action head's
        // per-head products take half the time so (CTM 1 step 0.94-0.99 of its time, 2 EPYC cores, AVX2).
        for node in graph.nodes.iter().filter(|_| simd::Tier::current() != simd::Tier::Scalar) {
            let Op::MatMul { trans_b } = node.op else { continue };
            let (a, b) = (graph.shape(node.inputs[0]), graph.shape(node.inputs[1]));
            let TensorKind::Weight(w) = &graph.info(node.inputs[1]).kind else { continue };
            let (m, k, n) = (a.dim(-2), a.dim(-1), graph.shape(node.output).dim(-1));
            let batch = a.numel() / (m * k);
            if b.rank() < 3
                || m > few_rows::MAX_ROWS
                || m < STREAMED_MIN_ROWS
                || prepared_weights[node.inputs[1].0].is_some()
            {
                continue;
            }
            // few_rows and bf16's linear weights take PyTorch's [N, K] layout.
            let nk = |i: usize| -> Vec<f32> {
                let bi = &w.data[i * k * n..(i + 1) * k * n];
                if trans_b {
                    bi.to_vec()
                } else {
                    (0..n * k).map(|j| bi[(j % k) * n + j / k]).collect()
                }
            };
            prepared_weights[node.inputs[1].0] = Some(match precision {
                Precision::Bf16 => PreparedWeight::BatchBf16(Arc::new(
                    (0..batch).map(|i| bf16::PackedB::linear_weight(&nk(i), n, k)).collect(),
                )),
                Precision::F32 => PreparedWeight::BatchStrips(Arc::new(
                    (0..batch).map(|i| few_rows::strip_columns(&nk(i), n, k)).collect(),
                )),
            });
        }
        // A convolution weight Winograd runs: its filters transformed once.
        for node in &graph.nodes {
            let Op::Conv2d { stride, padding, groups, .. } = node.op else { continue };
            let TensorKind::Weight(w) = &graph.info(node.inputs[1]).kind else { continue };
            let s = conv::ConvShape::new(graph.shape(node.inputs[0]).dims(), w.shape.dims(), stride, padding, groups);
            if conv::winograd_fits(&s) && prepared_weights[node.inputs[1].0].is_none() {
                let u = conv::winograd_filters(&w.data, &s);
                prepared_weights[node.inputs[1].0] = Some(PreparedWeight::Winograd(Arc::new(u)));
            }
        }
        let profile = match std::env::var("IMITDIFF_PROFILE").as_deref() {
            Ok("shapes") => Profile::ByShape,
            Ok("" | "0") | Err(_) => Profile::Off,
            Ok(_) => Profile::ByKind,
        };
        Ok(CpuExecutable { graph, plan, precision, prepared_weights, profile, pool: BufferPool::default() })
    }

    pub fn graph(&self) -> &Graph {
        &self.graph
    }

    pub fn plan(&self) -> &Plan {
        &self.plan
    }

    pub fn precision(&self) -> Precision {
        self.precision
    }

    /// Runs and keeps every tensor, for debug comparisons: index by tensor id.
    pub fn run_keep_all(&mut self, inputs: &[Tensor]) -> Result<Vec<Option<Arc<Vec<f32>>>>> {
        self.execute(inputs, true)
    }

    fn execute(&mut self, inputs: &[Tensor], keep_all: bool) -> Result<Values> {
        self.execute_timed(inputs, keep_all, None)
    }

    fn execute_timed(
        &mut self,
        inputs: &[Tensor],
        keep_all: bool,
        times: Option<&mut Vec<(usize, f64)>>,
    ) -> Result<Values> {
        check_inputs(&self.graph, inputs)?;
        // The whole run happens on a pool thread: parallel loops then start without a cross-thread hand-off, and
        // a small op's single chunk runs inline. Called from outside the pool, every op paid ~50 us to wake it.
        let mut pool = std::mem::take(&mut self.pool);
        let values = rayon::scope(|_| self.execute_in_pool(inputs, keep_all, &mut pool, times));
        self.pool = pool;
        values
    }

    /// Runs the graph; with `times`, also records each op's wall time (node index, seconds).
    fn execute_in_pool(
        &self,
        inputs: &[Tensor],
        keep_all: bool,
        pool: &mut BufferPool,
        mut times: Option<&mut Vec<(usize, f64)>>,
    ) -> Result<Values> {
        let g = &self.graph;
        let mut values: Values = vec![None; g.tensors.len()];
        for (&id, t) in g.inputs.iter().zip(inputs) {
            let mut buf = pool.take(t.data.len());
            buf.copy_from_slice(&t.data);
            values[id.0] = Some(Arc::new(buf));
        }
        let mut timings: Vec<(String, std::time::Duration, usize)> = Vec::new();
        for (step, &n) in self.plan.order.iter().enumerate() {
            let node = &g.nodes[n];
            let started = (self.profile != Profile::Off || times.is_some()).then(std::time::Instant::now);
            let out = if node.op == Op::Reshape {
                values[node.inputs[0].0].clone().expect("reshape source computed")
            } else {
                let ins: Vec<&[f32]> = node.inputs.iter().map(|&i| value(g, &values, i)).collect();
                let mut out = pool.take(g.shape(node.output).numel());
                // A linear weight arranged at load; `run_node` arranges a computed one itself.
                let prepared = match node.op {
                    Op::Linear { .. } | Op::MatMul { .. } | Op::Conv2d { .. } => {
                        self.prepared_weights[node.inputs[1].0].as_ref()
                    }
                    _ => None,
                };
                let dims = |i: usize| g.shape(node.inputs[i]).dims();
                match (&node.op, prepared) {
                    (Op::Linear { act, .. }, Some(PreparedWeight::Blocks(w))) => {
                        let d = dims(1);
                        matmul::linear(ins[0], w, bias(node, &ins), *act, d[1], d[0], &mut out);
                        add_residual(node, &ins, &mut out);
                    }
                    (Op::Linear { act, .. }, Some(PreparedWeight::Strips(w))) => {
                        let d = dims(1);
                        let b = bias(node, &ins);
                        few_rows::linear(simd::Tier::current(), ins[0], w, b, *act, d[1], d[0], &mut out);
                        add_residual(node, &ins, &mut out);
                    }
                    (Op::MatMul { .. }, Some(PreparedWeight::BatchStrips(ws))) => {
                        let (k, n) = (dims(0)[dims(0).len() - 1], g.shape(node.output).dim(-1));
                        let m = ins[0].len() / (ws.len() * k);
                        let tier = simd::Tier::current();
                        use rayon::prelude::*;
                        out.par_chunks_mut(m * n)
                            .zip(ins[0].par_chunks(m * k))
                            .zip(ws.par_iter())
                            .for_each(|((o, a), w)| few_rows::linear(tier, a, w, None, None, k, n, o));
                    }
                    (Op::MatMul { .. }, Some(PreparedWeight::BatchBf16(ws))) => {
                        let (k, n) = (dims(0)[dims(0).len() - 1], g.shape(node.output).dim(-1));
                        let m = ins[0].len() / (ws.len() * k);
                        use rayon::prelude::*;
                        out.par_chunks_mut(m * n).zip(ins[0].par_chunks(m * k)).zip(ws.par_iter()).for_each(
                            |((o, a), w)| {
                                let a_view = matmul::View::row_major(k);
                                bf16::gemm(m, n, k, a, a_view, w, o, n, bf16::Start::Zero)
                            },
                        );
                    }
                    (Op::Conv2d { stride, padding, groups, act, .. }, Some(PreparedWeight::Winograd(u))) => {
                        let s = conv::ConvShape::new(dims(0), dims(1), *stride, *padding, *groups);
                        conv::winograd_at(self.precision, ins[0], u, bias(node, &ins), &s, &mut out);
                        epilogue(node, *act, &ins, &mut out);
                    }
                    (Op::Linear { act, .. }, Some(PreparedWeight::Bf16(w))) => {
                        let d = dims(1);
                        bf16::linear(ins[0], w, bias(node, &ins), *act, d[1], d[0], &mut out);
                        add_residual(node, &ins, &mut out);
                    }
                    (Op::Conv2d { stride, padding, groups, act, .. }, None) if self.precision == Precision::Bf16 => {
                        let s = conv::ConvShape::new(dims(0), dims(1), *stride, *padding, *groups);
                        conv::conv2d_at(self.precision, ins[0], ins[1], bias(node, &ins), &s, &mut out);
                        epilogue(node, *act, &ins, &mut out);
                    }
                    _ => run_node(g, node, &ins, &mut out),
                }
                Arc::new(out)
            };
            values[node.output.0] = Some(out);
            if let (Some(t), Some(times)) = (started, times.as_deref_mut()) {
                times.push((n, t.elapsed().as_secs_f64()));
            }
            if let Some(t) = started.filter(|_| self.profile != Profile::Off) {
                let key = match self.profile {
                    Profile::ByShape => {
                        let shapes: Vec<String> = node.inputs.iter().map(|i| g.shape(*i).to_string()).collect();
                        format!("{} {}", node.op.kind_name(), shapes.join(" "))
                    }
                    _ => node.op.kind_name().to_string(),
                };
                match timings.iter_mut().find(|p| p.0 == key) {
                    Some(p) => {
                        p.1 += t.elapsed();
                        p.2 += 1;
                    }
                    None => timings.push((key, t.elapsed(), 1)),
                }
            }
            if !keep_all {
                for &i in &node.inputs {
                    let dead = self.plan.lifetime[i.0].is_some_and(|(_, last)| last <= step);
                    if dead && !g.outputs.contains(&i) {
                        if let Some(buf) = values[i.0].take() {
                            pool.give(buf);
                        }
                    }
                }
            }
        }
        if self.profile != Profile::Off {
            timings.sort_by_key(|p| std::cmp::Reverse(p.1));
            let total: f64 = timings.iter().map(|p| p.1.as_secs_f64()).sum();
            eprintln!("cpu profile: {:.3} ms in {} ops", total * 1e3, self.plan.order.len());
            for (kind, t, count) in &timings {
                eprintln!("  {kind:<18} {:>10.3} ms  {count:>6} ops", t.as_secs_f64() * 1e3);
            }
        }
        Ok(values)
    }
}

impl Executable for CpuExecutable {
    fn run(&mut self, inputs: &[Tensor]) -> Result<Vec<Tensor>> {
        let values = self.execute(inputs, false)?;
        let outputs = self
            .graph
            .outputs
            .iter()
            .map(|&o| Tensor { shape: self.graph.shape(o).clone(), data: value(&self.graph, &values, o).to_vec() })
            .collect();
        values.into_iter().flatten().for_each(|buf| self.pool.give(buf));
        Ok(outputs)
    }

    fn backend_name(&self) -> String {
        let precision = if self.precision == Precision::F32 { String::new() } else { format!(", {}", self.precision) };
        format!("cpu ({} threads, {}{precision})", rayon::current_num_threads(), simd::Tier::current())
    }

    fn profile(&mut self, inputs: &[Tensor]) -> Result<Vec<DispatchTime>> {
        let mut times = Vec::new();
        let values = self.execute_timed(inputs, false, Some(&mut times))?;
        values.into_iter().flatten().for_each(|buf| self.pool.give(buf));
        let g = &self.graph;
        Ok(times.into_iter().map(|(n, s)| DispatchTime::of(g, n, g.nodes[n].op.kind_name(), s)).collect())
    }
}

/// Executes one op on plain row-major tensors (PyTorch layouts). Shapes were validated when the graph was built. A linear layer's weight (ins[1]) is [K, N].
/// A linear's bias among its input values.
fn bias<'a>(node: &Node, ins: &[&'a [f32]]) -> Option<&'a [f32]> {
    node.bias_and_residual().0.map(|_| ins[2])
}

/// A fused linear's or convolution's residual, added to its output while that is still in cache.
fn add_residual(node: &Node, ins: &[&[f32]], out: &mut [f32]) {
    if node.bias_and_residual().1.is_some() {
        elementwise::add_in_place(out, ins[ins.len() - 1]);
    }
}

/// A fused convolution's activation, then its residual.
fn epilogue(node: &Node, act: Option<Activation>, ins: &[&[f32]], out: &mut [f32]) {
    if let Some(a) = act {
        elementwise::apply_activation(out, a);
    }
    add_residual(node, ins, out);
}

pub fn run_node(g: &Graph, node: &Node, ins: &[&[f32]], out: &mut [f32]) {
    let shape = |i: usize| -> &Shape { g.shape(node.inputs[i]) };
    let os = g.shape(node.output);
    match &node.op {
        Op::Linear { act, .. } => {
            let ws = shape(1).dims();
            let blocked = matmul::block_columns(ins[1], ws[0], ws[1]);
            matmul::linear(ins[0], &blocked, bias(node, ins), *act, ws[1], ws[0], out);
            add_residual(node, ins, out);
        }
        Op::MatMul { trans_b } => {
            let (sa, sb) = (shape(0), shape(1));
            let (m, k) = (sa.dim(-2), sa.dim(-1));
            let n = os.dim(-1);
            let batch = sa.numel() / (m * k);
            matmul::matmul(ins[0], ins[1], batch, m, k, n, *trans_b, sb.rank() > 2, out)
        }
        Op::Conv2d { stride, padding, groups, act, .. } => {
            let (xs, ws) = (shape(0).dims(), shape(1).dims());
            let s = conv::ConvShape::new(xs, ws, *stride, *padding, *groups);
            conv::conv2d(ins[0], ins[1], bias(node, ins), &s, out);
            epilogue(node, *act, ins, out);
        }
        Op::ConvTranspose2d { stride, padding } => {
            let s = conv::ConvShape::transposed(shape(0).dims(), shape(1).dims(), os.dims(), *stride, *padding);
            conv::conv_transpose2d(ins[0], ins[1], ins.get(2).copied(), &s, out)
        }
        Op::LayerNorm { eps } => {
            norm::layer_norm(ins[0], ins.get(1).copied(), ins.get(2).copied(), os.last(), *eps, out)
        }
        Op::LayerNorm2d { eps } => {
            let d = os.dims();
            norm::layer_norm2d(ins[0], ins.get(1).copied(), ins.get(2).copied(), [d[0], d[1], d[2], d[3]], *eps, out)
        }
        Op::Unary(act) => elementwise::unary(ins[0], *act, out),
        Op::Add { alpha, beta } => {
            elementwise::binary(ins[0], shape(0), ins[1], shape(1), os, |a, b| alpha * a + beta * b, out)
        }
        Op::Mul => elementwise::binary(ins[0], shape(0), ins[1], shape(1), os, |a, b| a * b, out),
        Op::Scale(f) => elementwise::map(ins[0], |x| x * f, out),
        Op::Clamp { lo, hi } => elementwise::map(ins[0], |x| x.clamp(*lo, *hi), out),
        Op::Step { threshold, inclusive } => {
            let t = *threshold;
            if *inclusive {
                elementwise::map(ins[0], |x| (x >= t) as u8 as f32, out)
            } else {
                elementwise::map(ins[0], |x| (x > t) as u8 as f32, out)
            }
        }
        Op::Dilate { radius } => {
            let xs = shape(0).dims();
            layout::dilate(ins[0], xs[2], xs[3], *radius, out)
        }
        Op::Softmax => elementwise::softmax(ins[0], os.last(), out),
        Op::Attention { heads, scale, split, cols } => {
            use attention::KeySegment;
            // Packed inputs are read from their columns on, rows as wide as the input.
            let seg = |i: usize| KeySegment { k: &ins[i][cols.k..], v: &ins[i + 1][cols.v..], len: shape(i).dims()[1] };
            let (segments, mask) =
                if *split { (vec![seg(1), seg(3)], None) } else { (vec![seg(1)], ins.get(3).copied()) };
            let sq = shape(0).dims();
            let lk = segments.iter().map(|s| s.len).sum::<usize>();
            let mask_strides =
                if mask.is_some() { crate::graph::attention_mask_strides(shape(3).dims()) } else { [0, 0] };
            let s = attention::AttentionShape {
                lq: sq[1],
                lk,
                d: os.last(),
                heads: *heads,
                scale: *scale,
                mask_strides,
                q_stride: sq[2],
                kv_stride: shape(1).last(),
            };
            attention::attention(&ins[0][cols.q..], &segments, mask, &s, out)
        }
        Op::GroupedAttention { heads, scale } => {
            let sk = shape(1).dims();
            attention::grouped_attention(ins[0], ins[1], ins[2], sk[2], sk[3], *heads, *scale, out)
        }
        Op::UpsampleNearest { size } => {
            let xs = shape(0).dims();
            layout::upsample_nearest(ins[0], xs[2], xs[3], size[0], size[1], out)
        }
        Op::Resample { axis, size } => {
            let d = shape(0).dims();
            let inner = if *axis == 2 { d[3] } else { 1 };
            layout::resample(ins[0], d[*axis], inner, *size, out)
        }
        Op::ResizeBilinear { size } => {
            let xs = shape(0).dims();
            layout::resize_bilinear(ins[0], xs[2], xs[3], size[0], size[1], out)
        }
        Op::Reshape => out.copy_from_slice(ins[0]),
        Op::Permute { perm } => {
            let st = shape(0).strides();
            let src_strides: Vec<usize> = perm.iter().map(|&p| st[p]).collect();
            layout::copy_strided(ins[0], os.dims(), &src_strides, 0, out)
        }
        Op::Slice { axis, start, .. } => {
            let st = shape(0).strides();
            layout::copy_strided(ins[0], os.dims(), &st, start * st[*axis], out)
        }
        Op::Concat { axis } => {
            // Each part is a block of rows [outer, part_axis * inner] inside the output's [outer, axis * inner].
            let inner: usize = os.dims()[axis + 1..].iter().product();
            let outer: usize = os.dims()[..*axis].iter().product();
            let row = os.dims()[*axis] * inner;
            let mut col = 0;
            for (i, part) in ins.iter().enumerate() {
                let w = shape(i).dims()[*axis] * inner;
                for o in 0..outer {
                    out[o * row + col..o * row + col + w].copy_from_slice(&part[o * w..(o + 1) * w]);
                }
                col += w;
            }
        }
        Op::Mean { axis } => {
            let d = shape(0).dims();
            let inner: usize = d[axis + 1..].iter().product();
            layout::mean(ins[0], d[*axis], inner, out)
        }
        Op::Sinusoidal(p) => layout::sinusoidal(ins[0], p, out),
    }
}
