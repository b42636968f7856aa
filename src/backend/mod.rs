//! Backends: the CPU reference and the wgpu GPU backend execute the same [`Graph`] and plan.

pub mod cpu;
pub mod gpu;

use crate::error::{Error, Result};
use crate::graph::{Graph, Op, OpCost, TensorId, TensorKind};
use crate::tensor::Tensor;

/// A process-wide override of a setting that each policy's config chooses (the GPU's storage precision, the CPU's
/// GEMM precision): none, or a value forced from code or read once from an environment variable. The value is kept
/// as its enum index.
pub(crate) struct Override {
    var: &'static str,
    /// 0 not read yet, 1 none, 2 + index forced.
    state: std::sync::atomic::AtomicU8,
}

impl Override {
    pub(crate) const fn new(var: &'static str) -> Override {
        Override { var, state: std::sync::atomic::AtomicU8::new(0) }
    }

    /// The forced value's index: the one `force` set, else the variable's, read the first time through `parse`
    /// (its error, if any, named after the variable), else None.
    pub(crate) fn get(&self, parse: impl FnOnce(&str) -> Result<u8>) -> Result<Option<u8>> {
        use std::sync::atomic::Ordering;
        match self.state.load(Ordering::Relaxed) {
            0 => {
                let value = std::env::var(self.var).unwrap_or_default();
                let forced = match value.trim() {
                    "" => None,
                    value => Some(parse(value).map_err(|e| match e {
                        Error::Config { msg, .. } => Error::Config { field: self.var.into(), msg },
                        e => e,
                    })?),
                };
                self.state.store(forced.map_or(1, |i| i + 2), Ordering::Relaxed);
                Ok(forced)
            }
            1 => Ok(None),
            state => Ok(Some(state - 2)),
        }
    }

    pub(crate) fn force(&self, index: u8) {
        self.state.store(index + 2, std::sync::atomic::Ordering::Relaxed);
    }
}

/// A graph loaded onto a backend, ready to run many times.
pub trait Executable {
    /// Runs the graph on `inputs`, given in the order the graph declared them, and returns its outputs in the order
    /// they were marked.
    fn run(&mut self, inputs: &[Tensor]) -> Result<Vec<Tensor>>;
    /// Name of the backend, for logs and benchmark tables.
    fn backend_name(&self) -> String;
    /// Runs once and times every dispatch (GPU) or op (CPU), in execution order.
    fn profile(&mut self, inputs: &[Tensor]) -> Result<Vec<DispatchTime>>;
}

/// A device's peak rates as its probes achieve them (`cpu::probe`, `gpu::probe`): the roofline's denominators.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Peaks {
    /// f32 FMA throughput, GFLOP/s (an FMA counts two).
    pub gflops: f64,
    /// Streaming copy, GB/s of bytes read plus bytes written.
    pub gbps: f64,
}

/// One dispatch's (GPU) or op's (CPU) time in a profiled run, with what it computed.
#[derive(Clone, Debug)]
pub struct DispatchTime {
    /// The op's name in the graph.
    pub op: String,
    /// The kernel: its WGSL entry point (for example `matmul_vec4`) on the GPU, the op kind on the CPU.
    pub kernel: &'static str,
    /// The op's input shapes, for example `[1, 16, 64] [64, 64] [64]`.
    pub shapes: String,
    pub cost: OpCost,
    pub seconds: f64,
}

impl DispatchTime {
    pub(crate) fn of(g: &Graph, node: usize, kernel: &'static str, seconds: f64) -> DispatchTime {
        let n = &g.nodes[node];
        let shapes: Vec<String> = n.inputs.iter().map(|&t| g.shape(t).to_string()).collect();
        DispatchTime { op: n.name.clone(), kernel, shapes: shapes.join(" "), cost: g.cost(n), seconds }
    }
}

/// Checks run inputs against the graph's declared inputs: count, shapes, and NaN (which would silently poison every
/// output). Infinities pass: -inf is how an additive attention mask hides a key.
pub fn check_inputs(graph: &Graph, inputs: &[Tensor]) -> Result<()> {
    if inputs.len() != graph.inputs.len() {
        return Err(Error::Input {
            name: "<inputs>".into(),
            msg: format!("the graph takes {} inputs but {} were given", graph.inputs.len(), inputs.len()),
        });
    }
    for (&id, t) in graph.inputs.iter().zip(inputs) {
        check_input(graph.info(id), t)?;
    }
    Ok(())
}

/// One input against its declaration: shape, and no NaN.
pub(crate) fn check_input(info: &crate::graph::TensorInfo, t: &Tensor) -> Result<()> {
    if t.shape != info.shape || t.data.len() != info.shape.numel() {
        return Err(Error::Input {
            name: info.name.clone(),
            msg: format!("expected shape {}, got {} with {} values", info.shape, t.shape, t.data.len()),
        });
    }
    if let Some(i) = t.data.iter().position(|v| v.is_nan()) {
        return Err(Error::Input { name: info.name.clone(), msg: format!("element {i} is {}", t.data[i]) });
    }
    Ok(())
}

