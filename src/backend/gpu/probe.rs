//! The adapter's own peaks, measured by the probe kernels of shaders/probe.wgsl: FMA throughput and streaming
//! bandwidth, the denominators of the roofline fractions in `imitdiff bench --kernels`.

use super::kernels::k;
use super::Gpu;
use crate::backend::Peaks;
use crate::error::{Error, Result};
use std::time::Instant;

const GROUPS: u32 = 4096; // fma_peak threads = 4096 x 256
const COPY_BYTES: u64 = 64 << 20; // per buffer

/// Runs both probes on `gpu`, best of a few runs each, sized to take milliseconds even on a software adapter.
pub fn peaks(gpu: &Gpu) -> Result<Peaks> {
    gpu.check_alive()?;
    let device = &gpu.device;
    let bytes = COPY_BYTES.min(gpu.plan_limits().max_binding_bytes) / 16 * 16;
    let usage = wgpu::BufferUsages::STORAGE;
    let buffer = |label| {
        device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(label),
            size: bytes,
            usage,
            mapped_at_creation: false,
        })
    };
    let (src, dst) = (buffer("probe src"), buffer("probe dst"));
    let params = device.create_buffer(&wgpu::BufferDescriptor {
        label: Some("probe params"),
        size: 16,
        usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
        mapped_at_creation: false,
    });
    let run = |entry: &'static str, iters: u32, groups: u32| -> Result<f64> {
        let n = (bytes / 16) as u32;
        gpu.queue.write_buffer(&params, 0, bytemuck::cast_slice(&[iters, n, 0, 0]));
        let pipeline = gpu.pipeline(k("probe.wgsl", entry));
        let bind_group = device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some(entry),
            layout: &pipeline.get_bind_group_layout(0),
            entries: &probe_bindings(entry, &params, &src, &dst),
        });
        let scope = device.push_error_scope(wgpu::ErrorFilter::Validation);
        let mut encoder = device.create_command_encoder(&Default::default());
        {
            let mut pass = encoder.begin_compute_pass(&Default::default());
            pass.set_pipeline(&pipeline);
            pass.set_bind_group(0, &bind_group, &[]);
            pass.dispatch_workgroups(groups, 1, 1);
        }
        let start = Instant::now();
        let index = gpu.queue.submit([encoder.finish()]);
        device
            .poll(wgpu::PollType::Wait { submission_index: Some(index), timeout: None })
            .map_err(|e| Error::Device(format!("{}: probe {entry}: {e}", gpu.info().name)))?;
        if let Some(e) = pollster::block_on(scope.pop()) {
            return Err(Error::Device(format!("{}: probe {entry}: {e}", gpu.info().name)));
        }
        Ok(start.elapsed().as_secs_f64())
    };
    let best = |entry, iters, groups| -> Result<f64> {
        let mut best = f64::INFINITY;
        for _ in 0..5 {
            best = best.min(run(entry, iters, groups)?);
        }
        Ok(best)
    };
    // Host-timed, so each probe runs long enough (tens of milliseconds) for the submission to vanish beside it.
    let mut iters = 64u32;
    let fma = loop {
        let t = best("fma_peak", iters, GROUPS)?;
        if t > 0.02 || iters >= 1 << 20 {
            break (GROUPS as f64 * 256.0) * iters as f64 * 64.0 / t;
        }
        iters = (iters as f64 * (0.03 / t.max(1e-6)).min(64.0)) as u32;
    };
    let copy_groups = (bytes / 16).div_ceil(256) as u32;
    // One copy of 64 MiB is under 0.1 ms on a fast GPU: repeat it inside one submission instead.
    let copy = best("stream_copy", 0, copy_groups)?;
    let repeats = ((0.02 / copy).ceil() as u32).clamp(1, 256);
    let copy = if repeats > 1 { repeated_copy(gpu, &params, &src, &dst, copy_groups, repeats)? } else { copy };
    Ok(Peaks { gflops: fma * 1e-9, gbps: 2.0 * bytes as f64 / copy * 1e-9 })
}

/// Seconds per copy, `repeats` copies in one submission.
fn repeated_copy(
    gpu: &Gpu,
    params: &wgpu::Buffer,
    src: &wgpu::Buffer,
    dst: &wgpu::Buffer,
    groups: u32,
    repeats: u32,
) -> Result<f64> {
    let device = &gpu.device;
    let pipeline = gpu.pipeline(k("probe.wgsl", "stream_copy"));
    let bind_group = device.create_bind_group(&wgpu::BindGroupDescriptor {
        label: Some("stream_copy"),
        layout: &pipeline.get_bind_group_layout(0),
        entries: &probe_bindings("stream_copy", params, src, dst),
    });
    let mut best = f64::INFINITY;
    for _ in 0..3 {
        let mut encoder = device.create_command_encoder(&Default::default());
        {
            let mut pass = encoder.begin_compute_pass(&Default::default());
            pass.set_pipeline(&pipeline);
            pass.set_bind_group(0, &bind_group, &[]);
            for _ in 0..repeats {
                pass.dispatch_workgroups(groups, 1, 1);
            }
        }
        let start = Instant::now();
        let index = gpu.queue.submit([encoder.finish()]);
        device
            .poll(wgpu::PollType::Wait { submission_index: Some(index), timeout: None })
            .map_err(|e| Error::Device(format!("{}: probe stream_copy: {e}", gpu.info().name)))?;
        best = best.min(start.elapsed().as_secs_f64() / repeats as f64);
    }
    Ok(best)
}

/// The bindings an entry point uses (its pipeline's layout is derived from the shader, so fma_peak has no source).
fn probe_bindings<'a>(
    entry: &str,
    params: &'a wgpu::Buffer,
    src: &'a wgpu::Buffer,
    dst: &'a wgpu::Buffer,
) -> Vec<wgpu::BindGroupEntry<'a>> {
    let mut entries = vec![wgpu::BindGroupEntry { binding: 0, resource: params.as_entire_binding() }];
    if entry == "stream_copy" {
        entries.push(wgpu::BindGroupEntry { binding: 1, resource: src.as_entire_binding() });
    }
    entries.push(wgpu::BindGroupEntry { binding: 2, resource: dst.as_entire_binding() });
    entries
}
