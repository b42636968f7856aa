//! The adapter's own peaks, measured by the probe kernels of shaders/probe.wgsl: FMA throughput and streaming
//! bandwidth, the denominators of the roofline fractions in `imitdiff bench --kernels`.

use super::kernels::{k, MatmulTiles};
use super::{Gpu, GpuOptions};
use crate::backend::Peaks;
use crate::error::{Error, Result};
use crate::graph::Graph;
use crate::tensor::{Rng, Tensor};
use std::time::Instant;

const FMA_GROUPS: u32 = 4096; // fma_peak threads: 4096 x 256
const COPY_BYTES: u64 = 64 << 20; // each of the copy's two buffers

/// Runs both probes on `gpu`, host-timed and sized to take tens of milliseconds whatever the adapter, so that the
/// submission's own cost vanishes beside them; best of a few runs each.
pub fn peaks(gpu: &Gpu) -> Result<Peaks> {
    gpu.check_alive()?;
    let probe = Probe::new(gpu);
    let mut iters = 64u32;
    let fma_seconds = loop {
        let t = probe.seconds("fma_peak", iters, FMA_GROUPS, 1)?;
        if t > 0.02 || iters >= 1 << 20 {
            break t;
        }
        iters = (iters as f64 * (0.03 / t.max(1e-6)).min(64.0)) as u32;
    };
    let flops = FMA_GROUPS as f64 * 256.0 * iters as f64 * 64.0;
    // One copy of 64 MiB takes well under a millisecond on a fast GPU: repeat it within one submission.
    let groups = (probe.bytes / 16).div_ceil(256) as u32;
    let once = probe.seconds("stream_copy", 0, groups, 1)?;
    let repeats = ((0.02 / once).ceil() as u32).clamp(1, 256);
    let copy_seconds = probe.seconds("stream_copy", 0, groups, repeats)? / repeats as f64;
    Ok(Peaks { gflops: flops / fma_seconds * 1e-9, gbps: 2.0 * probe.bytes as f64 / copy_seconds * 1e-9 })
}

/// Sides of the square matmuls `bench --kernels` times on both tile sizes on `gpu`: the reference GEMM of the
/// roofline, and the measurements that `MatmulTiles::Auto`'s threshold (`LARGE_TILE_GROUPS`) should come from. A
/// software adapter gets the smallest only: lavapipe takes about a minute for one 2048^3 product on 2 cores.
pub fn square_matmul_sides(gpu: &Gpu) -> &'static [usize] {
    if super::is_software(gpu.info()) {
        &[512]
    } else {
        &[512, 1024, 2048]
    }
}

/// The kernel time of an `n` x `n` by `n` x `n` f32 matmul on `tiles`: the best of three profiled runs after one
/// to warm up.
pub fn square_matmul_seconds(gpu: &Gpu, n: usize, tiles: MatmulTiles) -> Result<f64> {
    let mut g = Graph::new();
    let (a, b) = (g.input("a", [n, n])?, g.input("b", [n, n])?);
    let c = g.matmul(a, b, false)?;
    g.output(c);
    let mut rng = Rng::new(n as u64);
    let inputs = [Tensor::randn([n, n], 1.0, &mut rng), Tensor::randn([n, n], 1.0, &mut rng)];
    best_kernel_seconds(gpu, g, &inputs, tiles)
}

/// The 3x3 convolution (stride 1, padding 1, `channels` in and out, on a `side` x `side` map) that `bench
/// --kernels` times on both tile sizes on `gpu`: the real-world preset's costliest, its FPN's and hr_smooth's 256
/// channels on the 112 x 112 map of a 448 px view; half the channels and side on a software adapter.
pub fn reference_conv(gpu: &Gpu) -> (usize, usize) {
    if super::is_software(gpu.info()) {
        (128, 56)
    } else {
        (256, 112)
    }
}

