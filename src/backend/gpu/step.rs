//! One control step of a policy on the GPU as one submission: the input stage (the frames resized and normalised,
//! the mask images, and the segmenter where the step segments), perception of its outputs, the new observation's
//! F_sem kept on the device in a ring of observations, the action head over the last `horizon` of them, and only
//! the action chunk (and the segmenter's masks) read back. The host uploads the frames at their own sizes, the
//! state and the noise: the resized frames, the mask images the stage composes and F_sem never cross the bus.

use super::executor::{decode, decode_values, submit_and_read, GpuExecutable, Input};
use super::Gpu;
use crate::error::{Error, Result};
use crate::tensor::Tensor;
use std::time::Duration;

/// F_sem of the last observations, one slot each, on the device. It has one slot more than the horizon, so the
/// step being computed writes a slot no history entry uses, and a failed step leaves the history intact.
pub struct FeatureRing {
    gpu: Gpu,
    buffer: wgpu::Buffer,
    slot_bytes: u64,
    slots: usize,
    chunk_bytes: u64,
    /// The chunk, the pass timestamps (with timestamp queries), then the input stage's outputs after perception's
    /// three; grown when a stage needs more.
    readback: wgpu::Buffer,
    timestamps: Option<(wgpu::QuerySet, wgpu::Buffer)>,
}

/// What a step moved and ran on the GPU: its input stage, perception and action head.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct StepStats {
    pub submissions: usize,
    pub dispatches: usize,
    /// Host to device: the frames at their own sizes, the mask images composed on the host, the state and the noise
    /// (and, where the step segments, the prompt tokens and the trackers' thresholds and fallback masks).
    pub uploaded_bytes: u64,
    /// Device to host: the chunk and the timestamps (and the segmenter's masks, choices and IoUs).
    pub read_back_bytes: u64,
}

impl std::ops::AddAssign for StepStats {
    fn add_assign(&mut self, other: StepStats) {
        self.submissions += other.submissions;
        self.dispatches += other.dispatches;
        self.uploaded_bytes += other.uploaded_bytes;
        self.read_back_bytes += other.read_back_bytes;
    }
}

pub struct StepOutput {
    /// The action head's output, normalised.
    pub chunk: Vec<f32>,
    /// The input stage's outputs after perception's three (the segmenter's, where the step segments).
    pub segmented: Vec<Tensor>,
    /// Device time of the input stage, of perception and of the action head, where the adapter has timestamp
    /// queries.
    pub device_times: Option<[Duration; 3]>,
    pub stats: StepStats,
}

/// The input stage of a step: its executable and host inputs. Its first three outputs are perception's inputs; the
/// rest are read back.
pub type InputStage<'a> = (&'a GpuExecutable, &'a [Tensor]);

/// Perception's inputs: the frames at the low resolution, the mask images, the frames at the high resolution.
const PERCEPTION_INPUTS: usize = 3;

/// Three passes, two timestamps each.
const TIMESTAMPS: u32 = 6;
const TIMESTAMP_BYTES: u64 = TIMESTAMPS as u64 * 8;

