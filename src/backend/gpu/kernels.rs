//! How each op becomes GPU dispatches: which kernel, its uniform parameters (laid out as the WGSL structs), its
//! bindings, and its workgroup counts. Pure data: the executor turns these into pipelines and bind groups once, at
//! load.

use super::Precision;
use crate::error::{unsupported, Result};
use crate::graph::{Graph, Node, Op, TensorId};
use crate::tensor::{Shape, MAX_RANK};

/// Every kernel file, embedded at build time: the modules, and the parts `shader_source` assembles them with
/// (common.wgsl before each, `PREPENDED`, a `REDUCED` file's reduction, the `SUBGROUP_EXTENSIONS`).
pub const SHADER_FILES: [(&str, &str); 16] = [
    ("common.wgsl", include_str!("../../../shaders/common.wgsl")),
    ("elementwise.wgsl", include_str!("../../../shaders/elementwise.wgsl")),
    ("layout.wgsl", include_str!("../../../shaders/layout.wgsl")),
    ("norm.wgsl", include_str!("../../../shaders/norm.wgsl")),
    ("norm_subgroup.wgsl", include_str!("../../../shaders/norm_subgroup.wgsl")),
    ("block.wgsl", include_str!("../../../shaders/block.wgsl")),
    ("block_subgroup.wgsl", include_str!("../../../shaders/block_subgroup.wgsl")),
    ("matmul.wgsl", include_str!("../../../shaders/matmul.wgsl")),
    ("matmul_subgroup.wgsl", include_str!("../../../shaders/matmul_subgroup.wgsl")),
    ("conv.wgsl", include_str!("../../../shaders/conv.wgsl")),
    ("attention.wgsl", include_str!("../../../shaders/attention.wgsl")),
    ("attention_subgroup.wgsl", include_str!("../../../shaders/attention_subgroup.wgsl")),
    ("probe.wgsl", include_str!("../../../shaders/probe.wgsl")),
    ("few_rows.wgsl", include_str!("../../../shaders/few_rows.wgsl")),
    ("reduce_workgroup.wgsl", include_str!("../../../shaders/reduce_workgroup.wgsl")),
    ("reduce_subgroup.wgsl", include_str!("../../../shaders/reduce_subgroup.wgsl")),
];

/// Files whose kernels end in a reduction across the workgroup, and so take their entry point from
/// reduce_subgroup.wgsl (subgroupAdd, where the adapter has SUBGROUP) or reduce_workgroup.wgsl (workgroup memory).
pub const REDUCED: [&str; 1] = ["few_rows.wgsl"];

/// The reduction files: parts of a `REDUCED` kernel's module, never modules of their own.
pub const REDUCTIONS: [&str; 2] = ["reduce_workgroup.wgsl", "reduce_subgroup.wgsl"];

/// Parts of a file's module that come before it (after common.wgsl): (file, parts).
pub const PREPENDED: [(&str, &[&str]); 1] = [("matmul.wgsl", &["block.wgsl"])];

/// Kernels that need subgroup operations, appended to a file's module when it is compiled for a device with them:
/// (file, parts, in order).
pub const SUBGROUP_EXTENSIONS: [(&str, &[&str]); 3] = [
    ("matmul.wgsl", &["block_subgroup.wgsl", "matmul_subgroup.wgsl"]),
    ("attention.wgsl", &["block.wgsl", "block_subgroup.wgsl", "attention_subgroup.wgsl"]),
    ("norm.wgsl", &["norm_subgroup.wgsl"]),
];

/// Files that are parts of other files' modules, never modules of their own.
pub fn is_part(file: &str) -> bool {
    file == "common.wgsl"
        || REDUCTIONS.contains(&file)
        || PREPENDED.iter().chain(&SUBGROUP_EXTENSIONS).any(|(_, parts)| parts.contains(&file))
}

/// Whether a kernel file's module differs on a device with subgroups (its reduction, or an extension).
pub fn has_subgroup_variant(file: &str) -> bool {
    REDUCED.contains(&file) || SUBGROUP_EXTENSIONS.iter().any(|(f, _)| *f == file)
}

