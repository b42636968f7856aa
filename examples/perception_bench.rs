//! Times the perception stack (F_sem of every camera, one control step) on the CPU backend and prints one JSON line.
//! tools/bench/bench_perception.py drives it beside PyTorch with the same weights.
//! Usage: perception_bench config real_world|real_world_fast|simulation   (prints the preset as JSON)
//!        perception_bench run WEIGHTS CONFIG_JSON CAMERAS REPS

use imitdiff::model::perception::{Perception, PerceptionConfig};
use imitdiff::model::weights::WeightFile;
use imitdiff::{CpuExecutable, CpuPrecision, Executable, Graph, Rng, Tensor};
use std::time::Instant;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    match args.iter().map(String::as_str).collect::<Vec<_>>().as_slice() {
        ["config", name] => {
            let cfg = match *name {
                "real_world" => PerceptionConfig::real_world(),
                "real_world_fast" => PerceptionConfig::real_world_fast(),
                "simulation" => PerceptionConfig::simulation(),
                other => return Err(format!("unknown preset {other}").into()),
            };
            println!("{}", serde_json::to_string(&cfg)?);
        }
        ["run", weights, config, cams, reps] => {
            let cfg: PerceptionConfig = serde_json::from_str(&std::fs::read_to_string(config)?)?;
            let (cams, reps): (usize, usize) = (cams.parse()?, reps.parse()?);
            let file = WeightFile::open(weights)?;
            let t0 = Instant::now();
            let mut g = Graph::new();
            let s = cfg.vit.image_size;
            let lr = g.input("lr_frames", [cams, 3, s, s])?;
            let masks = g.input("masks", [cams, 3, s, s])?;
            let hr = g.input("hr_frames", [cams, 3, cfg.hr_image_size, cfg.hr_image_size])?;
            let p = file.read("", |r| Perception::declare(&mut g, &cfg, r))?;
            let out = p.forward(&mut g, lr, masks, hr)?;
            g.output(out);
            // At IMITDIFF_CPU_PRECISION's GEMM precision, if set.
            let mut exe = CpuExecutable::with_precision(g, CpuPrecision::forced()?.unwrap_or_default())?;
            let load_ms = t0.elapsed().as_secs_f64() * 1e3;
            let mut rng = Rng::new(0);
            let inputs = vec![
                Tensor::randn([cams, 3, s, s], 1.0, &mut rng),
                Tensor::randn([cams, 3, s, s], 1.0, &mut rng),
                Tensor::randn([cams, 3, cfg.hr_image_size, cfg.hr_image_size], 1.0, &mut rng),
            ];
            exe.run(&inputs)?;
            let mut times = Vec::new();
            for _ in 0..reps {
                let t = Instant::now();
                exe.run(&inputs)?;
                times.push(t.elapsed().as_secs_f64() * 1e3);
            }
            times.sort_by(f64::total_cmp);
            let plan = exe.plan();
            println!(
                "{{\"median_ms\": {:.2}, \"load_ms\": {load_ms:.0}, \"peak_live_bytes\": {}, \"total_intermediate_bytes\": {}, \"backend\": \"{}\"}}",
                times[times.len() / 2],
                plan.peak_live_bytes,
                plan.total_bytes,
                exe.backend_name()
            );
        }
        _ => return Err("usage: perception_bench config NAME | run WEIGHTS CONFIG_JSON CAMERAS REPS".into()),
    }
    Ok(())
}
