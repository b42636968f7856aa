//! Times the segmenter, one frame per run, for a number of boxes on one backend, and prints one JSON line per
//! setting. tools/bench/bench_segmenter.py writes MobileSAM's weights (random, converted from ultralytics'
//! build_mobile_sam), runs this, and times PyTorch on the same weights in the same run.
//! Usage: cargo run --release --example segmenter_bench -- WEIGHTS cpu|gpu IMAGE_SIZE REPS OBJECTS...
use imitdiff::model::weights::WeightFile;
use imitdiff::policy::BackendChoice;
use imitdiff::segment::{Segmenter, SegmenterConfig};
use std::time::Instant;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [weights, backend, size, reps, objects @ ..] = args.as_slice() else {
        return Err("usage: segmenter_bench WEIGHTS cpu|gpu IMAGE_SIZE REPS OBJECTS...".into());
    };
    let (size, reps): (usize, usize) = (size.parse()?, reps.parse()?);
    let mut cfg = SegmenterConfig::mobile_sam();
    cfg.encoder.image_size = size;
    cfg.decoder.image_size = size;
    cfg.decoder.embedding_side = size / 16;
    let t0 = Instant::now();
    let mut seg = Segmenter::load(cfg, WeightFile::open(weights)?, backend.parse::<BackendChoice>()?)?;
    let load_ms = t0.elapsed().as_secs_f64() * 1e3;
    // A 640 x 480 camera frame (a gradient; the weights are random, so what it shows does not matter).
    let frame =
        image::RgbImage::from_fn(640, 480, |x, y| image::Rgb([(x / 3) as u8, (y / 2) as u8, ((x + y) / 5) as u8]));
    for n in objects {
        let n: usize = n.parse()?;
        let boxes: Vec<[f32; 4]> = (0..n).map(|i| [40.0 * i as f32, 30.0, 40.0 * i as f32 + 200.0, 300.0]).collect();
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
