//! The planner: execution order, tensor lifetimes, and placement of every input and intermediate into a few
//! reused arena buffers ("slabs").
//!
//! Algorithm (greedy by size, as TFLite's and ggml's allocators): only ops that an output depends on are kept, in
//! topological order. A tensor lives from the step that writes it (step 0 for inputs) to its last reader (the end
//! for outputs); a reshape is a view, so it shares its source's storage and extends that storage's lifetime. Storage
//! blocks are placed largest first, each at the lowest offset where it overlaps no already-placed block whose
//! lifetime intersects its own; a block that would end past the binding limit goes to the next slab. Offsets are
//! aligned to the device's storage offset alignment, so every tensor can be bound on its own. A single tensor larger
//! than the binding limit is refused here, at load time.

use super::{Graph, Op, TensorId, TensorKind};
use crate::error::{Error, Result};

#[derive(Clone, Copy, Debug)]
pub struct PlanLimits {
    /// Largest range one binding may cover (max_storage_buffer_binding_size); also the slab size cap.
    pub max_binding_bytes: u64,
    /// min_storage_buffer_offset_alignment.
    pub offset_alignment: u64,
    /// Bytes of one stored element: 4 for f32, 2 for the GPU's f16 tier.
    pub elem_bytes: u64,
}

impl Default for PlanLimits {
    fn default() -> Self {
        // The WebGPU defaults, which many real devices have.
        PlanLimits { max_binding_bytes: 128 << 20, offset_alignment: 256, elem_bytes: 4 }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Placement {
    pub slab: usize,
    pub offset: u64,
    /// Bytes of the tensor itself, rounded up to 4 (the granularity of buffer copies and bindings).
    pub bytes: u64,
}

#[derive(Clone, Debug)]
pub struct Plan {
    /// Indices into `graph.nodes`, in execution order.
    pub order: Vec<usize>,
    /// For every tensor: where it lives in the arena (inputs and intermediates), or None (weights, dead tensors).
    pub placement: Vec<Option<Placement>>,
    /// For every tensor: its live range [first, last] in steps of `order` (None for weights and dead tensors).
    pub lifetime: Vec<Option<(usize, usize)>>,
    pub slab_bytes: Vec<u64>,
    /// Bytes the arena really takes (sum of slabs).
    pub arena_bytes: u64,
    /// The largest number of bytes live at one step: no placement can do better.
    pub peak_live_bytes: u64,
    /// Sum of all inputs and intermediates, as if nothing were reused.
    pub total_bytes: u64,
}

impl Plan {
    /// Slab and byte range of a tensor; panics only on a weight, which has its own buffer (an internal bug).
    pub fn range(&self, t: TensorId) -> Placement {
        self.placement[t.0].expect("tensor has no arena placement")
    }
}

fn align_up(x: u64, a: u64) -> u64 {
    x.div_ceil(a) * a
}

/// The tensor whose storage `t` uses: itself, or the source of the chain of reshapes that made it.
pub fn storage_root(graph: &Graph, producer: &[Option<usize>], mut t: TensorId) -> TensorId {
    while let Some(n) = producer[t.0] {
        let node = &graph.nodes[n];
        if node.op != Op::Reshape || matches!(graph.tensors[node.inputs[0].0].kind, TensorKind::Weight(_)) {
            break;
        }
        t = node.inputs[0];
    }
    t
}

pub fn producers(graph: &Graph) -> Vec<Option<usize>> {
    let mut p = vec![None; graph.tensors.len()];
    for (i, n) in graph.nodes.iter().enumerate() {
        p[n.output.0] = Some(i);
    }
    p
}

pub fn plan(graph: &Graph, limits: PlanLimits) -> Result<Plan> {
    if graph.outputs.is_empty() {
        return Err(Error::Plan { tensor: "<graph>".into(), msg: "the graph has no outputs".into() });
    }
    let producer = producers(graph);

    // Ops needed by an output, in topological order (depth-first post-order; builder order is already a valid
    // topological order, the walk only drops what nobody reads).
    let mut order = Vec::new();
    let mut state = vec![0u8; graph.nodes.len()]; // 0 unvisited, 1 on stack, 2 done
    for &out in &graph.outputs {
        if let Some(n) = producer[out.0] {
            let mut stack = vec![(n, false)];
            while let Some((n, expanded)) = stack.pop() {
                if expanded {
                    state[n] = 2;
                    order.push(n);
                    continue;
                }
                if state[n] != 0 {
                    continue;
                }
                state[n] = 1;
                stack.push((n, true));
                for &i in graph.nodes[n].inputs.iter().rev() {
                    if let Some(p) = producer[i.0] {
                        if state[p] == 0 {
                            stack.push((p, false));
                        }
                    }
                }
            }
        }
    }

    // Lifetimes of storage roots.
    let nt = graph.tensors.len();
    let end = order.len().max(1) - 1;
    let mut lifetime: Vec<Option<(usize, usize)>> = vec![None; nt];
    let touch = |lt: &mut Vec<Option<(usize, usize)>>, t: TensorId, step: usize| {
        let r = storage_root(graph, &producer, t);
        if matches!(graph.tensors[r.0].kind, TensorKind::Weight(_)) {
            return;
        }
        let e = lt[r.0].get_or_insert((step, step));
        e.0 = e.0.min(step);
        e.1 = e.1.max(step);
    };
    for &i in &graph.inputs {
        touch(&mut lifetime, i, 0);
    }
    for (step, &n) in order.iter().enumerate() {
        let node = &graph.nodes[n];
        touch(&mut lifetime, node.output, step);
        for &i in &node.inputs {
            touch(&mut lifetime, i, step);
        }
    }
    for &o in &graph.outputs {
        touch(&mut lifetime, o, end);
    }

    // Greedy by size.
    let stored = |t: usize| (graph.tensors[t].shape.numel() as u64 * limits.elem_bytes).div_ceil(4) * 4;
    let align = limits.offset_alignment.max(4);
    let mut roots: Vec<usize> = (0..nt).filter(|&t| lifetime[t].is_some()).collect();
    for &t in &roots {
        let bytes = stored(t);
        if bytes > limits.max_binding_bytes {
            return Err(Error::Plan {
                tensor: graph.tensors[t].name.clone(),
                msg: format!(
                    "shape {} needs {bytes} bytes, more than the device's max_storage_buffer_binding_size {}; use a smaller batch or resolution, or a device with a larger limit",
                    graph.tensors[t].shape, limits.max_binding_bytes
                ),
            });
        }
    }
    roots.sort_by_key(|&t| (std::cmp::Reverse(stored(t)), t));
    let steps = end + 1;
    let mut placement: Vec<Option<Placement>> = vec![None; nt];
    let mut slabs: Vec<LiveBlocks> = Vec::new();
    let mut slab_bytes: Vec<u64> = Vec::new();
    let mut busy = Vec::new();
    for &t in &roots {
        let bytes = stored(t);
        let size = align_up(bytes, align);
        let (a0, a1) = lifetime[t].unwrap();
        let mut slab = 0;
        let offset = loop {
            if slabs.len() <= slab {
                slabs.push(LiveBlocks::new(steps));
            }
            // Blocks in this slab that are live at the same time, by offset.
            busy.clear();
            slabs[slab].overlapping(a0, a1, &mut busy);
            busy.sort_unstable();
            let mut candidate = 0u64;
            for &(s, e) in &busy {
                if candidate + size <= s {
                    break;
                }
                candidate = candidate.max(e);
            }
            if candidate + bytes <= limits.max_binding_bytes {
                break candidate;
            }
            slab += 1;
        };
        if slab_bytes.len() <= slab {
            slab_bytes.resize(slab + 1, 0);
        }
        slab_bytes[slab] = slab_bytes[slab].max(align_up(offset + bytes, 4));
        placement[t] = Some(Placement { slab, offset, bytes });
        slabs[slab].insert(a0, a1, (offset, offset + size));
    }

    // Views take their root's placement.
    for t in 0..nt {
        if producer[t].is_some() && lifetime[t].is_none() {
            let r = storage_root(graph, &producer, TensorId(t));
            if r.0 != t {
                placement[t] = placement[r.0];
                lifetime[t] = lifetime[r.0];
            }
        }
    }

    // Bytes live at each step, by a sweep over the lifetimes' ends.
    let mut delta = vec![0i128; end + 2];
    for &t in &roots {
        let (a, b) = lifetime[t].unwrap();
        delta[a] += stored(t) as i128;
        delta[b + 1] -= stored(t) as i128;
    }
    let (mut live, mut peak_live_bytes) = (0i128, 0u64);
    for d in &delta[..=end] {
        live += d;
        peak_live_bytes = peak_live_bytes.max(live as u64);
    }
    let total_bytes = roots.iter().map(|&t| stored(t)).sum();
    let arena_bytes = slab_bytes.iter().sum();
    Ok(Plan { order, placement, lifetime, slab_bytes, arena_bytes, peak_live_bytes, total_bytes })
}

/// The placed blocks of one slab, indexed by lifetime: a segment tree over the steps in which each block's
/// lifetime is stored at the O(log steps) nodes that tile it, so finding the blocks live during a lifetime costs
/// O((k + 1) log steps) for k of them instead of a scan of every block placed (which made load time quadratic in
/// a sampler's steps).
struct LiveBlocks {
    steps: usize,
    /// Per node, the byte ranges of the blocks whose lifetime covers the node's whole range.
    here: Vec<Vec<(u64, u64)>>,
    /// Per node, whether it or a descendant holds a block (so a query skips empty subtrees).
    any: Vec<bool>,
}

impl LiveBlocks {
    fn new(steps: usize) -> LiveBlocks {
        let nodes = 4 * steps.max(1);
        LiveBlocks { steps: steps.max(1), here: vec![Vec::new(); nodes], any: vec![false; nodes] }
    }

    fn insert(&mut self, a: usize, b: usize, range: (u64, u64)) {
        self.insert_at(1, 0, self.steps - 1, a, b, range);
    }

    fn insert_at(&mut self, node: usize, lo: usize, hi: usize, a: usize, b: usize, range: (u64, u64)) {
        if b < lo || hi < a {
            return;
        }
        self.any[node] = true;
        if a <= lo && hi <= b {
            self.here[node].push(range);
            return;
        }
        let mid = (lo + hi) / 2;
        self.insert_at(2 * node, lo, mid, a, b, range);
        self.insert_at(2 * node + 1, mid + 1, hi, a, b, range);
    }

    /// Appends the byte range of every block live at some step of [a, b] (a block may appear more than once).
    fn overlapping(&self, a: usize, b: usize, out: &mut Vec<(u64, u64)>) {
        self.collect(1, 0, self.steps - 1, a, b, out);
    }

    fn collect(&self, node: usize, lo: usize, hi: usize, a: usize, b: usize, out: &mut Vec<(u64, u64)>) {
        if b < lo || hi < a || !self.any[node] {
            return;
        }
        // Blocks stored here cover [lo, hi], which meets [a, b].
        out.extend_from_slice(&self.here[node]);
        if lo < hi {
            let mid = (lo + hi) / 2;
            self.collect(2 * node, lo, mid, a, b, out);
            self.collect(2 * node + 1, mid + 1, hi, a, b, out);
        }
    }
}