/// The source of one kernel file as the device compiles it: the precision's header, common.wgsl, its `PREPENDED`
/// parts, the file, for a `REDUCED` file its reduction (by subgroups when `subgroups`), and with `subgroups` its
/// `SUBGROUP_EXTENSIONS`. wgpu's WGSL takes the subgroup builtins without `enable subgroups;` (which naga does not
/// parse yet) on a device opened with SUBGROUP.
pub fn shader_source(file: &str, precision: Precision, subgroups: bool) -> String {
    let get = |name: &str| SHADER_FILES.iter().find(|(f, _)| *f == name).map(|(_, s)| *s).expect("known shader file");
    let parts = |table: &[(&str, &[&str])]| -> Vec<&str> {
        table.iter().filter(|(f, _)| *f == file).flat_map(|(_, parts)| parts.iter().map(|p| get(p))).collect()
    };
    let mut module = vec![precision.header(), get("common.wgsl")];
    module.extend(parts(&PREPENDED));
    module.push(get(file));
    if REDUCED.contains(&file) {
        module.push(get(if subgroups { "reduce_subgroup.wgsl" } else { "reduce_workgroup.wgsl" }));
    }
    if subgroups {
        module.extend(parts(&SUBGROUP_EXTENSIONS));
    }
    module.join("\n")
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Kernel {
    pub file: &'static str,
    pub entry: &'static str,
}

pub(crate) const fn k(file: &'static str, entry: &'static str) -> Kernel {
    Kernel { file, entry }
}

/// What a binding points at; binding 0 (the params) is implicit.
#[derive(Clone, Copy, Debug)]
pub enum Bind {
    Tensor(TensorId),
    /// A small placeholder for an absent optional input (the kernel's flag says not to read it).
    Dummy,
    /// This many bytes of f32 scratch that only the op's own dispatches use, one after the other (the few-query
    /// attention's partial results): every op's scratch shares one buffer.
    Scratch(u64),
}

#[derive(Clone, Debug)]
pub struct DispatchDesc {
    pub kernel: Kernel,
    pub params: Vec<u32>,
    pub binds: Vec<Bind>,
    pub workgroups: [u32; 3],
}

/// conv.wgsl's depthwise tile: outputs per side, and the largest input window side it holds.
const DW_TILE: usize = 16;
const DW_IN: usize = 48;

/// Code of clamp in the unary kernel (past every `Activation` code, so a new activation never takes it).
const CLAMP: usize = 255;
/// Codes of the step functions in the unary kernel: x > threshold, and x >= threshold.
const STEP: usize = 254;
const STEP_INCLUSIVE: usize = 253;

/// Most workgroups per dispatch dimension (WebGPU's default max_compute_workgroups_per_dimension).
pub const MAX_GROUPS: usize = 65535;

/// Uniform parameters in WGSL layout: scalars take 4 bytes, a rank-6 array takes two vec4s aligned to 16 bytes,
/// and the struct is padded to 16 bytes.
#[derive(Default)]
struct Params(Vec<u32>);

impl Params {
    fn u(mut self, v: usize) -> Self {
        self.0.push(v as u32);
        self
    }
    fn f(mut self, v: f32) -> Self {
        self.0.push(v.to_bits());
        self
    }
    fn pad(mut self) -> Self {
        while self.0.len() % 4 != 0 {
            self.0.push(0);
        }
        self
    }
    /// Six values padded on the left with `fill`, as array<vec4<u32>, 2>.
    fn six(self, vals: &[usize], fill: usize) -> Self {
        let mut s = self.pad();
        let mut v = vec![fill; MAX_RANK - vals.len()];
        v.extend_from_slice(vals);
        v.extend([0, 0]);
        s.0.extend(v.iter().map(|&x| x as u32));
        s
    }
    fn done(self) -> Vec<u32> {
        self.pad().0
    }
}

/// Where matmul.wgsl's ConvParams holds the subgroup convolution's row groups (conv.wgsl's padding there).
const CONV_ROW_GROUPS: usize = 18;

/// conv.wgsl's ConvParams: `n` output elements, input x [N, C, H, W], output [N, O, OH, OW], the window, stride and
/// padding, the input and output channels of a group, whether there is a bias, and the epilogue (activation code,
/// residual) of a dense convolution.
#[allow(clippy::too_many_arguments)]
fn conv_params(
    n: usize,
    x: &[usize],
    out: &[usize],
    window: [usize; 2],
    stride: [usize; 2],
    padding: [usize; 2],
    [cg, og]: [usize; 2],
    has_bias: bool,
    [act, residual]: [usize; 2],
) -> Vec<u32> {
    Params::default()
        .u(n)
        .u(x[1])
        .u(x[2])
        .u(x[3])
        .u(out[1])
        .u(out[2])
        .u(out[3])
        .u(window[0])
        .u(window[1])
        .u(stride[0])
        .u(stride[1])
        .u(padding[0])
        .u(padding[1])
        .u(cg)
        .u(og)
        .u(has_bias as usize)
        .u(act)
        .u(residual)
        .done()
}

/// Workgroups for `units` independent units of work, `per_group` per workgroup, folded into 2-D past 65535.
pub fn fold(op: &str, units: usize, per_group: usize) -> Result<[u32; 3]> {
    let groups = units.div_ceil(per_group).max(1);
    if groups <= MAX_GROUPS {
        return Ok([groups as u32, 1, 1]);
    }
    let y = groups.div_ceil(MAX_GROUPS);
    if y > MAX_GROUPS {
        return unsupported(op, format!("{units} work items exceed {MAX_GROUPS} x {MAX_GROUPS} workgroups"));
    }
    Ok([MAX_GROUPS as u32, y as u32, 1])
}

fn grid(op: &str, x: usize, y: usize, z: usize) -> Result<[u32; 3]> {
    if x > MAX_GROUPS || y > MAX_GROUPS || z > MAX_GROUPS {
        return unsupported(op, format!("dispatch grid {x} x {y} x {z} exceeds {MAX_GROUPS} per dimension"));
    }
    Ok([x as u32, y as u32, z as u32])
}

/// f32 offsets and sizes inside one binding must fit u32 indices.
fn check_u32(node: &Node, g: &Graph) -> Result<()> {
    for &t in node.inputs.iter().chain([&node.output]) {
        if g.shape(t).numel() > u32::MAX as usize {
            return unsupported(&node.name, format!("tensor {} has more than 2^32 elements", g.info(t).name));
        }
    }
    Ok(())
}

fn opt(node: &Node, i: usize) -> Bind {
    node.inputs.get(i).map_or(Bind::Dummy, |&t| Bind::Tensor(t))
}

fn tensor_or_dummy(t: Option<TensorId>) -> Bind {
    t.map_or(Bind::Dummy, Bind::Tensor)
}

#[allow(clippy::too_many_arguments)]
fn matmul_desc(
    name: &str,
    batch: usize,
    m: usize,
    n: usize,
    kdim: usize,
    strides: [usize; 2],
    trans_b: bool,
    bias_mode: usize,
    act: usize,
    residual: bool,
    binds: Vec<Bind>,
    rule: MatmulRule,
) -> Result<DispatchDesc> {
    let vec4 = kdim % 4 == 0 && (trans_b || n % 4 == 0);
    let few_rows = trans_b && batch == 1 && m <= FEW_ROWS && kdim % 4 == 0;
    let row_groups = match few_rows {
        true if !rule.barrier_free => None,
        // However few its tiles: on a software adapter's few threads, few_rows.wgsl's many workgroups buy nothing.
        true => rule.subgroup.and_then(|sg| subgroup_row_groups(m, n, batch, sg.max, 0)),
        false => {
            rule.subgroup.filter(|_| vec4).and_then(|sg| subgroup_row_groups(m, n, batch, sg.max, rule.large_from))
        }
    };
    let params = Params::default()
        .u(m)
        .u(n)
        .u(kdim)
        .u(batch)
        .u(strides[0])
        .u(strides[1])
        .u(trans_b as usize)
        .u(bias_mode)
        .u(act)
        .u(residual as usize)
        .u(row_groups.unwrap_or(1))
        .done();
    // At most 16 rows against a [N, K] matrix (the action head's linears): few_rows.wgsl, two columns a workgroup.
    if few_rows && row_groups.is_none() {
        let workgroups = fold(name, n.div_ceil(2), 1)?;
        return Ok(DispatchDesc { kernel: k("few_rows.wgsl", "linear_few_rows"), params, binds, workgroups });
    }
    if let Some(g) = row_groups {
        let workgroups = grid(name, n.div_ceil(256 / g), m.div_ceil(16 * g), batch)?;
        // Whole runs of four columns, and a per-row bias read as vec4s only where it is whole ones too.
        let runs = n.is_multiple_of(4) && (bias_mode != 2 || m.is_multiple_of(4));
        let entry = if runs { "matmul_subgroup_runs" } else { "matmul_subgroup" };
        return Ok(DispatchDesc { kernel: k("matmul.wgsl", entry), params, binds, workgroups });
    }
    if vec4 && large_tiles(m, n, batch, rule.large_from) {
        let workgroups = grid(name, n.div_ceil(128), m.div_ceil(128), batch)?;
        return Ok(DispatchDesc { kernel: k("matmul.wgsl", "matmul_vec4_128"), params, binds, workgroups });
    }
    Ok(DispatchDesc {
        kernel: k("matmul.wgsl", if vec4 { "matmul_vec4" } else { "matmul_scalar" }),
        params,
        binds,
        workgroups: grid(name, n.div_ceil(64), m.div_ceil(64), batch)?,
    })
}

/// Which kernels the matmuls, dense convolutions, attention and depthwise convolutions take. The tiles
/// (matmul.wgsl): 64 x 64 on 64 threads or 128 x 128 on 256, both of 8 x 8 accumulators a thread; the larger tile
/// halves the global-memory reads per FMA (each value it loads feeds twice the rows or columns) but makes a quarter
/// as many workgroups, so it pays only where the product has enough of them to keep every core of the device busy.
/// Or the barrier-free kernels, with no workgroup memory: on a device with subgroups of 8 threads or more the
/// subgroup matmul, implicit-GEMM convolution and attention (matmul_subgroup.wgsl, attention_subgroup.wgsl: 16 x 4
/// accumulators a thread, operands shared by subgroupBroadcast), and conv.wgsl's depthwise runs.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum MatmulTiles {
    /// 128 x 128 for the products with enough such tiles for the device (`MatmulTiles::large_from`) and edges
    /// that waste little of them, 64 x 64 for the rest; on a software adapter the barrier-free kernels for the work
    /// they suit (`MatmulTiles::rule`).
    #[default]
    Auto,
    /// 64 x 64 everywhere, and the workgroup-memory kernels (few_rows.wgsl, the depthwise tile).
    Small,
    /// 128 x 128 wherever the shape allows (K % 4 == 0, and N % 4 == 0 when B is not transposed; every dense
    /// convolution), however small the product, and the workgroup-memory kernels: for tests and benchmarks.
    Large,
    /// The barrier-free kernels wherever the device runs them, however small the product (else as `Large`): for
    /// tests and benchmarks.
    BarrierFree,
}

/// The 128 x 128 tiles a product needs before `MatmulTiles::Auto` gives it them on a hardware GPU: about two a
/// compute unit on a large one (an H100 has 132 SMs, a Radeon 7900 96 CUs), a guess until `bench --kernels`'s square
/// matmuls measure both tiles on real cards.
pub const LARGE_TILE_GROUPS: usize = 256;

/// The environment variable that gives `MatmulTiles::Auto` the barrier-free kernels on every adapter (`on`), on none
/// (`off`), or on software adapters only (`auto`, the default): for measuring them on a card
/// (tools/bench/gpu_check.sh).
pub const BARRIER_FREE_ENV: &str = "IMITDIFF_BARRIER_FREE";

