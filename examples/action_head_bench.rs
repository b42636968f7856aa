//! Times the action head, one control step per run, for each sampler on one backend, and prints one JSON line per
//! sampler. tools/bench/bench_action_head.py writes the weights (random, from the PyTorch reference), runs this, and
//! times PyTorch eager on the same weights and steps in the same run.
//! Usage: cargo run --release --example action_head_bench -- WEIGHTS CONFIG_JSON cpu|gpu REPS SAMPLER...
//! where SAMPLER is ddpm:100, ddim:8, edm:18 or ctm:1, and CONFIG_JSON holds {"teacher": DitConfig, "eps": ...,
//! "student": ...} (the networks each sampler runs).

use imitdiff::backend::gpu::AdapterChoice;
use imitdiff::diffusion::Sampler;
use imitdiff::model::action_head::ActionHead;
use imitdiff::model::dit::DitConfig;
use imitdiff::model::weights::WeightFile;
use imitdiff::{CpuExecutable, CpuPrecision, Executable, Gpu, GpuOptions, Rng, Tensor};
use std::collections::HashMap;
use std::time::Instant;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [weights, config, backend, reps, samplers @ ..] = args.as_slice() else {
        return Err("usage: action_head_bench WEIGHTS CONFIG_JSON cpu|gpu REPS SAMPLER...".into());
    };
    let file = WeightFile::open(weights)?;
    let nets: HashMap<String, DitConfig> = serde_json::from_str(&std::fs::read_to_string(config)?)?;
    let reps: usize = reps.parse()?;
    let gpu = if backend == "gpu" { Some(Gpu::new(AdapterChoice::Auto)?) } else { None };
    for spec in samplers {
        let (kind, steps) = spec.split_once(':').ok_or("sampler must be kind:steps")?;
        let steps: usize = steps.parse()?;
        let (sampler, net) = match kind {
            "ddpm" => (Sampler::ddpm(steps), "eps"),
            "ddim" => (Sampler::ddim(steps), "eps"),
            "edm" => (Sampler::edm_heun(steps), "teacher"),
            "ctm" => (Sampler::ctm(steps, 0.0), "student"),
            _ => return Err(format!("unknown sampler {kind}").into()),
        };
        let cfg = &nets[net];
        let t0 = Instant::now();
        let graph = ActionHead::build(cfg, &sampler, 1, &file, &format!("{net}."))?;
        let mut exe: Box<dyn Executable> = match &gpu {
            Some(g) => Box::new(g.load(graph, GpuOptions::default())?),
            // At IMITDIFF_CPU_PRECISION's GEMM precision, if set.
            None => Box::new(CpuExecutable::with_precision(graph, CpuPrecision::forced()?.unwrap_or_default())?),
        };
        let load_ms = t0.elapsed().as_secs_f64() * 1e3;
        let mut rng = Rng::new(0);
        let n = cfg.cameras * cfg.tokens_per_camera;
        let inputs = vec![
            Tensor::randn([1, n, cfg.feature_dim], 1.0, &mut rng),
            Tensor::randn([1, cfg.proprio_dim], 1.0, &mut rng),
            ActionHead::noise(cfg, &sampler, 1, &mut rng),
        ];
        exe.run(&inputs)?; // warm-up (first dispatches compile on some drivers)
        let mut times = Vec::new();
        for _ in 0..reps {
            let t = Instant::now();
            exe.run(&inputs)?;
            times.push(t.elapsed().as_secs_f64() * 1e3);
        }
        times.sort_by(f64::total_cmp);
        println!(
            "{{\"sampler\": \"{}\", \"steps\": {steps}, \"nfe\": {}, \"backend\": \"{}\", \"median_ms\": {:.3}, \"load_ms\": {load_ms:.1}}}",
            sampler.name(),
            sampler.nfe(),
            exe.backend_name(),
            times[times.len() / 2]
        );
    }
    Ok(())
}