/// Constant folding, run by both backends at load: an op whose inputs are all weights is computed once, on the CPU,
/// and becomes a weight. The action head's time embeddings and their key / value projections are such ops: they
/// depend only on the sampler's fixed schedule, so no run ever computes them again.
pub fn fold_constants(mut g: Graph) -> Graph {
    let is_const = |g: &Graph, t: crate::graph::TensorId| matches!(g.info(t).kind, TensorKind::Weight(_));
    let mut keep = Vec::with_capacity(g.nodes.len());
    for i in 0..g.nodes.len() {
        let node = &g.nodes[i];
        if !node.inputs.iter().all(|&t| is_const(&g, t)) {
            keep.push(true);
            continue;
        }
        let ins: Vec<&[f32]> = node
            .inputs
            .iter()
            .map(|&t| match &g.info(t).kind {
                TensorKind::Weight(w) => w.data.as_slice(),
                _ => unreachable!("checked above"),
            })
            .collect();
        let shape = g.shape(node.output).clone();
        let mut out = vec![f32::NAN; shape.numel()];
        cpu::run_node(&g, node, &ins, &mut out);
        let output = node.output;
        g.tensors[output.0].kind = TensorKind::Weight(Tensor { shape, data: out });
        keep.push(false);
    }
    let mut k = keep.into_iter();
    g.nodes.retain(|_| k.next().unwrap_or(true));
    g
}

/// Epilogue fusion, run by both backends at load after constant folding: an activation or a residual add after a
/// linear or a dense convolution (groups 1) is done by that op as it writes its output, so it costs no op of its
/// own, no dispatch and no second pass over the tensor:
/// - `act(linear(x))` becomes a linear with that activation, where it has none yet and no residual;
/// - `linear(x) + r` becomes one linear that adds `r` last, where the add is a plain one (alpha = beta = 1) of two
///   equal shapes; after the first, `r + act(linear(x))` becomes one op too (ConvNeXt's MLP, MBConv).
///
/// Each applies only where the producer's output feeds nothing else. The fused op takes the later op's place in
/// the order (every input of both is computed by then) and the producer's name.
pub fn fuse_epilogues(mut g: Graph) -> Graph {
    let mut uses = vec![0usize; g.tensors.len()];
    for n in &g.nodes {
        for &t in &n.inputs {
            uses[t.0] += 1;
        }
    }
    for &t in &g.outputs {
        uses[t.0] += 1;
    }
    let producer: std::collections::HashMap<usize, usize> =
        g.nodes.iter().enumerate().map(|(i, n)| (n.output.0, i)).collect();
    let mut remove = vec![false; g.nodes.len()];
    for i in 0..g.nodes.len() {
        let node = &g.nodes[i];
        // The op computing t, where it can take the epilogue and t is used by this node alone.
        let fusable = |t: TensorId, adding_act: bool| {
            producer
                .get(&t.0)
                .copied()
                .filter(|&p| !remove[p] && uses[t.0] == 1 && takes_epilogue(&g.nodes[p].op, adding_act))
        };
        let (p, fused_op, extra) = match node.op {
            Op::Unary(a) => {
                let Some(p) = fusable(node.inputs[0], true) else { continue };
                (p, with_epilogue(&g.nodes[p].op, Some(a), false), None)
            }
            Op::Add { alpha, beta }
                if alpha == 1.0 && beta == 1.0 && g.shape(node.inputs[0]) == g.shape(node.inputs[1]) =>
            {
                let (a, b) = (node.inputs[0], node.inputs[1]);
                let Some((p, r)) = fusable(a, false).map(|p| (p, b)).or_else(|| fusable(b, false).map(|p| (p, a)))
                else {
                    continue;
                };
                (p, with_epilogue(&g.nodes[p].op, None, true), Some(r))
            }
            _ => continue,
        };
        let mut inputs = g.nodes[p].inputs.clone();
        inputs.extend(extra);
        let name = g.nodes[p].name.clone();
        let later = &mut g.nodes[i];
        later.op = fused_op;
        later.inputs = inputs;
        later.name = name;
        remove[p] = true;
    }
    let mut k = remove.into_iter();
    g.nodes.retain(|_| !k.next().unwrap_or(false));
    g
}

/// Whether `op` can take an epilogue (an activation when `adding_act`, else a residual): a linear or a dense
/// convolution with no residual yet, and no activation yet where one is to be added.
fn takes_epilogue(op: &Op, adding_act: bool) -> bool {
    match op {
        Op::Linear { act, residual: false } | Op::Conv2d { groups: 1, act, residual: false, .. } => {
            !(adding_act && act.is_some())
        }
        _ => false,
    }
}

/// `op` (one that `takes_epilogue`) with the activation `new_act` where given, and the residual where `residual`.
fn with_epilogue(op: &Op, new_act: Option<crate::graph::Activation>, residual: bool) -> Op {
    let mut op = op.clone();
    match &mut op {
        Op::Linear { act, residual: r } | Op::Conv2d { act, residual: r, .. } => {
            *act = new_act.or(*act);
            *r |= residual;
        }
        _ => unreachable!("takes_epilogue checked the op"),
    }
    op
}
