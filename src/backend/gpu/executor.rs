//! Load once, run many: at load the graph is planned against the device's limits, weights are uploaded into
//! their own buffers, intermediates get arena slabs, and every pipeline and bind group is created. A run writes
//! the inputs into a staging buffer, records the whole graph into one command buffer (inputs copied into the
//! arena, every dispatch in one compute pass, outputs copied out), submits once and reads back only the outputs.

use super::kernels::{self, Bind, DispatchDesc, KeySplits, MatmulTiles};
use super::{Gpu, Precision};
use crate::backend::cpu::CpuExecutable;
use crate::backend::{check_inputs, DispatchTime, Executable};
use crate::error::{Error, Result};
use crate::graph::planner::{self, Plan};
use crate::graph::{Graph, TensorId, TensorKind};
use crate::tensor::{nmse, Tensor};
use std::num::NonZeroU64;

#[derive(Clone, Debug, Default)]
pub struct GpuOptions {
    /// Fill the whole arena with NaN before every run, so that any element no kernel wrote shows up in the
    /// outputs. For tests and debugging; it costs one buffer copy per run.
    pub poison: bool,
    /// Cap on the bytes one binding (and so one arena slab) may cover, below the device's own limit: lets tests
    /// exercise multi-slab plans, and users leave headroom on shared devices.
    pub max_binding_bytes: Option<u64>,
    /// How weights and activations are stored on the device; kernels accumulate in f32 at either. Inputs and
    /// outputs stay f32 on the host side: the executable converts them.
    pub precision: Precision,
    /// No subgroup operations even where the adapter has them: reductions through workgroup memory, none of the
    /// subgroup kernels (so that one adapter tests both).
    pub workgroup_reductions: bool,
    /// Which kernels the matmuls, convolutions, attention and layer norms take: the tiles in workgroup memory, or
    /// the barrier-free ones (`MatmulTiles`).
    pub matmul_tiles: MatmulTiles,
    /// Which few-query attention heads split their keys across workgroups (by default, those too few to fill the
    /// device; `IMITDIFF_ATTENTION_SPLITS` overrides the default).
    pub key_splits: KeySplits,
}

/// Where a graph input comes from when runs are chained on the device ([`GpuExecutable::record`]).
pub enum Input<'a> {
    /// Host data, written through the staging buffer.
    Host(&'a Tensor),
    /// Ranges of device buffers (buffer, byte offset, bytes), copied one after another into the input.
    Device(Vec<(&'a wgpu::Buffer, u64, u64)>),
}

struct Dispatch {
    node: usize,
    kernel: &'static str,
    pipeline: wgpu::ComputePipeline,
    bind_group: wgpu::BindGroup,
    workgroups: [u32; 3],
}

pub struct GpuExecutable {
    gpu: Gpu,
    precision: Precision,
    graph: Graph,
    plan: Plan,
    slabs: Vec<wgpu::Buffer>,
    weights: Vec<Option<wgpu::Buffer>>,
    dispatches: Vec<Dispatch>,
    staging_in: wgpu::Buffer,
    input_offsets: Vec<u64>,
    readback: wgpu::Buffer,
    output_offsets: Vec<u64>,
    poison: Option<wgpu::Buffer>,
    /// Every op's scratch (`Bind::Scratch`), poisoned with the slabs.
    scratch: wgpu::Buffer,
    // Kept alive for the bind groups.
    _uniforms: wgpu::Buffer,
    _dummy: wgpu::Buffer,
}

fn host_inputs(inputs: &[Tensor]) -> Vec<Input<'_>> {
    inputs.iter().map(Input::Host).collect()
}

fn align(x: u64, a: u64) -> u64 {
    x.div_ceil(a) * a
}

/// Values as they are stored on the device at `precision`, padded to the 4 bytes a buffer write needs.
fn encode(values: &[f32], precision: Precision) -> Vec<u8> {
    match precision {
        Precision::F32 => bytemuck::cast_slice(values).to_vec(),
        Precision::F16 => {
            let mut bytes: Vec<u8> = values.iter().flat_map(|&v| half::f16::from_f32(v).to_le_bytes()).collect();
            bytes.resize(align(bytes.len() as u64, 4) as usize, 0);
            bytes
        }
    }
}

/// The f32 values of `n` elements stored at `precision` at the start of `bytes`.
pub(super) fn decode_values(bytes: &[u8], n: usize, precision: Precision) -> Vec<f32> {
    match precision {
        Precision::F32 => decode(&bytes[..4 * n]),
        Precision::F16 => {
            bytes[..2 * n].chunks_exact(2).map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32()).collect()
        }
    }
}