impl FeatureRing {
    /// A ring for F_sem of `slot_bytes` and `horizon` observations, and the readback of a `chunk_bytes` chunk.
    pub fn new(gpu: &Gpu, slot_bytes: u64, horizon: usize, chunk_bytes: u64) -> Result<FeatureRing> {
        let slots = horizon + 1;
        let size = slot_bytes.checked_mul(slots as u64).filter(|&b| b <= gpu.limits().max_buffer_size);
        let size = size.ok_or_else(|| {
            Error::Device(format!("{}: {slots} observations of F_sem exceed max_buffer_size", gpu.info().name))
        })?;
        let usage = wgpu::BufferUsages::COPY_SRC | wgpu::BufferUsages::COPY_DST;
        let buffer = gpu.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("F_sem ring"),
            size: size.max(16),
            usage,
            mapped_at_creation: false,
        });
        let timestamps = gpu.has_timestamps().then(|| {
            let set = gpu.device.create_query_set(&wgpu::QuerySetDescriptor {
                label: Some("step timestamps"),
                ty: wgpu::QueryType::Timestamp,
                count: TIMESTAMPS,
            });
            let resolve = gpu.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("step timestamps"),
                size: TIMESTAMP_BYTES,
                usage: wgpu::BufferUsages::QUERY_RESOLVE | wgpu::BufferUsages::COPY_SRC,
                mapped_at_creation: false,
            });
            (set, resolve)
        });
        let readback = readback_buffer(gpu, chunk_bytes.div_ceil(8) * 8 + TIMESTAMP_BYTES);
        Ok(FeatureRing { gpu: gpu.clone(), buffer, slot_bytes, slots, chunk_bytes, readback, timestamps })
    }

    /// The slot a step may write: one no history entry uses (`history` holds the slots of the observations the
    /// policy keeps).
    pub fn free_slot(&self, history: &[usize]) -> usize {
        (0..self.slots).find(|s| !history.contains(s)).expect("one slot more than the horizon")
    }

    /// One control step: the input stage, then perception on its outputs writes the new observation's F_sem into
    /// `slot` (from [`Self::free_slot`]), and the action head reads its memory from the slots of `memory`, oldest
    /// first, the new one included. `head_inputs` are the action head's after its memory (the state history and the
    /// noise).
    pub fn step(
        &mut self,
        (stage, stage_inputs): InputStage,
        perception: &GpuExecutable,
        head: &GpuExecutable,
        slot: usize,
        memory: &[usize],
        head_inputs: &[Tensor],
    ) -> Result<StepOutput> {
        let gpu = self.gpu.clone();
        let (f_sem, f_offset, f_bytes) = perception.output_range(0);
        if f_bytes != self.slot_bytes {
            return Err(Error::Device(format!(
                "F_sem of {f_bytes} bytes for a ring of {} byte slots",
                self.slot_bytes
            )));
        }
        let (chunk, c_offset, c_bytes) = head.output_range(0);
        if c_bytes != self.chunk_bytes {
            return Err(Error::Device(format!("a chunk of {c_bytes} bytes for a readback of {}", self.chunk_bytes)));
        }
        // The readback: the chunk, the timestamps, then the stage's outputs, each at a multiple of 8 bytes.
        let stamps_at = c_bytes.div_ceil(8) * 8;
        let mut read = vec![(chunk, c_offset, c_bytes, 0)];
        let mut at = stamps_at + TIMESTAMP_BYTES;
        let read_from_stage = PERCEPTION_INPUTS..stage.graph().outputs.len();
        for k in read_from_stage.clone() {
            let (buffer, offset, bytes) = stage.output_range(k);
            read.push((buffer, offset, bytes, at));
            at += bytes.div_ceil(8) * 8;
        }
        if self.readback.size() < at {
            self.readback = readback_buffer(&gpu, at);
        }
        let scope = gpu.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let mut encoder = gpu.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("step") });
        let pass_times = |first: u32| {
            self.timestamps.as_ref().map(|(set, _)| wgpu::ComputePassTimestampWrites {
                query_set: set,
                beginning_of_pass_write_index: Some(first),
                end_of_pass_write_index: Some(first + 1),
            })
        };
        let host: Vec<Input> = stage_inputs.iter().map(Input::Host).collect();
        stage.record(&mut encoder, &host, pass_times(0))?;
        let on_device: Vec<Input> =
            (0..PERCEPTION_INPUTS).map(|k| Input::Device(vec![stage.output_range(k)])).collect();
        perception.record(&mut encoder, &on_device, pass_times(2))?;
        encoder.copy_buffer_to_buffer(f_sem, f_offset, &self.buffer, slot as u64 * self.slot_bytes, f_bytes);
        let memory = memory.iter().map(|&s| (&self.buffer, s as u64 * self.slot_bytes, self.slot_bytes)).collect();
        let mut inputs = vec![Input::Device(memory)];
        inputs.extend(head_inputs.iter().map(Input::Host));
        head.record(&mut encoder, &inputs, pass_times(4))?;
        for &(buffer, offset, bytes, to) in &read {
            encoder.copy_buffer_to_buffer(buffer, offset, &self.readback, to, bytes);
        }
        if let Some((set, resolve)) = &self.timestamps {
            encoder.resolve_query_set(set, 0..TIMESTAMPS, resolve, 0);
            encoder.copy_buffer_to_buffer(resolve, 0, &self.readback, stamps_at, TIMESTAMP_BYTES);
        }
        let bytes = submit_and_read(&gpu, encoder, scope, &self.readback)?;
        let values = |exe: &GpuExecutable, k: usize, at: u64| {
            let shape = exe.graph().shape(exe.graph().outputs[k]).clone();
            let data = decode_values(&bytes[at as usize..], shape.numel(), exe.precision());
            Tensor { shape, data }
        };
        let chunk = values(head, 0, 0).data;
        let segmented = read_from_stage.zip(&read[1..]).map(|(k, r)| values(stage, k, r.3)).collect();
        let device_times = self.timestamps.as_ref().map(|_| {
            let t: Vec<u64> = decode(&bytes[stamps_at as usize..(stamps_at + TIMESTAMP_BYTES) as usize]);
            let ns = gpu.queue.get_timestamp_period() as f64;
            let span = |a: u64, b: u64| Duration::from_secs_f64(b.saturating_sub(a) as f64 * ns * 1e-9);
            [span(t[0], t[1]), span(t[2], t[3]), span(t[4], t[5])]
        });
        let bytes_of = |exe: &GpuExecutable, ts: &[Tensor]| -> u64 {
            ts.iter().map(|t| exe.precision().bytes() * t.data.len() as u64).sum()
        };
        let dispatches = stage.dispatch_count() + perception.dispatch_count() + head.dispatch_count();
        let uploaded = bytes_of(stage, stage_inputs) + bytes_of(head, head_inputs);
        let read_back: u64 = read.iter().map(|r| r.2).sum();
        let stats = StepStats {
            submissions: 1,
            dispatches,
            uploaded_bytes: uploaded,
            read_back_bytes: read_back + if self.timestamps.is_some() { TIMESTAMP_BYTES } else { 0 },
        };
        Ok(StepOutput { chunk, segmented, device_times, stats })
    }
}

fn readback_buffer(gpu: &Gpu, size: u64) -> wgpu::Buffer {
    gpu.device.create_buffer(&wgpu::BufferDescriptor {
        label: Some("step readback"),
        size,
        usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
        mapped_at_creation: false,
    })
}
