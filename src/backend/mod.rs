//! Backends: the CPU reference and the wgpu GPU backend execute the same [`Graph`] and plan.

pub mod cpu;
pub mod gpu;

use crate::error::{Error, Result};
use crate::graph::{Graph, Op, OpCost, TensorId, TensorKind};
use crate::tensor::Tensor;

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

/// Residual fusion, run by both backends at load after constant folding: `linear(x) + r` becomes one linear that
/// adds `r` as it writes its output, so the sum costs no op of its own, no dispatch and no second pass over the
/// tensor. Applies where the add is a plain one (alpha = beta = 1) of two equal shapes and the linear's output feeds
/// nothing else. The fused op takes the add's place in the order (every input of both is computed by then) and the
/// linear's name.
pub fn fuse_residuals(mut g: Graph) -> Graph {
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
        if node.op != (Op::Add { alpha: 1.0, beta: 1.0 }) || g.shape(node.inputs[0]) != g.shape(node.inputs[1]) {
            continue;
        }
        let (a, b) = (node.inputs[0], node.inputs[1]);
        let fusable = |t: TensorId| {
            producer.get(&t.0).copied().filter(|&p| {
                !remove[p] && uses[t.0] == 1 && matches!(g.nodes[p].op, Op::Linear { residual: false, .. })
            })
        };
        let Some((linear, r)) = fusable(a).map(|p| (p, b)).or_else(|| fusable(b).map(|p| (p, a))) else { continue };
        let Op::Linear { act, .. } = g.nodes[linear].op else { unreachable!("checked above") };
        let mut inputs = g.nodes[linear].inputs.clone();
        inputs.push(r);
        let name = g.nodes[linear].name.clone();
        let add = &mut g.nodes[i];
        add.op = Op::Linear { act, residual: true };
        add.inputs = inputs;
        add.name = name;
        remove[linear] = true;
    }
    let mut k = remove.into_iter();
    g.nodes.retain(|_| !k.next().unwrap_or(false));
    g
}