/// Bytes a tensor of `numel` elements takes on the device, rounded up to 4 as copies and bindings need.
pub(super) fn stored_bytes(numel: usize, precision: Precision) -> u64 {
    align(numel as u64 * precision.bytes(), 4)
}

fn storage_buffer(device: &wgpu::Device, label: &str, size: u64, usage: wgpu::BufferUsages) -> wgpu::Buffer {
    device.create_buffer(&wgpu::BufferDescriptor {
        label: Some(label),
        size: size.max(16),
        usage,
        mapped_at_creation: false,
    })
}

fn buffer_with(device: &wgpu::Device, label: &str, bytes: &[u8], usage: wgpu::BufferUsages) -> wgpu::Buffer {
    let size = align(bytes.len().max(16) as u64, 16);
    let buffer =
        device.create_buffer(&wgpu::BufferDescriptor { label: Some(label), size, usage, mapped_at_creation: true });
    {
        let mut view = buffer.slice(..).get_mapped_range_mut().unwrap_or_else(|_| unreachable!("mapped at creation"));
        view.slice(..bytes.len()).copy_from_slice(bytes);
    }
    buffer.unmap();
    buffer
}

impl GpuExecutable {
    pub(super) fn new(gpu: &Gpu, graph: Graph, options: GpuOptions) -> Result<Self> {
        gpu.check_alive()?;
        let precision = options.precision;
        if !gpu.supports(precision) {
            return Err(Error::AdapterFeature {
                adapter: gpu.info().name.clone(),
                feature: format!("SHADER_F16 (needed for {precision} storage; f32 works everywhere)"),
            });
        }
        let graph = crate::backend::fuse_epilogues(crate::backend::fold_constants(graph));
        let device = &gpu.device;
        let mut limits = gpu.plan_limits();
        limits.elem_bytes = precision.bytes();
        if let Some(cap) = options.max_binding_bytes {
            limits.max_binding_bytes = limits.max_binding_bytes.min(cap);
        }
        let plan = planner::plan(&graph, limits)?;
        let scope = device.push_error_scope(wgpu::ErrorFilter::Validation);
        let oom = device.push_error_scope(wgpu::ErrorFilter::OutOfMemory);

        // Weights: one buffer each, each within the binding limit (COPY_SRC: a folded constant can be an output).
        let mut weights = Vec::with_capacity(graph.tensors.len());
        for t in &graph.tensors {
            weights.push(match &t.kind {
                TensorKind::Weight(w) => {
                    let bytes = stored_bytes(t.shape.numel(), precision);
                    if bytes > limits.max_binding_bytes {
                        return Err(Error::Plan {
                            tensor: t.name.clone(),
                            msg: format!(
                                "weight of {bytes} bytes exceeds the device's max_storage_buffer_binding_size {}",
                                limits.max_binding_bytes
                            ),
                        });
                    }
                    Some(buffer_with(
                        device,
                        &t.name,
                        &encode(&w.data, precision),
                        wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST | wgpu::BufferUsages::COPY_SRC,
                    ))
                }
                _ => None,
            });
        }
        let arena_usage = wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST | wgpu::BufferUsages::COPY_SRC;
        let slabs: Vec<wgpu::Buffer> = plan
            .slab_bytes
            .iter()
            .enumerate()
            .map(|(i, &b)| storage_buffer(device, &format!("arena {i}"), align(b, 16), arena_usage))
            .collect();
        let dummy = storage_buffer(device, "dummy", 16, wgpu::BufferUsages::STORAGE);

        // Lower every op; collect params into one uniform buffer at aligned offsets.
        let subgroups = gpu.has_subgroups() && !options.workgroup_reductions;
        let sizes = gpu.subgroup_kernel_sizes().filter(|_| subgroups);
        let env = std::env::var(kernels::BARRIER_FREE_ENV).ok();
        let rule = options.matmul_tiles.rule(super::is_software(gpu.info()), sizes, env.as_deref())?;
        let key_splits = options.key_splits.overridden_by(std::env::var(kernels::KEY_SPLITS_ENV).ok().as_deref())?;
        let mut descs: Vec<(usize, DispatchDesc)> = Vec::new();
        for &n in &plan.order {
            for d in kernels::lower(&graph, &graph.nodes[n], rule, key_splits)? {
                descs.push((n, d));
            }
        }
        let scratch_bytes = descs
            .iter()
            .flat_map(|(_, d)| d.binds.iter().copied())
            .filter_map(|b| match b {
                Bind::Scratch(bytes) => Some(bytes),
                _ => None,
            })
            .max()
            .unwrap_or(0);
        if scratch_bytes > gpu.limits().max_storage_buffer_binding_size as u64 {
            return Err(Error::Device(format!(
                "{}: {scratch_bytes} bytes of attention scratch exceed max_storage_buffer_binding_size",
                gpu.info().name
            )));
        }
        let scratch = storage_buffer(
            device,
            "scratch",
            scratch_bytes,
            wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST,
        );
        let ualign = gpu.limits().min_uniform_buffer_offset_alignment as u64;
        let mut uniform_bytes: Vec<u8> = Vec::new();
        let mut uniform_offsets = Vec::with_capacity(descs.len());
        for (_, d) in &descs {
            uniform_bytes.resize(align(uniform_bytes.len() as u64, ualign) as usize, 0);
            uniform_offsets.push(uniform_bytes.len() as u64);
            uniform_bytes.extend_from_slice(bytemuck::cast_slice(&d.params));
        }
        let uniforms = buffer_with(device, "params", &uniform_bytes, wgpu::BufferUsages::UNIFORM);

        // Pipelines come from the device's cache; bind groups are built here, once.
        let mut dispatches = Vec::with_capacity(descs.len());
        for (i, (node, d)) in descs.iter().enumerate() {
            let pipeline = gpu.pipeline(d.kernel, precision, subgroups);
            let param_size = (d.params.len() * 4) as u64;
            let mut entries = vec![wgpu::BindGroupEntry {
                binding: 0,
                resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                    buffer: &uniforms,
                    offset: uniform_offsets[i],
                    size: NonZeroU64::new(param_size),
                }),
            }];
            for (j, b) in d.binds.iter().enumerate() {
                let (buffer, offset, size) = match *b {
                    Bind::Dummy => (&dummy, 0, 16),
                    Bind::Scratch(bytes) => (&scratch, 0, bytes),
                    Bind::Tensor(t) => Self::locate(&graph, &plan, &slabs, &weights, precision, t),
                };
                entries.push(wgpu::BindGroupEntry {
                    binding: j as u32 + 1,
                    resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                        buffer,
                        offset,
                        size: NonZeroU64::new(size),
                    }),
                });
            }
            let bind_group = device.create_bind_group(&wgpu::BindGroupDescriptor {
                label: Some(&graph.nodes[*node].name),
                layout: &pipeline.get_bind_group_layout(0),
                entries: &entries,
            });
            dispatches.push(Dispatch {
                node: *node,
                kernel: d.kernel.entry,
                pipeline,
                bind_group,
                workgroups: d.workgroups,
            });
        }

        // Staging for inputs and outputs, sized once.
        let mut input_offsets = Vec::new();
        let mut at = 0u64;
        for &i in &graph.inputs {
            input_offsets.push(at);
            at += align(stored_bytes(graph.shape(i).numel(), precision), 16);
        }
        let staging_in =
            storage_buffer(device, "inputs", at, wgpu::BufferUsages::COPY_SRC | wgpu::BufferUsages::COPY_DST);
        let mut output_offsets = Vec::new();
        let mut at = 0u64;
        for &o in &graph.outputs {
            output_offsets.push(at);
            at += align(stored_bytes(graph.shape(o).numel(), precision), 16);
        }
        let readback =
            storage_buffer(device, "outputs", at, wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST);
        let poison = options.poison.then(|| {
            let largest = plan.slab_bytes.iter().copied().max().unwrap_or(16);
            let nan = vec![f32::NAN; (align(largest, 16) / precision.bytes()) as usize];
            buffer_with(device, "poison", &encode(&nan, precision), wgpu::BufferUsages::COPY_SRC)
        });

        let oom = pollster::block_on(oom.pop());
        let err = pollster::block_on(scope.pop());
        if let Some(e) = err.or(oom) {
            return Err(Error::Device(format!("{}: loading the graph failed: {e}", gpu.info().name)));
        }
        gpu.check_alive()?;
        Ok(GpuExecutable {
            gpu: gpu.clone(),
            precision,
            graph,
            plan,
            slabs,
            weights,
            dispatches,
            staging_in,
            input_offsets,
            readback,
            output_offsets,
            poison,
            _uniforms: uniforms,
            scratch,
            _dummy: dummy,
        })
    }

    /// Buffer, byte offset and byte size of a tensor.
    fn locate<'a>(
        graph: &Graph,
        plan: &Plan,
        slabs: &'a [wgpu::Buffer],
        weights: &'a [Option<wgpu::Buffer>],
        precision: Precision,
        t: TensorId,
    ) -> (&'a wgpu::Buffer, u64, u64) {
        match &weights[t.0] {
            Some(w) => (w, 0, stored_bytes(graph.shape(t).numel(), precision)),
            None => {
                let p = plan.range(t);
                (&slabs[p.slab], p.offset, p.bytes)
            }
        }
    }

    fn tensor_range(&self, t: TensorId) -> (&wgpu::Buffer, u64, u64) {
        Self::locate(&self.graph, &self.plan, &self.slabs, &self.weights, self.precision, t)
    }

    /// How this graph's tensors are stored on the device.
    pub fn precision(&self) -> Precision {
        self.precision
    }

    pub fn plan(&self) -> &Plan {
        &self.plan
    }

    pub fn graph(&self) -> &Graph {
        &self.graph
    }

    pub fn dispatch_count(&self) -> usize {
        self.dispatches.len()
    }

    /// Replaces a weight's values on the device without reloading (same shape). Ops whose inputs were all weights
    /// were folded into constants at load and do not see the change: reload the graph to change those.
    pub fn set_weight(&mut self, name: &str, value: &Tensor) -> Result<()> {
        let id = self.graph.tensors.iter().position(|t| t.name == name && matches!(t.kind, TensorKind::Weight(_)));
        let id =
            id.ok_or_else(|| Error::Input { name: name.into(), msg: "no weight of this name in the graph".into() })?;
        if value.shape != self.graph.tensors[id].shape {
            return Err(Error::Input {
                name: name.into(),
                msg: format!("expected shape {}, got {}", self.graph.tensors[id].shape, value.shape),
            });
        }
        let buffer = self.weights[id].as_ref().expect("weights have buffers");
        self.gpu.queue.write_buffer(buffer, 0, &encode(&value.data, self.precision));
        Ok(())
    }

    /// Records one run into `encoder` without submitting it, so that graphs chain on the device: host inputs go
    /// through staging, device inputs are copied from their buffers, and every dispatch goes into one compute pass
    /// (between two timestamps, when given). Read outputs with [`Self::output_range`].
    pub fn record(
        &self,
        encoder: &mut wgpu::CommandEncoder,
        inputs: &[Input<'_>],
        timestamps: Option<wgpu::ComputePassTimestampWrites<'_>>,
    ) -> Result<()> {
        self.record_inputs(encoder, inputs)?;
        self.record_pass(encoder, 0..self.dispatches.len(), timestamps);
        Ok(())
    }

    /// Checks the inputs, writes the host ones to staging and records every input's copy into the arena, after
    /// the poison fill if any.
    fn record_inputs(&self, encoder: &mut wgpu::CommandEncoder, inputs: &[Input<'_>]) -> Result<()> {
        self.gpu.check_alive()?;
        if inputs.len() != self.graph.inputs.len() {
            return Err(Error::Input {
                name: "<inputs>".into(),
                msg: format!("the graph takes {} inputs but {} were given", self.graph.inputs.len(), inputs.len()),
            });
        }
        for (k, (input, &id)) in inputs.iter().zip(&self.graph.inputs).enumerate() {
            let info = self.graph.info(id);
            match input {
                Input::Host(t) => {
                    crate::backend::check_input(info, t)?;
                    let bytes = encode(&t.data, self.precision);
                    self.gpu.queue.write_buffer(&self.staging_in, self.input_offsets[k], &bytes);
                }
                Input::Device(ranges) => {
                    let bytes: u64 = ranges.iter().map(|r| r.2).sum();
                    if bytes != stored_bytes(info.shape.numel(), self.precision) {
                        return Err(Error::Input {
                            name: info.name.clone(),
                            msg: format!("{bytes} bytes on the device for a tensor of shape {}", info.shape),
                        });
                    }
                }
            }
        }
        if let Some(poison) = &self.poison {
            for (slab, &bytes) in self.slabs.iter().zip(&self.plan.slab_bytes) {
                encoder.copy_buffer_to_buffer(poison, 0, slab, 0, align(bytes, 4));
            }
            let scratch = self.scratch.size().min(poison.size());
            encoder.copy_buffer_to_buffer(poison, 0, &self.scratch, 0, scratch);
        }
        for (k, (input, &id)) in inputs.iter().zip(&self.graph.inputs).enumerate() {
            // An input nobody reads has no placement.
            let Some(p) = self.plan.placement[id.0] else { continue };
            let slab = &self.slabs[p.slab];
            match input {
                Input::Host(_) => {
                    encoder.copy_buffer_to_buffer(&self.staging_in, self.input_offsets[k], slab, p.offset, p.bytes)
                }
                Input::Device(ranges) => {
                    let mut at = p.offset;
                    for &(buffer, offset, bytes) in ranges {
                        encoder.copy_buffer_to_buffer(buffer, offset, slab, at, bytes);
                        at += bytes;
                    }
                }
            }
        }
        Ok(())
    }

    /// Buffer, byte offset and bytes of output `k`, valid once a recorded run has executed.
    pub fn output_range(&self, k: usize) -> (&wgpu::Buffer, u64, u64) {
        self.tensor_range(self.graph.outputs[k])
    }

    fn record_dispatches(&self, encoder: &mut wgpu::CommandEncoder, which: impl Iterator<Item = usize>) {
        self.record_pass(encoder, which, None)
    }

    fn record_pass(
        &self,
        encoder: &mut wgpu::CommandEncoder,
        which: impl Iterator<Item = usize>,
        timestamp_writes: Option<wgpu::ComputePassTimestampWrites<'_>>,
    ) {
        let mut pass =
            encoder.begin_compute_pass(&wgpu::ComputePassDescriptor { label: Some("graph"), timestamp_writes });
        for i in which {
            let d = &self.dispatches[i];
            pass.set_pipeline(&d.pipeline);
            pass.set_bind_group(0, &d.bind_group, &[]);
            pass.dispatch_workgroups(d.workgroups[0], d.workgroups[1], d.workgroups[2]);
        }
    }

    fn submit_and_read_bytes(
        &self,
        encoder: wgpu::CommandEncoder,
        scope: wgpu::ErrorScopeGuard,
        buffer: &wgpu::Buffer,
    ) -> Result<Vec<u8>> {
        submit_and_read(&self.gpu, encoder, scope, buffer)
    }

    /// Where a run's time goes on this adapter: every dispatch of one run, with its op, kernel and device time.
    /// With TIMESTAMP_QUERY each dispatch gets its own compute pass between two timestamps, all in one submission;
    /// without it, each is submitted and waited for alone and timed on the host (which adds the submission's own
    /// cost: compare kernels with it, not the sum with a run).
    pub fn profile(&mut self, inputs: &[Tensor]) -> Result<Vec<DispatchTime>> {
        let device = &self.gpu.device;
        let scope = device.push_error_scope(wgpu::ErrorFilter::Validation);
        let mut encoder = device.create_command_encoder(&Default::default());
        self.record_inputs(&mut encoder, &host_inputs(inputs))?;
        let index = self.gpu.queue.submit([encoder.finish()]);
        let _ = device.poll(wgpu::PollType::Wait { submission_index: Some(index), timeout: None });
        if let Some(e) = pollster::block_on(scope.pop()) {
            return Err(Error::Device(e.to_string()));
        }
        // An op of several dispatches (a concatenation) carries its cost on the first.
        let time = |i: usize, seconds: f64| {
            let d = &self.dispatches[i];
            let first = i == 0 || self.dispatches[i - 1].node != d.node;
            let mut t = DispatchTime::of(&self.graph, d.node, d.kernel, seconds);
            if !first {
                t.cost = Default::default();
            }
            t
        };
        let mut times = Vec::with_capacity(self.dispatches.len());
        if !self.gpu.has_timestamps() {
            for i in 0..self.dispatches.len() {
                let start = std::time::Instant::now();
                let scope = device.push_error_scope(wgpu::ErrorFilter::Validation);
                let mut encoder = device.create_command_encoder(&Default::default());
                self.record_dispatches(&mut encoder, i..i + 1);
                let index = self.gpu.queue.submit([encoder.finish()]);
                let polled = device.poll(wgpu::PollType::Wait { submission_index: Some(index), timeout: None });
                if let Some(e) = pollster::block_on(scope.pop()) {
                    return Err(Error::Device(e.to_string()));
                }
                polled.map_err(|e| Error::Device(format!("waiting for the GPU failed: {e}")))?;
                times.push(time(i, start.elapsed().as_secs_f64()));
            }
            return Ok(times);
        }
        // wgpu caps a query set at 4096 queries: 2048 dispatches a batch.
        let period_ns = self.gpu.queue.get_timestamp_period() as f64;
        for batch in (0..self.dispatches.len()).collect::<Vec<_>>().chunks(2048) {
            let count = 2 * batch.len() as u32;
            let queries = device.create_query_set(&wgpu::QuerySetDescriptor {
                label: Some("profile"),
                ty: wgpu::QueryType::Timestamp,
                count,
            });
            let bytes = 8 * count as u64;
            let resolve = storage_buffer(
                device,
                "timestamps",
                bytes,
                wgpu::BufferUsages::QUERY_RESOLVE | wgpu::BufferUsages::COPY_SRC,
            );
            let readback = storage_buffer(
                device,
                "timestamps",
                bytes,
                wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            );
            let scope = device.push_error_scope(wgpu::ErrorFilter::Validation);
            let mut encoder = device.create_command_encoder(&Default::default());
            for (j, &i) in batch.iter().enumerate() {
                let stamps = wgpu::ComputePassTimestampWrites {
                    query_set: &queries,
                    beginning_of_pass_write_index: Some(2 * j as u32),
                    end_of_pass_write_index: Some(2 * j as u32 + 1),
                };
                self.record_pass(&mut encoder, i..i + 1, Some(stamps));
            }
            encoder.resolve_query_set(&queries, 0..count, &resolve, 0);
            encoder.copy_buffer_to_buffer(&resolve, 0, &readback, 0, bytes);
            let raw = self.submit_and_read_bytes(encoder, scope, &readback)?;
            let ticks: Vec<u64> = decode(&raw[..bytes as usize]);
            for (j, &i) in batch.iter().enumerate() {
                let elapsed = ticks[2 * j + 1].saturating_sub(ticks[2 * j]) as f64 * period_ns * 1e-9;
                times.push(time(i, elapsed));
            }
        }
        Ok(times)
    }

    /// Debug mode: runs the graph one op at a time, reads back every op's output and compares it with the CPU
    /// backend's. Returns (op name, NMSE) for every op, or names the first op whose NMSE exceeds `threshold`.
    pub fn run_debug(&mut self, inputs: &[Tensor], threshold: f64) -> Result<Vec<(String, f64)>> {
        check_inputs(&self.graph, inputs)?;
        let reference = CpuExecutable::new(self.graph.clone())?.run_keep_all(inputs)?;
        let device = &self.gpu.device;
        let scope = device.push_error_scope(wgpu::ErrorFilter::Validation);
        let mut encoder = device.create_command_encoder(&Default::default());
        self.record_inputs(&mut encoder, &host_inputs(inputs))?;
        self.gpu.queue.submit([encoder.finish()]);
        if let Some(e) = pollster::block_on(scope.pop()) {
            return Err(Error::Device(e.to_string()));
        }
        let mut report = Vec::new();
        let mut next = 0;
        for &n in &self.plan.order {
            let node = &self.graph.nodes[n];
            let first = next;
            while next < self.dispatches.len() && self.dispatches[next].node == n {
                next += 1;
            }
            if first == next {
                continue; // a reshape: nothing ran
            }
            let (buffer, offset, bytes) = self.tensor_range(node.output);
            let staging = storage_buffer(
                device,
                "debug readback",
                bytes,
                wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            );
            let scope = device.push_error_scope(wgpu::ErrorFilter::Validation);
            let mut encoder = device.create_command_encoder(&Default::default());
            self.record_dispatches(&mut encoder, first..next);
            encoder.copy_buffer_to_buffer(buffer, offset, &staging, 0, bytes);
            let want = reference[node.output.0].as_deref().expect("reference kept every tensor");
            let got = decode_values(&self.submit_and_read_bytes(encoder, scope, &staging)?, want.len(), self.precision);
            let e = nmse(&got, want);
            if e > threshold {
                return Err(Error::Divergence { op: node.name.clone(), nmse: e, threshold });
            }
            report.push((node.name.clone(), e));
        }
        Ok(report)
    }
}

impl Executable for GpuExecutable {
    fn run(&mut self, inputs: &[Tensor]) -> Result<Vec<Tensor>> {
        let device = &self.gpu.device;
        let scope = device.push_error_scope(wgpu::ErrorFilter::Validation);
        let mut encoder = device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("run") });
        self.record(&mut encoder, &host_inputs(inputs), None)?;
        for (k, &o) in self.graph.outputs.iter().enumerate() {
            let (buffer, offset, bytes) = self.tensor_range(o);
            encoder.copy_buffer_to_buffer(buffer, offset, &self.readback, self.output_offsets[k], bytes);
        }
        let all = self.submit_and_read_bytes(encoder, scope, &self.readback)?;
        Ok(self
            .graph
            .outputs
            .iter()
            .enumerate()
            .map(|(k, &o)| {
                let shape = self.graph.shape(o).clone();
                let data = decode_values(&all[self.output_offsets[k] as usize..], shape.numel(), self.precision);
                Tensor { shape, data }
            })
            .collect())
    }

    fn backend_name(&self) -> String {
        match self.precision {
            Precision::F32 => format!("gpu ({})", self.gpu.label()),
            Precision::F16 => format!("gpu ({}, f16 storage)", self.gpu.label()),
        }
    }

    fn profile(&mut self, inputs: &[Tensor]) -> Result<Vec<DispatchTime>> {
        GpuExecutable::profile(self, inputs)
    }
}