/// How the lowering picks kernels on one device: [`MatmulTiles::rule`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct MatmulRule {
    /// The 128 x 128 tiles a product (or dense convolution) needs to take them (`MatmulTiles::large_from`).
    pub large_from: usize,
    /// Whether the barrier-free kernels go where the workgroup-memory ones would, for the work they suit. Linears of
    /// at most 16 rows then take the subgroup matmul (few_rows.wgsl splits K across a workgroup to fill a GPU's many
    /// cores) and depthwise convolutions at stride 1 conv.wgsl's runs of four outputs (not its tiles in workgroup
    /// memory). Chosen on software adapters, whose few threads each run whole workgroups as coroutines that switch
    /// at every barrier.
    pub barrier_free: bool,
    /// The device's subgroup sizes where barrier-free kernels include the subgroup ones (the products, convolutions
    /// and heads they suit: `subgroup_row_groups`, `attention_subgroup_fits`); None where they do not.
    pub subgroup: Option<SubgroupSizes>,
}

/// The smallest and largest subgroup an adapter runs (`wgpu::AdapterInfo::subgroup_min_size`, `_max_size`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SubgroupSizes {
    pub min: u32,
    pub max: u32,
}

impl MatmulTiles {
    /// How many 128 x 128 tiles a product needs to take them on an adapter (`software`: one that runs on the CPU).
    /// A software adapter such as lavapipe runs whole workgroups on each of its threads (one a core), so there one
    /// tile a thread keeps every core busy.
    pub fn large_from(self, software: bool) -> usize {
        match self {
            MatmulTiles::Small => usize::MAX,
            MatmulTiles::Large | MatmulTiles::BarrierFree => 0,
            MatmulTiles::Auto if software => std::thread::available_parallelism().map_or(1, |n| n.get()),
            MatmulTiles::Auto => LARGE_TILE_GROUPS,
        }
    }

    /// The rule on an adapter (`software`: one that runs on the CPU) with subgroups of `subgroups` threads where it
    /// runs the subgroup kernels (`Gpu::subgroup_kernel_sizes`), None where it does not. `Auto` takes the
    /// barrier-free kernels on software adapters, where they are measured faster (docs/benchmarks.md); on hardware
    /// GPUs the workgroup-memory ones stay until a card measures both (`bench --kernels` times both matmuls there),
    /// unless `env` (`IMITDIFF_BARRIER_FREE`'s value: auto, on or off; unset or empty is auto) says otherwise.
    pub fn rule(self, software: bool, subgroups: Option<SubgroupSizes>, env: Option<&str>) -> Result<MatmulRule> {
        let wanted = match env.map(str::trim).unwrap_or("") {
            "" | "auto" => software,
            "on" => true,
            "off" => false,
            other => {
                return Err(crate::error::Error::Config {
                    field: BARRIER_FREE_ENV.into(),
                    msg: format!("must be auto, on or off, got {other:?}"),
                })
            }
        };
        let barrier_free = match self {
            MatmulTiles::BarrierFree => true,
            MatmulTiles::Auto => wanted,
            MatmulTiles::Small | MatmulTiles::Large => false,
        };
        let subgroup = subgroups.filter(|_| barrier_free);
        Ok(MatmulRule { large_from: self.large_from(software), barrier_free, subgroup })
    }
}

/// The row groups G of the subgroup kernel's workgroup for an [m, n] product (`batch` of them; matmul_subgroup.wgsl):
/// of those whose groups keep at least `max_subgroup` threads (64 / G), the one whose 16G x 256 / G tiles pad the
/// product least (the fewest groups on a tie). None where that still adds more than an eighth to the work of the
/// 64 x 64 tiles' or makes fewer than `from` tiles (both waived when `from` is 0: forced).
fn subgroup_row_groups(m: usize, n: usize, batch: usize, max_subgroup: u32, from: usize) -> Option<usize> {
    let padded = |rows: usize, cols: usize| m.div_ceil(rows) * rows * n.div_ceil(cols) * cols;
    let g = [1, 2, 4, 8]
        .into_iter()
        .filter(|g| 64 / g >= max_subgroup as usize)
        .min_by_key(|g| padded(16 * g, 256 / g))
        .unwrap_or(1);
    if from == 0 {
        return Some(g);
    }
    let tiles = m.div_ceil(16 * g) * n.div_ceil(256 / g) * batch;
    (8 * padded(16 * g, 256 / g) <= 9 * padded(64, 64) && tiles >= from).then_some(g)
}

/// Whether an [m, n] product (`batch` of them) takes the 128 x 128 tiles: `large_from` of them or more, unless
/// their ragged edges add more than an eighth to the work of the 64 x 64 tiles' (130 rows fill 256 in 128-row
/// tiles, 192 in 64-row ones).
fn large_tiles(m: usize, n: usize, batch: usize, large_from: usize) -> bool {
    if large_from == 0 {
        return true;
    }
    let padded = |t: usize| m.div_ceil(t) * t * n.div_ceil(t) * t;
    m.div_ceil(128) * n.div_ceil(128) * batch >= large_from && 8 * padded(128) <= 9 * padded(64)
}

/// Where AttentionParams holds attention_subgroup's query blocks a workgroup.
const ATTENTION_SG_BLOCKS: usize = 12;

/// Whether attention_subgroup.wgsl takes heads of `head_dim` on subgroups of at least `min_subgroup` threads: its
/// lanes own four output columns each (eight in the wide form), and head_dim % 4 == 0.
fn attention_subgroup_fits(head_dim: usize, min_subgroup: u32) -> bool {
    head_dim % 4 == 0 && head_dim <= 8 * min_subgroup as usize
}

/// How attention.wgsl tiles one head: rows of `4 << lane_shift` columns in workgroup memory, and `queries` queries
/// (and keys) a tile: 32, 16 or 8 for head dims up to 32, 64 and 128 (so that each tile fits its 288 vec4s), fewer
/// when the head has fewer queries (the action head's 16), so that no workgroup computes rows that do not exist.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct AttentionTiling {
    queries: usize,
    lane_shift: u32,
}

impl AttentionTiling {
    fn new(head_dim: usize, queries: usize) -> AttentionTiling {
        let lanes = head_dim.div_ceil(4).next_power_of_two();
        let widest = (256 / lanes).min(32);
        AttentionTiling { queries: widest.min(queries.next_power_of_two().max(8)), lane_shift: lanes.trailing_zeros() }
    }

    /// Workgroups that share one head's keys (1: none), for a head whose queries fit one tile (the action head's
    /// 16): on `KeySplits::Auto`'s rule, at most 32 splits.
    fn key_splits(&self, queries: usize, keys: usize, workgroups: usize, fill: usize, rule: KeySplits) -> usize {
        let tiles = keys.div_ceil(self.queries);
        if queries > self.queries || queries > 16 {
            return 1;
        }
        let wanted = match rule {
            KeySplits::Always => tiles,
            KeySplits::Never => 1,
            KeySplits::Auto if workgroups >= fill => 1,
            KeySplits::Auto => fill.div_ceil(workgroups).min(tiles / 2),
        };
        wanted.clamp(1, 32)
    }

    fn entry(&self) -> &'static str {
        match self.queries {
            32 => "attention_32",
            16 => "attention_16",
            _ => "attention_8",
        }
    }
}

/// Which attention heads split their keys across workgroups, each split's rows merged after (flash-decoding's
/// split-K, attention.wgsl): only heads whose queries fit one tile (at most 16) can.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum KeySplits {
    /// Where the heads x batch make fewer workgroups than fill the device (the matmul tiles' `large_from`), so
    /// that a large GPU is not left to a handful of workgroups each walking every key: at least two key tiles a
    /// split. `IMITDIFF_ATTENTION_SPLITS` (auto, never, always) overrides it.
    #[default]
    Auto,
    /// No head: for comparing against the split on one device.
    Never,
    /// Every such head, a key tile a split, whatever the device: for tests.
    Always,
}

/// The environment variable that overrides `KeySplits::Auto`.
pub const KEY_SPLITS_ENV: &str = "IMITDIFF_ATTENTION_SPLITS";

