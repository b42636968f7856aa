//! Soak: 10,000 consecutive act() calls on the tiny test policy on the CPU (~20 s here), and 600 on the GPU
//! (lavapipe takes ~80 ms a call, most of it per-dispatch overhead), with no growth in resident memory and the
//! same actions every time a seed comes round again.

mod common;

use imitdiff::image::{GrayImage, RgbImage};
use imitdiff::{ActionChunk, BackendChoice, CameraObservation, Masks, Observation, Policy};
use std::path::Path;

const SEEDS: usize = 10;

/// Resident set size in bytes (Linux: /proc/self/statm, in pages of 4 KiB); None elsewhere.
fn resident_bytes() -> Option<u64> {
    let statm = std::fs::read_to_string("/proc/self/statm").ok()?;
    Some(statm.split_whitespace().nth(1)?.parse::<u64>().ok()? * 4096)
}

fn observation() -> Observation {
    let frame =
        RgbImage::from_fn(45, 37, |x, y| imitdiff::image::Rgb([(x * 5) as u8, (y * 6) as u8, ((x + y) * 3) as u8]));
    let mask = GrayImage::from_fn(45, 37, |x, y| {
        imitdiff::image::Luma([if (10..30).contains(&x) && y > 12 { 255 } else { 0 }])
    });
    let cam = CameraObservation { frame, masks: Masks::Objects(vec![mask]) };
    Observation { cameras: vec![cam.clone(), cam], state: vec![0.1, 0.5, 0.2, -0.3, 0.3] }
}

/// `calls` act() calls; resident memory may not grow by more than `max_growth` after the first tenth.
fn soak(backend: BackendChoice, calls: usize, max_growth: f64) {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tiny_policy");
    let mut policy = Policy::load(dir, backend).unwrap();
    let obs = observation();
    let mut first: Vec<ActionChunk> = Vec::new();
    let mut after_warmup = None;
    let start = std::time::Instant::now();
    for i in 0..calls {
        // Each seed starts an episode of two steps; the second step sees a stacked history.
        if i % 2 == 0 {
            policy.reset();
            policy.set_seed(((i / 2) % SEEDS) as u64);
        }
        let chunk = policy.act(&obs).unwrap();
        match first.get(i % (2 * SEEDS)) {
            None => first.push(chunk),
            Some(want) => assert_eq!(&chunk, want, "call {i}: same seed, different actions"),
        }
        if i == calls / 10 {
            after_warmup = resident_bytes();
        }
    }
    let name = policy.backend_name();
    if let (Some(a), Some(b)) = (after_warmup, resident_bytes()) {
        let growth = b as f64 - a as f64;
        println!(
            "{name}: {calls} calls in {:.1} s; resident {:.1} MiB -> {:.1} MiB",
            start.elapsed().as_secs_f64(),
            a as f64 / 1048576.0,
            b as f64 / 1048576.0
        );
        assert!(growth < max_growth, "{name}: resident memory grew by {:.1} MiB", growth / 1048576.0);
    }
}

#[test]
fn ten_thousand_calls_on_the_cpu() {
    // A leak of 1 KiB per call would add ~9 MiB over the last 9,000 calls.
    soak(BackendChoice::Cpu, 10_000, 4.0 * 1048576.0);
}

#[test]
fn ten_thousand_calls_on_the_gpu() {
    if common::gpu().is_some() {
        // A leak of 2 KiB per call would add ~1 MiB over the last 540 calls.
        soak(BackendChoice::Gpu(Default::default()), 600, 1048576.0);
    }
}