/// Submits `encoder`, waits for it, checks `scope` and the device, and returns the bytes of the mappable `buffer`.
pub(super) fn submit_and_read(
    gpu: &Gpu,
    encoder: wgpu::CommandEncoder,
    scope: wgpu::ErrorScopeGuard,
    buffer: &wgpu::Buffer,
) -> Result<Vec<u8>> {
    let index = gpu.queue.submit([encoder.finish()]);
    let slice = buffer.slice(..);
    let (tx, rx) = std::sync::mpsc::channel();
    slice.map_async(wgpu::MapMode::Read, move |r| {
        let _ = tx.send(r);
    });
    let polled = gpu.device.poll(wgpu::PollType::Wait { submission_index: Some(index), timeout: None });
    if let Some(e) = pollster::block_on(scope.pop()) {
        return Err(Error::Device(format!("{}: {e}", gpu.info().name)));
    }
    polled.map_err(|e| Error::Device(format!("{}: waiting for the GPU failed: {e}", gpu.info().name)))?;
    gpu.check_alive()?;
    match rx.recv() {
        Ok(Ok(())) => {}
        Ok(Err(e)) => return Err(Error::Device(format!("reading back results failed: {e}"))),
        Err(_) => return Err(Error::Device("the GPU never finished mapping the results".into())),
    }
    let data = {
        let view = slice.get_mapped_range().map_err(|e| Error::Device(format!("mapping results failed: {e}")))?;
        view.to_vec()
    };
    buffer.unmap();
    Ok(data)
}

/// Values from bytes read back (a copy: a `Vec<u8>` need not be aligned for `T`).
pub(super) fn decode<T: bytemuck::Pod>(bytes: &[u8]) -> Vec<T> {
    bytes.chunks_exact(std::mem::size_of::<T>()).map(bytemuck::pod_read_unaligned).collect()
}