impl KeySplits {
    /// `self`, or for Auto the variable's value (`value`: `IMITDIFF_ATTENTION_SPLITS`, unset or empty for none); a
    /// value other than auto, never or always is an error naming the variable.
    pub fn overridden_by(self, value: Option<&str>) -> Result<KeySplits> {
        if self != KeySplits::Auto {
            return Ok(self);
        }
        match value.map(str::trim).unwrap_or("") {
            "" | "auto" => Ok(KeySplits::Auto),
            "never" => Ok(KeySplits::Never),
            "always" => Ok(KeySplits::Always),
            other => Err(crate::error::Error::Config {
                field: KEY_SPLITS_ENV.into(),
                msg: format!("must be auto, never or always, got {other:?}"),
            }),
        }
    }
}

/// Rows up to which a linear takes few_rows.wgsl instead of the 64 x 64 tiles.
const FEW_ROWS: usize = 16;

/// Threads that share one row of a row reduction: about eight elements each, a power of two from 1 to 256.
fn row_lanes(n: usize) -> usize {
    n.div_ceil(8).next_power_of_two().clamp(1, 256)
}

/// Contiguous strides of a shape padded for `six`.
fn strides_of(s: &Shape) -> Vec<usize> {
    s.strides()
}

/// `dims` with the neighbouring dims that every operand walks as one merged (an outer stride equal to the inner one
/// times the inner size; broadcast zeros merge with zeros) and the dims of size 1 dropped, each operand's `strides`
/// to match: so that the index loops of the elementwise and copy kernels, which stop once the rest of the index is
/// 0, run over as few dims as the layout has ([2, 3, 128, 128] against a per-channel [1, 3, 1, 1]: three).
fn collapse_dims<const K: usize>(dims: &[usize], strides: [&[usize]; K]) -> (Vec<usize>, [Vec<usize>; K]) {
    let (mut merged, mut out): (Vec<usize>, [Vec<usize>; K]) = (Vec::new(), std::array::from_fn(|_| Vec::new()));
    for d in (0..dims.len()).rev() {
        if dims[d] == 1 {
            continue;
        }
        if let Some(inner) = merged.last_mut() {
            if (0..K).all(|j| strides[j][d] == out[j].last().copied().unwrap_or(0) * *inner) {
                *inner *= dims[d];
                continue;
            }
        }
        merged.push(dims[d]);
        for j in 0..K {
            out[j].push(strides[j][d]);
        }
    }
    merged.reverse();
    for s in &mut out {
        s.reverse();
    }
    (merged, out)
}

fn copy_desc(
    name: &str,
    src: TensorId,
    dst: TensorId,
    dims: &[usize],
    src_strides: &[usize],
    src_offset: usize,
    dst_strides: &[usize],
    dst_offset: usize,
) -> Result<DispatchDesc> {
    let n: usize = dims.iter().product();
    let (dims, [src_strides, dst_strides]) = collapse_dims(dims, [src_strides, dst_strides]);
    Ok(DispatchDesc {
        kernel: k("layout.wgsl", "copy_strided"),
        params: Params::default()
            .u(n)
            .u(src_offset)
            .u(dst_offset)
            .pad()
            .six(&dims, 1)
            .six(&src_strides, 0)
            .six(&dst_strides, 0)
            .done(),
        binds: vec![Bind::Tensor(src), Bind::Tensor(dst)],
        workgroups: fold(name, n, 256)?,
    })
}

