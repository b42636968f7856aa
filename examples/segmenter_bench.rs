//! Times the segmenter, one frame per run, for a number of boxes on one backend, and prints one JSON line per
//! setting. tools/bench/bench_segmenter.py writes the weights (MobileSAM's, random, converted from ultralytics'
//! build_mobile_sam; or a shipped segmenter's), runs this, and times PyTorch on the same weights in the same run.
//! CONFIG is `mobile_sam` (MobileSAM at IMAGE_SIZE) or a segmenter.json; the frame is a WIDTHxHEIGHT gradient.
//! Usage: cargo run --release --example segmenter_bench -- WEIGHTS CONFIG cpu|gpu IMAGE_SIZE WIDTHxHEIGHT REPS
//!        OBJECTS...
use imitdiff::model::weights::WeightFile;
use imitdiff::policy::BackendChoice;
use imitdiff::segment::{Prompt, Segmenter, SegmenterConfig};
use std::time::Instant;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let usage =
        "usage: segmenter_bench WEIGHTS mobile_sam|SEGMENTER_JSON cpu|gpu IMAGE_SIZE WIDTHxHEIGHT REPS OBJECTS...";
    let [weights, config, backend, size, frame, reps, objects @ ..] = args.as_slice() else {
        return Err(usage.into());
    };
    let (size, reps): (usize, usize) = (size.parse()?, reps.parse()?);
    let (width, height) = frame.split_once('x').ok_or(usage)?;
    let (width, height): (u32, u32) = (width.parse()?, height.parse()?);
    let mut cfg = match config.as_str() {
        "mobile_sam" => SegmenterConfig::mobile_sam(),
        path => serde_json::from_str(&std::fs::read_to_string(path)?)?,
    };
    cfg.encoder.image_size = size;
    cfg.decoder.image_size = size;
    cfg.decoder.embedding_side = size / 16;
    let t0 = Instant::now();
    let mut seg = Segmenter::load(cfg, WeightFile::open(weights)?, backend.parse::<BackendChoice>()?)?;
    let load_ms = t0.elapsed().as_secs_f64() * 1e3;
    // A gradient (what the frame shows does not change the time).
    let frame = image::RgbImage::from_fn(width, height, |x, y| {
        image::Rgb([
            (x * 640 / width / 3) as u8,
            (y * 480 / height / 2) as u8,
            ((x * 640 / width + y * 480 / height) / 5) as u8,
        ])
    });
    for n in objects {
        let n: usize = n.parse()?;
        // Boxes of a 640 x 480 frame's proportions, scaled to this one.
        let (sx, sy) = (width as f32 / 640.0, height as f32 / 480.0);
        let boxes: Vec<Prompt> = (0..n)
            .map(|i| Prompt::Box([40.0 * i as f32 * sx, 30.0 * sy, (40.0 * i as f32 + 200.0) * sx, 300.0 * sy]))
            .collect();
        seg.segment(&frame, &boxes)?; // builds the graph for n boxes, warms up
        let mut times: Vec<f64> = (0..reps)
            .map(|_| {
                let t = Instant::now();
                seg.segment(&frame, &boxes).map(|_| t.elapsed().as_secs_f64() * 1e3)
            })
            .collect::<Result<_, _>>()?;
        times.sort_by(f64::total_cmp);
        println!(
            "{{\"image_size\": {size}, \"objects\": {n}, \"backend\": \"{}\", \"median_ms\": {:.1}, \"load_ms\": {load_ms:.0}}}",
            seg.backend_name(),
            times[times.len() / 2]
        );
    }
    Ok(())
}
