//! `imitdiff bench`: the policy's stages and the paper's samplers (DDPM 100, DDIM 8, EDM Heun 18, CTM 1) on each
//! backend, as a table or (`--json`) one JSON object. Each figure is the median of `--iters` act() calls after
//! `--warmup` more, taken in up to 3 rounds that alternate between the backends (and CPU tiers), so that ratios
//! between them are measured side by side; progress goes to stderr. For a policy with a segmenter the stages are
//! timed a second time from the first step's boxes, then tracking, as a robot runs a step from frames.

use crate::cli::args::{policy_dir, Backends, BenchArgs};
use crate::cli::demo::ms;
use crate::cli::observation;
use imitdiff::backend::gpu::{AdapterChoice, Precision};
use imitdiff::diffusion::Sampler;
use imitdiff::image::{GrayImage, RgbImage};
use imitdiff::segment::track::bounding_box;
use imitdiff::segment::Prompt;
use imitdiff::{
    BackendChoice, CameraObservation, CpuPrecision, Gpu, Masks, Observation, Policy, PolicyConfig, Result, Rng,
};
use serde_json::json;
use std::path::Path;
use std::time::Duration;

pub fn run(args: BenchArgs) -> Result<()> {
    let dir = policy_dir(args.policy.as_deref())?;
    let obs_path = args.obs;
    let (iters, warmup, as_json) = (args.iters as usize, args.warmup as usize, args.json);
    let backends: Vec<BackendChoice> = match args.backend {
        Backends::All => {
            let mut all = vec![BackendChoice::Cpu];
            match Gpu::new(AdapterChoice::Auto) {
                Ok(_) => all.push(BackendChoice::Gpu(AdapterChoice::Auto)),
                Err(e) => eprintln!("no GPU backend: {e}"),
            }
            all
        }
        Backends::These(list) => list,
    };

    if args.profile || args.kernels {
        let obs_for = |policy: &Policy| observation_for(policy, &dir, obs_path.as_deref());
        return crate::cli::profile::run(&dir, &obs_for, backends, args.kernels, as_json);
    }
    // The CPU backend once per tier and GEMM precision asked for (each loaded after its tier is forced, as its
    // weights are arranged for the tier), a GPU once per precision asked for (both fixed when the graphs load),
    // anything else once.
    let cpu_tiers: Vec<Option<imitdiff::CpuTier>> = match &args.cpu_tiers {
        Some(tiers) => tiers.0.iter().copied().map(Some).collect(),
        None => vec![None],
    };
    let cpu_precisions: Vec<Option<CpuPrecision>> = match &args.cpu_precisions {
        Some(precisions) => precisions.0.iter().copied().map(Some).collect(),
        None => vec![None],
    };
    let runs: Vec<(BackendChoice, Option<imitdiff::CpuTier>, Option<Precision>, Option<CpuPrecision>)> = backends
        .into_iter()
        .flat_map(|b| match (&b, &args.gpu_precisions) {
            (BackendChoice::Cpu, _) => cpu_tiers
                .iter()
                .flat_map(|&t| cpu_precisions.iter().map(move |&p| (BackendChoice::Cpu, t, None, p)))
                .collect(),
            (BackendChoice::Gpu(_) | BackendChoice::Auto, Some(precisions)) => {
                precisions.0.iter().map(|&p| (b.clone(), None, Some(p), None)).collect()
            }
            _ => vec![(b, None, None, None)],
        })
        .collect();
    let mut subjects = Vec::new();
    for (backend, tier, precision, cpu_precision) in runs {
        if let Some(tier) = tier {
            tier.force()?;
        }
        if let Some(precision) = precision {
            precision.force();
        }
        if let Some(precision) = cpu_precision {
            precision.force();
        }
        eprintln!("loading {} on {backend:?} ...", dir.display());
        let policy = Policy::load(&dir, backend)?;
        let obs = observation_for(&policy, &dir, obs_path.as_deref())?;
        subjects.push(Subject { name: policy.backend_name(), policy, obs, tier });
    }
    let (mut stages, mut samplers, mut steps_moved) = (Vec::new(), Vec::new(), Vec::new());
    let configured = subjects.first().map(|s| s.policy.sampler().name()).unwrap_or_default();
    eprintln!("  stages, sampler {configured} ...");
    let all: Vec<usize> = (0..subjects.len()).collect();
    let runs = measure(&mut subjects, &all, warmup, iters)?;
    for (subject, runs) in subjects.iter().zip(&runs) {
        stages.extend(stage_rows(&subject.name, runs));
        steps_moved.push(moved(subject));
    }
    // With a segmenter, the step a robot runs: frames in, each object's box at the first step, tracking after.
    let (mut from_boxes, mut from_boxes_moved) = (Vec::new(), Vec::new());
    if let Some((first, later)) =
        subjects.first().filter(|s| s.policy.has_segmenter()).and_then(|s| boxes_then_tracking(&s.obs))
    {
        eprintln!("  stages from first-step boxes, then tracking ...");
        let mut given = Vec::with_capacity(subjects.len());
        for s in subjects.iter_mut() {
            s.focus()?;
            s.policy.reset();
            s.policy.act(&first)?;
            given.push(std::mem::replace(&mut s.obs, later.clone()));
        }
        let runs = measure(&mut subjects, &all, warmup, iters)?;
        for ((s, runs), obs) in subjects.iter_mut().zip(&runs).zip(given) {
            from_boxes.extend(stage_rows(&s.name, runs));
            from_boxes_moved.push(moved(s));
            s.obs = obs;
            s.policy.reset();
        }
    }
    for sampler in [Sampler::ddpm(100), Sampler::ddim(8), Sampler::edm_heun(18), Sampler::ctm(1, 0.0)] {
        let label = format!("{} ({} steps)", sampler.name(), steps(&sampler));
        let mut ready = Vec::new();
        for (i, subject) in subjects.iter_mut().enumerate() {
            subject.focus()?;
            match subject.policy.set_sampler(sampler.clone()) {
                Ok(()) => ready.push(i),
                Err(e) => eprintln!("  [{}] {label}: skipped ({e})", subject.name),
            }
        }
        eprintln!("  {label} ...");
        let runs = measure(&mut subjects, &ready, warmup, iters)?;
        for (&i, runs) in ready.iter().zip(&runs) {
            samplers.push(json!({
                "name": sampler.name(), "backend": subjects[i].name, "steps": steps(&sampler), "nfe": sampler.nfe(),
                "median_ms": median_ms(runs.iter().map(|t| t.action_head)),
            }));
        }
    }
    let mut report = json!({
        "policy": dir.display().to_string(), "iters": iters, "stages": stages, "samplers": samplers,
        "control_step": steps_moved,
    });
    if !from_boxes.is_empty() {
        report["stages_from_boxes"] = json!(from_boxes);
        report["control_step_from_boxes"] = json!(from_boxes_moved);
    }
    if as_json {
        println!("{}", serde_json::to_string_pretty(&report).expect("a JSON value serialises"));
    } else {
        print_stages(&stages);
        if !from_boxes.is_empty() {
            println!("\nfrom the first step's boxes (each object mask's bounding box), then tracking:");
            print_stages(&from_boxes);
        }
        println!(
            "\n{:<52} {:>11} {:>10} {:>12} {:>12}",
            "one control step", "submissions", "dispatches", "uploaded", "read back"
        );
        let tracking = from_boxes_moved.iter().map(|s| {
            let mut s = s.clone();
            s["backend"] = json!(format!("{}, tracking", s["backend"].as_str().unwrap_or("")));
            s
        });
        for s in steps_moved.iter().cloned().chain(tracking) {
            println!(
                "{:<52} {:>11} {:>10} {:>10} B {:>10} B",
                s["backend"].as_str().unwrap_or(""),
                s["submissions"].as_u64().unwrap_or(0),
                s["dispatches"].as_u64().unwrap_or(0),
                s["uploaded_bytes"].as_u64().unwrap_or(0),
                s["read_back_bytes"].as_u64().unwrap_or(0)
            );
        }
        println!("\n{:<14} {:<44} {:>6} {:>12}", "sampler", "backend", "NFE", "head ms");
        for s in &samplers {
            println!(
                "{:<14} {:<44} {:>6} {:>12.3}",
                format!("{} {}", s["name"].as_str().unwrap_or(""), s["steps"]),
                s["backend"].as_str().unwrap_or(""),
                s["nfe"].as_u64().unwrap_or(0),
                s["median_ms"].as_f64().unwrap_or(f64::NAN)
            );
        }
    }
    Ok(())
}