/// The dispatches that compute `node` (its matmuls' kernels as `rule` says: [`MatmulTiles::rule`]; a few-query
/// attention's keys split as `key_splits` says); none for a reshape, which aliases its input.
pub fn lower(g: &Graph, node: &Node, rule: MatmulRule, key_splits: KeySplits) -> Result<Vec<DispatchDesc>> {
    check_u32(node, g)?;
    let name = node.name.as_str();
    let shape = |i: usize| g.shape(node.inputs[i]);
    let os = g.shape(node.output);
    let x = Bind::Tensor(node.inputs[0]);
    let out = Bind::Tensor(node.output);
    let one = |kernel: Kernel, params: Vec<u32>, binds: Vec<Bind>, workgroups: [u32; 3]| {
        Ok(vec![DispatchDesc { kernel, params, binds, workgroups }])
    };
    match &node.op {
        Op::Linear { act, .. } => {
            let ws = shape(1).dims();
            let rows = os.numel() / ws[0];
            let (bias, residual) = node.bias_and_residual();
            let bias_mode = if bias.is_some() { 1 } else { 0 };
            let binds = vec![x, Bind::Tensor(node.inputs[1]), tensor_or_dummy(bias), out, tensor_or_dummy(residual)];
            Ok(vec![matmul_desc(
                name,
                1,
                rows,
                ws[0],
                ws[1],
                [0, 0],
                true,
                bias_mode,
                act.map_or(0, |a| a as usize),
                residual.is_some(),
                binds,
                rule,
            )?])
        }
        Op::MatMul { trans_b } => {
            let (sa, sb) = (shape(0), shape(1));
            let (m, kd, n) = (sa.dim(-2), sa.dim(-1), os.dim(-1));
            let batch = sa.numel() / (m * kd);
            let b_stride = if sb.rank() > 2 { kd * n } else { 0 };
            let binds = vec![x, Bind::Tensor(node.inputs[1]), Bind::Dummy, out, Bind::Dummy];
            Ok(vec![matmul_desc(name, batch, m, n, kd, [m * kd, b_stride], *trans_b, 0, 0, false, binds, rule)?])
        }
        Op::Conv2d { stride, padding, groups, act, residual } => {
            let (xs, ws) = (shape(0).dims(), shape(1).dims());
            let od = os.dims();
            let (bias, r) = node.bias_and_residual();
            let act = act.map_or(0, |a| a as usize);
            if ws[2] == 1 && ws[3] == 1 && *stride == [1, 1] && *padding == [0, 0] && *groups == 1 {
                // 1x1: out[b] = W [O, C] . x[b] [C, H*W], bias per row.
                let hw = xs[2] * xs[3];
                let binds = vec![Bind::Tensor(node.inputs[1]), x, tensor_or_dummy(bias), out, tensor_or_dummy(r)];
                return Ok(vec![matmul_desc(
                    name,
                    xs[0],
                    ws[0],
                    hw,
                    xs[1],
                    [0, xs[1] * hw],
                    false,
                    if bias.is_some() { 2 } else { 0 },
                    act,
                    *residual,
                    binds,
                    rule,
                )?]);
            }
            let n = os.numel();
            let window = [ws[2], ws[3]];
            let epilogue = [act, *residual as usize];
            let groups_io = [ws[1], ws[0] / groups];
            let params = conv_params(n, xs, od, window, *stride, *padding, groups_io, bias.is_some(), epilogue);
            if *groups == 1 {
                // The implicit GEMM: the weight is A ([O, C*KH*KW]), the input the gathered B; the subgroup kernel
                // and the large tiles on the same rules as a matmul's.
                let binds = vec![Bind::Tensor(node.inputs[1]), x, tensor_or_dummy(bias), out, tensor_or_dummy(r)];
                let pixels = od[2] * od[3];
                let row_groups =
                    rule.subgroup.and_then(|sg| subgroup_row_groups(ws[0], pixels, xs[0], sg.max, rule.large_from));
                if let Some(g) = row_groups {
                    let mut params = params;
                    params[CONV_ROW_GROUPS] = g as u32;
                    let workgroups = grid(name, pixels.div_ceil(256 / g), ws[0].div_ceil(16 * g), xs[0])?;
                    // Whole runs of four pixels: matmul_subgroup_runs' vec4 epilogue.
                    let entry =
                        if pixels.is_multiple_of(4) { "conv2d_gemm_subgroup_runs" } else { "conv2d_gemm_subgroup" };
                    return one(k("matmul.wgsl", entry), params, binds, workgroups);
                }
                let (entry, tile) = match large_tiles(ws[0], pixels, xs[0], rule.large_from) {
                    true => ("conv2d_gemm_128", 128),
                    false => ("conv2d_gemm", 64),
                };
                let workgroups = grid(name, pixels.div_ceil(tile), ws[0].div_ceil(tile), xs[0])?;
                return one(k("matmul.wgsl", entry), params, binds, workgroups);
            }
            if epilogue != [0, 0] {
                // backend::fuse_epilogues folds into dense convolutions only.
                return unsupported(name, "an activation or residual on a grouped convolution");
            }
            let binds = vec![x, Bind::Tensor(node.inputs[1]), opt(node, 2), out];
            let depthwise = *groups == xs[1] && ws[0] == xs[1];
            let fits = |s: usize, k: usize| (DW_TILE - 1) * s + k <= DW_IN;
            if depthwise && *stride == [1, 1] && rule.barrier_free {
                let runs = xs[0] * xs[1] * od[2] * od[3].div_ceil(4);
                let mut params = params;
                params[0] = runs as u32;
                return one(k("conv.wgsl", "depthwise_conv2d_runs"), params, binds, fold(name, runs, 256)?);
            }
            if depthwise && fits(stride[0], ws[2]) && fits(stride[1], ws[3]) {
                let workgroups = grid(name, od[3].div_ceil(DW_TILE), od[2].div_ceil(DW_TILE), xs[0] * xs[1])?;
                return one(k("conv.wgsl", "depthwise_conv2d"), params, binds, workgroups);
            }
            one(k("conv.wgsl", "conv2d"), params, binds, fold(name, n, 256)?)
        }
        Op::ConvTranspose2d { stride, padding } => {
            let (xs, ws) = (shape(0).dims(), shape(1).dims());
            let (od, n) = (os.dims(), os.numel());
            // The transposed weight is [C_in, C_out, kh, kw]: one group, cg = C_in, og = C_out.
            let has_bias = node.inputs.len() > 2;
            let params = conv_params(n, xs, od, [ws[2], ws[3]], *stride, *padding, [xs[1], ws[1]], has_bias, [0, 0]);
            if [ws[2], ws[3]] == *stride && *padding == [0, 0] {
                // One tap per output pixel: a GEMM of the weight's transpose by the input (matmul.wgsl).
                let binds = vec![Bind::Tensor(node.inputs[1]), x, opt(node, 2), out];
                let groups = grid(name, (xs[2] * xs[3]).div_ceil(64), (ws[1] * ws[2] * ws[3]).div_ceil(64), xs[0])?;
                return one(k("matmul.wgsl", "conv_transpose2d_gemm"), params, binds, groups);
            }
            let binds = vec![x, Bind::Tensor(node.inputs[1]), opt(node, 2), out];
            one(k("conv.wgsl", "conv_transpose2d"), params, binds, fold(name, n, 256)?)
        }
        Op::LayerNorm { eps } => {
            let n = os.last();
            let rows = os.numel() / n;
            // Barrier-free: a row's lanes within one subgroup, summed by shuffles, rows read four at a time.
            let (entry, lanes) = match rule.subgroup.filter(|_| n.is_multiple_of(4)) {
                Some(sg) => ("layer_norm_subgroup", row_lanes(n / 4).min(sg.min as usize)),
                None => ("layer_norm", row_lanes(n)),
            };
            let params = Params::default()
                .u(rows)
                .u(n)
                .u((node.inputs.len() > 1) as usize)
                .u((node.inputs.len() > 2) as usize)
                .f(*eps)
                .u(lanes)
                .done();
            let binds = vec![x, opt(node, 1), opt(node, 2), out];
            one(k("norm.wgsl", entry), params, binds, fold(name, rows, 256 / lanes)?)
        }
        Op::LayerNorm2d { eps } => {
            let d = os.dims();
            let pixels = d[0] * d[2] * d[3];
            let params = Params::default()
                .u(pixels)
                .u(d[1])
                .u(d[2] * d[3])
                .u((node.inputs.len() > 1) as usize)
                .u((node.inputs.len() > 2) as usize)
                .f(*eps)
                .done();
            one(
                k("norm.wgsl", "layer_norm2d"),
                params,
                vec![x, opt(node, 1), opt(node, 2), out],
                fold(name, pixels, 256)?,
            )
        }
        Op::Unary(act) => {
            let n = os.numel();
            let params = Params::default().u(n).u(*act as usize).f(1.0).f(0.0).f(0.0).done();
            one(k("elementwise.wgsl", "unary"), params, vec![x, out], fold(name, n, 256)?)
        }
        Op::Scale(f) => {
            let n = os.numel();
            let params = Params::default().u(n).u(0).f(*f).f(0.0).f(0.0).done();
            one(k("elementwise.wgsl", "unary"), params, vec![x, out], fold(name, n, 256)?)
        }
        Op::Clamp { lo, hi } => {
            let n = os.numel();
            let params = Params::default().u(n).u(CLAMP).f(1.0).f(*lo).f(*hi).done();
            one(k("elementwise.wgsl", "unary"), params, vec![x, out], fold(name, n, 256)?)
        }
        Op::Step { threshold, inclusive } => {
            let n = os.numel();
            let code = if *inclusive { STEP_INCLUSIVE } else { STEP };
            let params = Params::default().u(n).u(code).f(1.0).f(*threshold).f(0.0).done();
            one(k("elementwise.wgsl", "unary"), params, vec![x, out], fold(name, n, 256)?)
        }
        Op::Dilate { radius } => {
            let xs = shape(0).dims();
            let n = os.numel();
            let params = Params::default().u(n).u(xs[2]).u(xs[3]).u(*radius).done();
            one(k("layout.wgsl", "dilate"), params, vec![x, out], fold(name, n, 256)?)
        }
        Op::Add { .. } | Op::Mul => {
            let (alpha, beta) = match node.op {
                Op::Add { alpha, beta } => (alpha, beta),
                _ => (1.0, 1.0),
            };
            let n = os.numel();
            let sa = crate::backend::cpu::broadcast_strides(shape(0), os);
            let sb = crate::backend::cpu::broadcast_strides(shape(1), os);
            let (dims, [sa, sb]) = collapse_dims(os.dims(), [&sa, &sb]);
            let params = Params::default()
                .u(n)
                .u((node.op == Op::Mul) as usize)
                .f(alpha)
                .f(beta)
                .six(&dims, 1)
                .six(&sa, 0)
                .six(&sb, 0)
                .done();
            one(
                k("elementwise.wgsl", "binary"),
                params,
                vec![x, Bind::Tensor(node.inputs[1]), out],
                fold(name, n, 256)?,
            )
        }
        Op::Softmax => {
            let n = os.last();
            let rows = os.numel() / n;
            one(k("norm.wgsl", "softmax"), Params::default().u(rows).u(n).done(), vec![x, out], fold(name, rows, 1)?)
        }
        Op::Attention { heads, scale, split, cols } => {
            let sq = shape(0).dims();
            let d = os.last();
            let lk1 = shape(1).dims()[1];
            let lk = if *split { lk1 + shape(3).dims()[1] } else { lk1 };
            let has_mask = !split && node.inputs.len() > 3;
            let tiling = AttentionTiling::new(d / heads, sq[1]);
            let splits = tiling.key_splits(sq[1], lk, heads * sq[0], rule.large_from, key_splits);
            let keys_a_split = lk.div_ceil(tiling.queries).div_ceil(splits) * tiling.queries;
            let splits = lk.div_ceil(keys_a_split); // none empty
            let mask_strides = if has_mask { crate::graph::attention_mask_strides(shape(3).dims()) } else { [0, 0] };
            let params = Params::default()
                .u(sq[1])
                .u(lk)
                .u(d)
                .u(d / heads)
                .f(*scale)
                .u(has_mask as usize)
                .u(mask_strides[0])
                .u(lk1)
                .u(mask_strides[1])
                .u(tiling.lane_shift as usize)
                .u(splits)
                .u(keys_a_split)
                .u(0)
                .u(0)
                .u(sq[2])
                .u(shape(1).last())
                .u(cols.q)
                .u(cols.k)
                .u(cols.v)
                .done();
            let (mask, k2, v2) = if *split {
                (Bind::Dummy, Bind::Tensor(node.inputs[3]), Bind::Tensor(node.inputs[4]))
            } else {
                (opt(node, 3), Bind::Dummy, Bind::Dummy)
            };
            let (hd, kernel) = (d / heads, k("attention.wgsl", tiling.entry()));
            let mut binds = vec![x, Bind::Tensor(node.inputs[1]), Bind::Tensor(node.inputs[2]), mask, out, k2, v2];
            if let Some(sg) = rule.subgroup.filter(|sg| splits == 1 && attention_subgroup_fits(hd, sg.min)) {
                // A block of 16 queries a subgroup (8 in the wide form, for heads past four columns a lane), as many
                // subgroups a workgroup as the largest size leaves.
                let blocks = (64 / sg.max.min(64)) as usize;
                let wide = hd > 4 * sg.min as usize;
                let mut params = params;
                params[ATTENTION_SG_BLOCKS] = blocks as u32; // binds no scratch
                params[ATTENTION_SG_BLOCKS + 1] = wide as u32;
                let rows = if wide { 8 } else { 16 };
                let workgroups = grid(name, sq[1].div_ceil(rows * blocks), *heads, sq[0])?;
                return one(k("attention.wgsl", "attention_subgroup"), params, binds, workgroups);
            }
            if splits == 1 {
                binds.push(Bind::Dummy);
                return one(kernel, params, binds, grid(name, sq[1].div_ceil(tiling.queries), *heads, sq[0])?);
            }
            // Each split's rows of the query tile: the unnormalised output, its max and weight sum.
            let scratch = Bind::Scratch((splits * sq[0] * heads * tiling.queries * (hd + 2) * 4) as u64);
            binds.push(scratch);
            let n = os.numel();
            let combine = Params::default().u(n).u(sq[1]).u(d).u(hd).u(splits).u(tiling.queries).done();
            Ok(vec![
                DispatchDesc { kernel, params, binds, workgroups: grid(name, splits, *heads, sq[0])? },
                DispatchDesc {
                    kernel: k("attention.wgsl", "attention_combine"),
                    params: combine,
                    binds: vec![scratch, out],
                    workgroups: fold(name, n, 256)?,
                },
            ])
        }
        Op::GroupedAttention { heads, scale } => {
            let sk = shape(1).dims();
            let n = sk[0] * sk[1] * heads;
            let hd = sk[3] / heads;
            let params = Params::default().u(n).u(*heads).u(sk[2]).u(sk[3]).u(hd).f(*scale);
            let binds = vec![x, Bind::Tensor(node.inputs[1]), Bind::Tensor(node.inputs[2]), out];
            // Four columns a lane: head dims up to 4x the smallest subgroup.
            if let Some(sg) = rule.subgroup.filter(|sg| hd % 4 == 0 && hd <= 4 * sg.min as usize) {
                // A (query, head) a subgroup, as many subgroups a workgroup as the largest size leaves.
                let blocks = (64 / sg.max.min(64)) as usize;
                let kernel = k("attention.wgsl", "grouped_attention_subgroup");
                return one(kernel, params.u(blocks).done(), binds, fold(name, n.div_ceil(blocks), 1)?);
            }
            one(k("attention.wgsl", "grouped_attention"), params.done(), binds, fold(name, n, 1)?)
        }
        Op::UpsampleNearest { size } => {
            let xs = shape(0).dims();
            let n = os.numel();
            let params = Params::default().u(n).u(xs[2]).u(xs[3]).u(size[0]).u(size[1]).done();
            one(k("layout.wgsl", "upsample_nearest"), params, vec![x, out], fold(name, n, 256)?)
        }
        Op::Resample { axis, size } => {
            let d = shape(0).dims();
            let inner = if *axis == 2 { d[3] } else { 1 };
            let n = os.numel();
            let params = Params::default().u(n).u(d[*axis]).u(*size).u(inner).done();
            one(k("layout.wgsl", "resample"), params, vec![x, out], fold(name, n, 256)?)
        }
        Op::ResizeBilinear { size } => {
            let xs = shape(0).dims();
            let n = os.numel();
            let params = Params::default().u(n).u(xs[2]).u(xs[3]).u(size[0]).u(size[1]).done();
            one(k("layout.wgsl", "resize_bilinear"), params, vec![x, out], fold(name, n, 256)?)
        }
        Op::Reshape => Ok(vec![]),
        Op::Permute { perm } => {
            let st = strides_of(shape(0));
            let src: Vec<usize> = perm.iter().map(|&p| st[p]).collect();
            Ok(vec![copy_desc(name, node.inputs[0], node.output, os.dims(), &src, 0, &strides_of(os), 0)?])
        }
        Op::Slice { axis, start, .. } => {
            let st = strides_of(shape(0));
            Ok(vec![copy_desc(
                name,
                node.inputs[0],
                node.output,
                os.dims(),
                &st,
                start * st[*axis],
                &strides_of(os),
                0,
            )?])
        }
        Op::Concat { axis } => {
            let dst_strides = strides_of(os);
            let mut at = 0;
            let mut parts = Vec::new();
            for (i, &part) in node.inputs.iter().enumerate() {
                let ps = shape(i);
                parts.push(copy_desc(
                    name,
                    part,
                    node.output,
                    ps.dims(),
                    &strides_of(ps),
                    0,
                    &dst_strides,
                    at * dst_strides[*axis],
                )?);
                at += ps.dims()[*axis];
            }
            Ok(parts)
        }
        Op::Mean { axis } => {
            let d = shape(0).dims();
            let inner: usize = d[axis + 1..].iter().product();
            let n = os.numel();
            one(
                k("norm.wgsl", "mean_axis"),
                Params::default().u(n).u(d[*axis]).u(inner).done(),
                vec![x, out],
                fold(name, n, 256)?,
            )
        }
        Op::Sinusoidal(p) => {
            let half = p.dim / 2;
            let b = shape(0).dims()[0];
            let params = Params::default()
                .u(b)
                .u(half)
                .u(p.cos_first as usize)
                .pad()
                .f(-p.max_period.ln() / (half - p.denominator_shift) as f32)
                .f(p.scale)
                .done();
            one(k("elementwise.wgsl", "sinusoidal"), params, vec![x, out], fold(name, b * half, 256)?)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The kernel `lower` picks for a [batch, m, k] x [k, n] product on `tiles` on a hardware GPU.
    fn matmul_kernel(batch: usize, m: usize, k: usize, n: usize, tiles: MatmulTiles) -> &'static str {
        let mut g = Graph::new();
        let a = g.input("a", [batch, m, k]).unwrap();
        let b = g.input("b", [batch, k, n]).unwrap();
        let c = g.matmul(a, b, false).unwrap();
        g.output(c);
        let node = g.nodes.last().unwrap();
        lower(&g, node, tiles.rule(false, None, None).unwrap(), KeySplits::Auto).unwrap()[0].kernel.entry
    }

    #[test]
    fn index_loops_run_over_the_collapsed_dims() {
        // The input stage's CLIP normalisation: a per-channel [1, 3, 1, 1] against [2, 3, 128, 128].
        let (dims, [a, b]) = collapse_dims(&[2, 3, 128, 128], [&[49152, 16384, 128, 1], &[0, 1, 0, 0]]);
        assert_eq!((dims, a, b), (vec![2, 3, 16384], vec![49152, 16384, 1], vec![0, 1, 0]));
        // Same shapes: one dim; size-1 dims dropped; a transpose keeps its dims.
        let (dims, [a, b]) = collapse_dims(&[1, 4, 1, 5], [&[20, 5, 5, 1], &[20, 5, 5, 1]]);
        assert_eq!((dims, a, b), (vec![20], vec![1], vec![1]));
        let (dims, [a, b]) = collapse_dims(&[3, 4], [&[4, 1], &[1, 3]]);
        assert_eq!((dims, a, b), (vec![3, 4], vec![4, 1], vec![1, 3]));
        // A single element.
        let (dims, [a]) = collapse_dims(&[1, 1], [&[1, 1]]);
        assert!(dims.is_empty() && a.is_empty());
    }

    #[test]
    fn attention_tiles_shrink_with_the_head_dim_and_the_queries() {
        let t = |hd, lq| {
            let a = AttentionTiling::new(hd, lq);
            (a.queries, 4usize << a.lane_shift)
        };
        // Rows of vec4s: one vec4 for head dim 4, up to 32 for 128; the tile holds T * (lanes + 1) <= 288 vec4s.
        assert_eq!(t(4, 197), (32, 4));
        assert_eq!(t(16, 197), (32, 16));
        assert_eq!(t(32, 49), (32, 32));
        assert_eq!(t(48, 197), (16, 64));
        assert_eq!(t(64, 197), (16, 64));
        assert_eq!(t(96, 197), (8, 128));
        assert_eq!(t(128, 20), (8, 128));
        // Few queries: the action head's 16, and one.
        assert_eq!(t(16, 16), (16, 16));
        assert_eq!(t(16, 1), (8, 16));
        for hd in 1..=128 {
            let (queries, width) = t(hd, 1000);
            assert!(queries * (width / 4 + 1) <= 288 && queries * width / 4 <= 256, "head dim {hd}");
        }
    }

    #[test]
    fn few_query_heads_split_their_keys_when_they_cannot_fill_the_device() {
        let rule = |hd, lq, lk, workgroups, fill, rule| {
            AttentionTiling::new(hd, lq).key_splits(lq, lk, workgroups, fill, rule)
        };
        let splits = |hd, lq, lk, workgroups, fill| rule(hd, lq, lk, workgroups, fill, KeySplits::Auto);
        let forced = |hd, lq, lk| rule(hd, lq, lk, 4, 2, KeySplits::Always);
        // The paper-sized action head (8 heads of 64, 16 queries over 392 keys) on a hardware GPU: 25 key tiles,
        // 12 splits of two or three.
        assert_eq!(splits(64, 16, 392, 8, LARGE_TILE_GROUPS), 12);
        // Enough workgroups already, more than one query tile, or too few keys: no split.
        assert_eq!(splits(64, 16, 392, 256, LARGE_TILE_GROUPS), 1);
        assert_eq!(splits(64, 17, 392, 8, LARGE_TILE_GROUPS), 1);
        assert_eq!(splits(64, 16, 31, 8, LARGE_TILE_GROUPS), 1);
        // A software adapter (one workgroup a host thread) has its two from the heads.
        assert_eq!(splits(16, 16, 128, 4, 2), 1);
        // Forced: a key tile a split, at most 32.
        assert_eq!(forced(64, 16, 40), 3);
        assert_eq!(forced(16, 1, 9), 2);
        assert_eq!(forced(16, 16, 10_000), 32);
        assert_eq!(forced(16, 17, 10_000), 1);
        assert_eq!(rule(64, 16, 392, 8, LARGE_TILE_GROUPS, KeySplits::Never), 1);
        // The environment's override, of Auto only.
        let env = |v| KeySplits::Auto.overridden_by(v);
        assert_eq!(env(None).unwrap(), KeySplits::Auto);
        assert_eq!(env(Some(" never")).unwrap(), KeySplits::Never);
        assert_eq!(env(Some("always")).unwrap(), KeySplits::Always);
        assert_eq!(KeySplits::Always.overridden_by(Some("never")).unwrap(), KeySplits::Always);
        let e = env(Some("sometimes")).unwrap_err().to_string();
        assert!(e.contains(KEY_SPLITS_ENV) && e.contains("sometimes"), "{e}");
    }

    #[test]
    fn large_tiles_go_to_big_products_only_unless_forced() {
        use MatmulTiles::*;
        // 16 x 16 tiles of 128 at 2048^2, and 256 products of one tile each: both big enough for Auto.
        assert_eq!(matmul_kernel(1, 2048, 64, 2048, Auto), "matmul_vec4_128");
        assert_eq!(matmul_kernel(256, 65, 8, 68, Auto), "matmul_vec4_128");
        // One short of it, and the ViT's shapes.
        assert_eq!(matmul_kernel(255, 65, 8, 68, Auto), "matmul_vec4");
        assert_eq!(matmul_kernel(1, 197, 768, 768, Auto), "matmul_vec4");
        // Enough tiles, but 130 rows fill 256 in 128-row tiles and 192 in 64-row ones.
        assert_eq!(matmul_kernel(1, 130, 8, 128 * 300, Auto), "matmul_vec4");
        assert_eq!(matmul_kernel(1, 250, 8, 128 * 300, Auto), "matmul_vec4_128");
        assert_eq!(matmul_kernel(1, 2048, 64, 2048, Small), "matmul_vec4");
        assert_eq!(matmul_kernel(1, 20, 8, 20, Large), "matmul_vec4_128");
        // The 128 tiles load vec4s only: K % 4 != 0 stays on the scalar kernel.
        assert_eq!(matmul_kernel(1, 2048, 63, 2048, Large), "matmul_scalar");
        // A software adapter: a tile for each of the host's threads is enough.
        let threads = std::thread::available_parallelism().unwrap().get();
        assert_eq!(Auto.large_from(true), threads);
        assert_eq!(Small.large_from(true), usize::MAX);
    }

    const SG8: SubgroupSizes = SubgroupSizes { min: 8, max: 8 };

    #[test]
    fn the_subgroup_matmul_takes_the_products_its_tiles_suit() {
        // The least padding, each group a whole subgroup: 16 x 256 tiles for the ViT-B's 768 columns, 64 x 64 for
        // the demo's 64 on 8-thread subgroups, 32 x 128 on 32-thread ones, 128 x 32 for ConvNeXt-Base's 28 x 28
        // maps (784 columns, 512 or 2048 rows).
        let groups = |m, n, max| subgroup_row_groups(m, n, 1, max, 2);
        assert_eq!(groups(197, 768, 8), Some(1));
        assert_eq!(groups(260, 64, 8), Some(4));
        assert_eq!(groups(260, 20, 8), Some(8));
        assert_eq!(groups(12544, 128, 32), Some(2));
        assert_eq!(groups(512, 784, 8), Some(8));
        assert_eq!(groups(2048, 784, 32), Some(2));
        assert_eq!(groups(260, 300, 8), Some(4));
        // More than an eighth of padding over the 64 x 64 tiles, or too few tiles: the tiles instead.
        assert_eq!(groups(260, 64, 32), None);
        assert_eq!(subgroup_row_groups(16, 256, 1, 8, 2), None);
        // Forced: any shape, grouped the same way.
        assert_eq!(subgroup_row_groups(300, 20, 1, 8, 0), Some(8));
        // Auto takes it on software adapters with it; the others only when asked.
        use MatmulTiles::*;
        let rule = |tiles: MatmulTiles, software, sizes, env| tiles.rule(software, sizes, env).unwrap();
        const SG32: SubgroupSizes = SubgroupSizes { min: 32, max: 32 };
        assert_eq!(rule(Auto, true, Some(SG8), None).subgroup, Some(SG8));
        assert_eq!(rule(Auto, false, Some(SG32), None).subgroup, None);
        assert_eq!(rule(Large, true, Some(SG8), None).subgroup, None);
        let forced = MatmulRule { large_from: 0, barrier_free: true, subgroup: Some(SG32) };
        assert_eq!(rule(BarrierFree, false, Some(SG32), None), forced);
        assert_eq!(rule(BarrierFree, false, None, None).subgroup, None);
        assert!(rule(BarrierFree, false, None, None).barrier_free);
        assert!(!rule(Large, true, Some(SG8), None).barrier_free);
        // The environment's override, of Auto only, and never on a device without the kernel.
        assert_eq!(rule(Auto, false, Some(SG32), Some(" on")).subgroup, Some(SG32));
        assert_eq!(rule(Auto, true, Some(SG8), Some("off")).subgroup, None);
        assert_eq!(rule(Auto, true, None, Some("on")).subgroup, None);
        assert_eq!(rule(Small, true, Some(SG8), Some("on")).subgroup, None);
        let e = Auto.rule(true, Some(SG8), Some("yes")).unwrap_err().to_string();
        assert!(e.contains(BARRIER_FREE_ENV) && e.contains("yes"), "{e}");
        let kernel = |m, k, n, trans_b| {
            let mut g = Graph::new();
            let a = g.input("a", [m, k]).unwrap();
            let b = g.input("b", if trans_b { [n, k] } else { [k, n] }).unwrap();
            let c = g.matmul(a, b, trans_b).unwrap();
            g.output(c);
            let d = lower(&g, g.nodes.last().unwrap(), rule(Auto, true, Some(SG8), None), KeySplits::Auto).unwrap();
            (d[0].kernel.entry, d[0].params[10], d[0].workgroups)
        };
        assert_eq!(kernel(260, 64, 64, false), ("matmul_subgroup_runs", 4, [1, 5, 1]));
        // Columns that end in a partial run take the element-wise epilogue.
        assert_eq!(kernel(260, 64, 67, true), ("matmul_subgroup", 2, [1, 9, 1]));
        // The action head's 16-row linears on a software adapter (one workgroup of 16 x 256), on a card few_rows.
        assert_eq!(kernel(16, 64, 64, true), ("matmul_subgroup_runs", 1, [1, 1, 1]));
        let on_card = rule(Auto, false, Some(SG32), None);
        let mut g = Graph::new();
        let (x, w) = (g.input("x", [16, 64]).unwrap(), g.input("w", [64, 64]).unwrap());
        let y = g.linear(x, w, None, None).unwrap();
        g.output(y);
        assert_eq!(
            lower(&g, g.nodes.last().unwrap(), on_card, KeySplits::Auto).unwrap()[0].kernel.entry,
            "linear_few_rows"
        );
        assert_eq!(kernel(197, 64, 768, true), ("matmul_subgroup_runs", 1, [3, 13, 1]));
        // Vec4 loads only.
        assert_eq!(kernel(197, 63, 768, true).0, "matmul_scalar");
        // Dense convolutions on the same rule, any shape: ConvNeXt-Base's stem at 448 px (128 outputs over 112 x 112
        // pixels of two views), and the demo's 3x3 FPN convolutions (16 outputs, 16 x 16 pixels: too few tiles
        // for the two host threads in 16 x 256 ones, so the 64 x 64 tiles).
        let conv = |batch, c, hw, o, kernel, stride| {
            let mut g = Graph::new();
            let x = g.input("x", [batch, c, hw, hw]).unwrap();
            let w = g.input("w", [o, c, kernel, kernel]).unwrap();
            let y = g.conv2d(x, w, None, [stride, stride], [kernel / 2 * (stride == 1) as usize; 2], 1).unwrap();
            g.output(y);
            let d = lower(&g, g.nodes.last().unwrap(), rule(Auto, true, Some(SG8), None), KeySplits::Auto).unwrap();
            (d[0].kernel.entry, d[0].params[CONV_ROW_GROUPS], d[0].workgroups)
        };
        assert_eq!(conv(2, 3, 448, 128, 4, 4), ("conv2d_gemm_subgroup_runs", 1, [49, 8, 2]));
        assert_eq!(conv(1, 3, 30, 128, 4, 4).0, "conv2d_gemm_subgroup"); // 7 x 7 pixels
        assert_eq!(conv(1, 16, 16, 16, 3, 1), ("conv2d_gemm", 0, [4, 1, 1]));
        // Depthwise at stride 1: runs of four outputs where barrier-free, the workgroup-memory tile elsewhere.
        let depthwise = |rule: MatmulRule, stride| {
            let mut g = Graph::new();
            let x = g.input("x", [2, 16, 32, 32]).unwrap();
            let w = g.input("w", [16, 1, 7, 7]).unwrap();
            let y = g.conv2d(x, w, None, [stride, stride], [3, 3], 16).unwrap();
            g.output(y);
            let d = lower(&g, g.nodes.last().unwrap(), rule, KeySplits::Auto).unwrap();
            (d[0].kernel.entry, d[0].params[0], d[0].workgroups)
        };
        assert_eq!(depthwise(rule(Auto, true, None, None), 1), ("depthwise_conv2d_runs", 2 * 16 * 32 * 8, [32, 1, 1]));
        assert_eq!(depthwise(rule(Auto, false, None, None), 1).0, "depthwise_conv2d");
        assert_eq!(depthwise(rule(Auto, true, None, None), 2).0, "depthwise_conv2d");
        // Attention: 16 queries a subgroup up to head dim 32 on 8-thread subgroups, 8 (the wide form) up to 64,
        // the tiled kernel past it; 41 queries fit one workgroup of 8 subgroups either way.
        let attention = |hd: usize| {
            let mut g = Graph::new();
            let q = g.input("q", [1, 41, 2 * hd]).unwrap();
            let kv = g.input("kv", [1, 30, 2 * hd]).unwrap();
            let y = g.attention(q, kv, kv, None, 2, 0.1).unwrap();
            g.output(y);
            let d = lower(&g, g.nodes.last().unwrap(), rule(Auto, true, Some(SG8), None), KeySplits::Auto).unwrap();
            (d[0].kernel.entry, d[0].params[ATTENTION_SG_BLOCKS..ATTENTION_SG_BLOCKS + 2].to_vec(), d[0].workgroups)
        };
        assert_eq!(attention(32), ("attention_subgroup", vec![8, 0], [1, 2, 1]));
        assert_eq!(attention(64), ("attention_subgroup", vec![8, 1], [1, 2, 1]));
        assert_eq!(attention(96).0, "attention_8");
        // Layer norms: a row's lanes within the smallest subgroup where barrier-free (row_lanes elsewhere).
        let norm = |rule: MatmulRule, n| {
            let mut g = Graph::new();
            let x = g.input("x", [3, n]).unwrap();
            let y = g.layer_norm(x, None, None, 1e-5).unwrap();
            g.output(y);
            let d = lower(&g, g.nodes.last().unwrap(), rule, KeySplits::Auto).unwrap();
            (d[0].kernel.entry, d[0].params[5])
        };
        assert_eq!(norm(rule(Auto, true, Some(SG8), None), 768), ("layer_norm_subgroup", 8));
        assert_eq!(norm(rule(Auto, true, Some(SG8), None), 20), ("layer_norm_subgroup", 1));
        // Rows of a multiple of four only: read four at a time.
        assert_eq!(norm(rule(Auto, true, Some(SG8), None), 21), ("layer_norm", 4));
        assert_eq!(norm(rule(Auto, false, Some(SG32), None), 768), ("layer_norm", 128));
    }

    /// The kernel `lower` picks for a [batch, c, h, w] input under an [o, c, k, k] convolution (stride k, no padding)
    /// on `tiles` on a hardware GPU.
    fn conv_kernel(batch: usize, c: usize, hw: usize, o: usize, k: usize, tiles: MatmulTiles) -> &'static str {
        let mut g = Graph::new();
        let x = g.input("x", [batch, c, hw, hw]).unwrap();
        let w = g.input("w", [o, c, k, k]).unwrap();
        let y = g.conv2d(x, w, None, [k, k], [0, 0], 1).unwrap();
        g.output(y);
        let node = g.nodes.last().unwrap();
        lower(&g, node, tiles.rule(false, None, None).unwrap(), KeySplits::Auto).unwrap()[0].kernel.entry
    }

    #[test]
    fn dense_convolutions_take_the_large_tiles_on_the_matmul_rule() {
        use MatmulTiles::*;
        // ConvNeXt-Base's stem at 448 px: 112 x 112 pixels of 128 channels, 98 tiles a view, so two views are too
        // few and eight enough; its first 2x2 downsample (to 56 x 56 and 256 channels) is one view's 25 x 2.
        assert_eq!(conv_kernel(2, 3, 448, 128, 4, Auto), "conv2d_gemm");
        assert_eq!(conv_kernel(8, 3, 448, 128, 4, Auto), "conv2d_gemm_128");
        assert_eq!(conv_kernel(1, 128, 112, 256, 2, Auto), "conv2d_gemm");
        assert_eq!(conv_kernel(8, 3, 448, 128, 4, Small), "conv2d_gemm");
        // Any shape takes them when forced: the loads are scalar.
        assert_eq!(conv_kernel(1, 3, 9, 5, 3, Large), "conv2d_gemm_128");
    }
}