/// The kernel time of `reference_conv`'s convolution at (`channels`, `side`) on `tiles`, as `square_matmul_seconds`.
pub fn conv3x3_seconds(gpu: &Gpu, channels: usize, side: usize, tiles: MatmulTiles) -> Result<f64> {
    let mut g = Graph::new();
    let x = g.input("x", [1, channels, side, side])?;
    let w = g.input("w", [channels, channels, 3, 3])?;
    let y = g.conv2d(x, w, None, [1, 1], [1, 1], 1)?;
    g.output(y);
    let mut rng = Rng::new(side as u64);
    let inputs = [
        Tensor::randn([1, channels, side, side], 1.0, &mut rng),
        Tensor::randn([channels, channels, 3, 3], 0.1, &mut rng),
    ];
    best_kernel_seconds(gpu, g, &inputs, tiles)
}

fn best_kernel_seconds(gpu: &Gpu, g: Graph, inputs: &[Tensor], tiles: MatmulTiles) -> Result<f64> {
    let mut exe = gpu.load(g, GpuOptions { matmul_tiles: tiles, ..Default::default() })?;
    crate::Executable::run(&mut exe, inputs)?;
    let mut best = f64::INFINITY;
    for _ in 0..3 {
        best = best.min(exe.profile(inputs)?.iter().map(|t| t.seconds).sum());
    }
    Ok(best)
}

struct Probe<'a> {
    gpu: &'a Gpu,
    bytes: u64,
    params: wgpu::Buffer,
    src: wgpu::Buffer,
    dst: wgpu::Buffer,
}

impl<'a> Probe<'a> {
    fn new(gpu: &'a Gpu) -> Probe<'a> {
        let device = &gpu.device;
        let bytes = COPY_BYTES.min(gpu.plan_limits().max_binding_bytes) / 16 * 16;
        let buffer = |label, size, usage| {
            device.create_buffer(&wgpu::BufferDescriptor { label: Some(label), size, usage, mapped_at_creation: false })
        };
        let storage = wgpu::BufferUsages::STORAGE;
        Probe {
            gpu,
            bytes,
            params: buffer("probe params", 16, wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST),
            src: buffer("probe src", bytes, storage),
            dst: buffer("probe dst", bytes, storage),
        }
    }

    /// The best of three host-timed submissions of `repeats` dispatches of `entry`.
    fn seconds(&self, entry: &'static str, iters: u32, groups: u32, repeats: u32) -> Result<f64> {
        let (gpu, device) = (self.gpu, &self.gpu.device);
        let n = (self.bytes / 16) as u32;
        gpu.queue.write_buffer(&self.params, 0, bytemuck::cast_slice(&[iters, n, 0, 0]));
        let pipeline = gpu.pipeline(k("probe.wgsl", entry), super::Precision::F32, false);
        // The layout comes from the shader, so fma_peak, which reads no source, has no binding 1.
        let mut entries = vec![wgpu::BindGroupEntry { binding: 0, resource: self.params.as_entire_binding() }];
        if entry == "stream_copy" {
            entries.push(wgpu::BindGroupEntry { binding: 1, resource: self.src.as_entire_binding() });
        }
        entries.push(wgpu::BindGroupEntry { binding: 2, resource: self.dst.as_entire_binding() });
        let bind_group = device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some(entry),
            layout: &pipeline.get_bind_group_layout(0),
            entries: &entries,
        });
        let failed = |e: String| Error::Device(format!("{}: probe {entry}: {e}", gpu.info().name));
        let mut best = f64::INFINITY;
        for _ in 0..3 {
            let scope = device.push_error_scope(wgpu::ErrorFilter::Validation);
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
            let polled = device.poll(wgpu::PollType::Wait { submission_index: Some(index), timeout: None });
            if let Some(e) = pollster::block_on(scope.pop()) {
                return Err(failed(e.to_string()));
            }
            polled.map_err(|e| failed(e.to_string()))?;
            best = best.min(start.elapsed().as_secs_f64());
        }
        Ok(best)
    }
}