/// What the subject's last control step moved: submissions, dispatches, bytes up and back.
fn moved(subject: &Subject) -> serde_json::Value {
    let s = subject.policy.step_stats();
    json!({
        "backend": subject.name, "submissions": s.submissions, "dispatches": s.dispatches,
        "uploaded_bytes": s.uploaded_bytes, "read_back_bytes": s.read_back_bytes,
    })
}

/// The observation a benchmark runs on: `--obs`, else the policy's sample, else a synthetic one of its shapes.
pub fn observation_for(policy: &Policy, dir: &Path, obs_path: Option<&Path>) -> Result<Observation> {
    Ok(match obs_path {
        Some(p) => observation::read_json(p, policy.config())?.observation,
        None if dir.join("sample/observation.json").exists() => {
            observation::read_json(&dir.join("sample/observation.json"), policy.config())?.observation
        }
        None => synthetic(policy.config()),
    })
}

fn steps(s: &Sampler) -> usize {
    match *s {
        Sampler::Edm { steps, .. }
        | Sampler::Ctm { steps, .. }
        | Sampler::Ddpm { steps, .. }
        | Sampler::Ddim { steps, .. } => steps,
    }
}

/// A policy under measurement, with the CPU tier it runs on (the tier is the process's, so it is forced again
/// before each of its turns).
struct Subject {
    policy: Policy,
    name: String,
    obs: Observation,
    tier: Option<imitdiff::CpuTier>,
}

impl Subject {
    fn focus(&self) -> Result<()> {
        self.tier.map_or(Ok(()), |t| t.force())
    }
}

/// Stage timings of `iters` control steps for each of `which`, after `warmup` untimed ones: in up to 3 rounds that
/// take the subjects in turn, so that the machine's drift (and a first run's slower start) falls on all of them.
fn measure(
    subjects: &mut [Subject],
    which: &[usize],
    warmup: usize,
    iters: usize,
) -> Result<Vec<Vec<imitdiff::policy::StageTimings>>> {
    for &i in which {
        subjects[i].focus()?;
        for _ in 0..warmup {
            subjects[i].policy.act(&subjects[i].obs)?;
        }
    }
    let rounds = iters.min(3);
    let mut out = vec![Vec::with_capacity(iters); which.len()];
    for round in 0..rounds {
        // Round r takes its share of the iterations, the first rounds the remainder.
        let take = iters / rounds + usize::from(round < iters % rounds);
        for (&i, times) in which.iter().zip(&mut out) {
            let s = &mut subjects[i];
            s.focus()?;
            for _ in 0..take {
                s.policy.act(&s.obs)?;
                times.push(s.policy.timings());
            }
        }
    }
    Ok(out)
}

/// The stage rows of one subject's runs.
fn stage_rows(backend: &str, runs: &[imitdiff::policy::StageTimings]) -> Vec<serde_json::Value> {
    let stages: [(&str, fn(&imitdiff::policy::StageTimings) -> Duration); 5] = [
        ("segment", |t| t.segment),
        ("preprocess", |t| t.preprocess),
        ("perception", |t| t.perception),
        ("action_head", |t| t.action_head),
        ("total", |t| t.total()),
    ];
    stages
        .into_iter()
        .map(|(stage, pick)| json!({"name": stage, "backend": backend, "median_ms": median_ms(runs.iter().map(pick))}))
        .collect()
}

fn print_stages(rows: &[serde_json::Value]) {
    println!("{:<14} {:<44} {:>12}", "stage", "backend", "median ms");
    for s in rows {
        println!(
            "{:<14} {:<44} {:>12.3}",
            s["name"].as_str().unwrap_or(""),
            s["backend"].as_str().unwrap_or(""),
            s["median_ms"].as_f64().unwrap_or(f64::NAN)
        );
    }
}

/// The observation as an episode from frames starts it, and its later steps: each camera's object masks become
/// their bounding boxes as first-step prompts, then tracking. None where no camera has all its objects in view.
pub(super) fn boxes_then_tracking(obs: &Observation) -> Option<(Observation, Observation)> {
    let (mut first, mut later) = (obs.clone(), obs.clone());
    let mut any = false;
    for (cam, (a, b)) in obs.cameras.iter().zip(first.cameras.iter_mut().zip(&mut later.cameras)) {
        let Masks::Objects(masks) = &cam.masks else { continue };
        // A camera where some object is out of view keeps its masks: its prompts would miss that object.
        let boxes: Option<Vec<Prompt>> = masks.iter().map(|m| bounding_box(m).map(Prompt::Box)).collect();
        if let Some(boxes) = boxes.filter(|b| !b.is_empty()) {
            (a.masks, b.masks, any) = (Masks::Prompts(boxes), Masks::Track, true);
        }
    }
    any.then_some((first, later))
}

fn median_ms(times: impl Iterator<Item = Duration>) -> f64 {
    let mut v: Vec<f64> = times.map(ms).collect();
    v.sort_by(f64::total_cmp);
    if v.is_empty() {
        return f64::NAN;
    }
    (v[(v.len() - 1) / 2] + v[v.len() / 2]) / 2.0
}

/// Random frames at the high resolution with one square object mask per camera, for policies without a sample.
fn synthetic(cfg: &PolicyConfig) -> Observation {
    let side = cfg.perception.hr_image_size as u32;
    let mut rng = Rng::new(7);
    let cameras = cfg
        .cameras
        .iter()
        .map(|_| {
            let frame = RgbImage::from_fn(side, side, |_, _| {
                imitdiff::image::Rgb([0; 3].map(|_: u8| (rng.uniform() * 255.0) as u8))
            });
            let mask = GrayImage::from_fn(side, side, |x, y| {
                imitdiff::image::Luma([if x > side / 3 && x < side / 2 && y > side / 3 && y < side / 2 {
                    255
                } else {
                    0
                }])
            });
            CameraObservation { frame, masks: Masks::Objects(vec![mask]) }
        })
        .collect();
    let state =
        cfg.normalization.state.min.iter().zip(&cfg.normalization.state.max).map(|(a, b)| (a + b) / 2.0).collect();
    Observation { cameras, state }
}
