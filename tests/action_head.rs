//! The action head against PyTorch: tests/fixtures/action_head.safetensors
//! (tools/fixtures/gen_action_head_fixtures.py) holds three random-initialised networks in the PyTorch reference's
//! key layout (tools/reference/action_head_ref.py), one evaluation of each, and the final actions of every sampler
//! with injected noise, computed with k-diffusion (EDM), diffusers (DDPM, DDIM) and the sony/ctm-style reference
//! (CTM). Final actions must match within relative L2 1e-4
//! on the CPU and 1e-3 on the GPU; schedules must match k-diffusion's and diffusers'.

mod common;

use imitdiff::diffusion::{schedules, EdmSolver, Sampler};
use imitdiff::model::action_head::ActionHead;
use imitdiff::model::dit::{DitConfig, MemoryForm};
use imitdiff::model::weights::WeightFile;
use imitdiff::tensor::{nmse, Tensor};
use imitdiff::{CpuExecutable, Error, Executable, GpuOptions, Graph};
use std::collections::HashMap;

const FIXTURE: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/action_head.safetensors");

struct Fixture {
    file: WeightFile,
    nets: HashMap<String, DitConfig>,
}

fn fixture() -> Fixture {
    let bytes = std::fs::read(FIXTURE).expect("run tools/fixtures/gen_action_head_fixtures.py");
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let nets = meta.metadata().as_ref().unwrap()["networks"].clone();
    // The Python reference's config JSON is the runtime's config format.
    let nets: HashMap<String, DitConfig> = serde_json::from_str(&nets).unwrap();
    Fixture { file: WeightFile::from_bytes(&bytes, FIXTURE).unwrap(), nets }
}

impl Fixture {
    fn get(&self, name: &str) -> Tensor {
        self.file.get(name).unwrap_or_else(|| panic!("fixture lacks {name}")).clone()
    }
}

fn rel_l2(got: &[f32], want: &[f32]) -> f64 {
    nmse(got, want).sqrt()
}

#[test]
fn schedules_match_k_diffusion_and_diffusers() {
    let fx = fixture();
    let kd = fx.get("schedule.karras_18");
    let ours = schedules::karras_sigmas(18, 0.002, 80.0, 7.0);
    assert_eq!(kd.data.len(), ours.len());
    for (a, b) in ours.iter().zip(&kd.data) {
        assert!((a - *b as f64).abs() <= 1e-5 * b.abs() as f64 + 1e-9, "karras {a} vs k-diffusion {b}");
    }
    let betas = schedules::squaredcos_cap_v2_betas(100);
    assert_eq!(betas, fx.get("schedule.betas").data, "betas differ from diffusers");
    let ac = schedules::alphas_cumprod(&betas);
    for (a, b) in ac.iter().zip(&fx.get("schedule.alphas_cumprod").data) {
        assert!((a - b).abs() <= 1e-6 * b.abs(), "alphas_cumprod {a} vs diffusers {b}");
    }
    let as_f32 = |v: Vec<usize>| v.into_iter().map(|t| t as f32).collect::<Vec<_>>();
    assert_eq!(as_f32(schedules::ddpm_timesteps(100, 100)), fx.get("schedule.ddpm_timesteps_100").data);
    assert_eq!(as_f32(schedules::ddim_timesteps(100, 8)), fx.get("schedule.ddim_timesteps_8").data);
    assert_eq!(as_f32(schedules::ddim_timesteps(100, 15)), fx.get("schedule.ddim_timesteps_15").data);
}

#[test]
fn one_network_evaluation_matches_the_pytorch_reference() {
    let fx = fixture();
    let inputs = [fx.get("inputs.f_sem"), fx.get("inputs.proprio"), fx.get("inputs.x")];
    let c = |s: f32| s.ln() / 4.0;
    for form in [MemoryForm::Projected, MemoryForm::Absorbed] {
        for (net, t, s) in [("edm", c(2.5), None), ("ctm", c(2.5), Some(c(0.3))), ("eps", 37.0, None)] {
            let g = ActionHead::build_single_eval(&fx.nets[net], 2, &fx.file, &format!("{net}."), t, s, form).unwrap();
            common::check_against_reference(
                &format!("eval {net}, memory {form:?}"),
                g,
                &inputs,
                &[&fx.get(&format!("eval.{net}"))],
                1e-4,
                1e-3,
            );
        }
    }
}

fn cases() -> Vec<(&'static str, &'static str, Sampler)> {
    let edm = |steps, solver, s_churn| match Sampler::edm_heun(steps) {
        Sampler::Edm { sigma_min, sigma_max, rho, sigma_data, s_tmin, s_tmax, s_noise, .. } => {
            Sampler::Edm { steps, sigma_min, sigma_max, rho, sigma_data, solver, s_churn, s_tmin, s_tmax, s_noise }
        }
        _ => unreachable!(),
    };
    vec![
        ("edm_heun_18", "edm", edm(18, EdmSolver::Heun, 0.0)),
        ("edm_euler_10", "edm", edm(10, EdmSolver::Euler, 0.0)),
        ("edm_heun_6_churn", "edm", edm(6, EdmSolver::Heun, 10.0)),
        ("ctm_1", "ctm", Sampler::ctm(1, 0.0)),
        ("ctm_3_gamma", "ctm", Sampler::ctm(3, 0.5)),
        ("ddpm_100", "eps", Sampler::ddpm(100)),
        ("ddpm_10", "eps", Sampler::ddpm(10)),
        ("ddim_8", "eps", Sampler::ddim(8)),
    ]
}

#[test]
fn every_sampler_trajectory_matches_its_reference() {
    let fx = fixture();
    for (case, net, sampler) in cases() {
        let noise = fx.get(&format!("{case}.noise"));
        assert_eq!(noise.shape.dims()[0], sampler.noise_slices(), "{case}: noise slices");
        // Few-step samplers in both memory forms (`build` picks one by cost; the other must agree too).
        let forms: &[MemoryForm] =
            if sampler.nfe() <= 3 { &[MemoryForm::Projected, MemoryForm::Absorbed] } else { &[MemoryForm::Projected] };
        for &form in forms {
            let g =
                ActionHead::build_with_memory(&fx.nets[net], &sampler, 2, &fx.file, &format!("{net}."), form).unwrap();
            let inputs = [fx.get("inputs.f_sem"), fx.get("inputs.proprio"), noise.clone()];
            let name = format!("{case}, memory {form:?}");
            common::check_against_reference(&name, g, &inputs, &[&fx.get(&format!("{case}.actions"))], 1e-4, 1e-3);
        }
    }
}

#[test]
fn memory_keys_and_values_are_computed_once_whatever_the_step_count() {
    let fx = fixture();
    let count = |g: &Graph| g.nodes.iter().filter(|n| n.name.starts_with("action_head.memory")).count();
    let cfg = &fx.nets["edm"];
    let few = (1..).find(|&n| MemoryForm::cheaper(cfg, n) == MemoryForm::Projected).unwrap();
    // The fewest Heun steps whose evaluations (2 steps - 1) take the projected form.
    let one = ActionHead::build(cfg, &Sampler::edm_heun(few.div_ceil(2) + 1), 2, &fx.file, "edm.").unwrap();
    let many = ActionHead::build(cfg, &Sampler::edm_heun(18), 2, &fx.file, "edm.").unwrap();
    assert_eq!(count(&one), count(&many));
    let depth = fx.nets["edm"].depth;
    let kv = many.nodes.iter().filter(|n| n.name.starts_with("action_head.memory.layers")).count();
    assert_eq!(kv, depth, "one packed key | value projection per layer");
    assert!(many.nodes.iter().any(|n| n.name.starts_with("action_head.eval34/")), "35 evaluations were unrolled");
    assert!(!many.nodes.iter().any(|n| n.name.starts_with("action_head.eval35/")));
    // The paper-sized head (2 x 196 F_sem tokens, width 512, 16 actions) attends in the tokens' own basis up to
    // three evaluations (one-step CTM), and projects them for more.
    let paper = DitConfig {
        width: 512,
        depth: 8,
        heads: 8,
        mlp_ratio: 4,
        chunk_len: 16,
        action_dim: 7,
        cameras: 2,
        tokens_per_camera: 196,
        feature_dim: 768,
        proprio_dim: 9,
        time_embed_dim: 256,
        time_input_scale: 1000.0,
        student: true,
    };
    assert_eq!(MemoryForm::cheaper(&paper, 1), MemoryForm::Absorbed);
    assert_eq!(MemoryForm::cheaper(&paper, 3), MemoryForm::Absorbed);
    assert_eq!(MemoryForm::cheaper(&paper, 4), MemoryForm::Projected);
    // The graph follows the choice: no projection at all in the absorbed form.
    let ctm = &fx.nets["ctm"];
    let single = ActionHead::build(ctm, &Sampler::ctm(1, 0.0), 2, &fx.file, "ctm.").unwrap();
    let projects = single.nodes.iter().any(|n| n.name.starts_with("action_head.memory.layers"));
    assert_eq!(projects, MemoryForm::cheaper(ctm, 1) == MemoryForm::Projected);
}

#[test]
fn bad_configs_and_samplers_are_refused_with_the_field_named() {
    let fx = fixture();
    let cfg = &fx.nets["edm"];
    let field = |r: imitdiff::Result<Graph>| match r {
        Err(Error::Config { field, msg }) => format!("{field}: {msg}"),
        Err(e) => panic!("expected a config error, got {e}"),
        Ok(_) => panic!("accepted"),
    };
    let zero = Sampler::Ddim { train_steps: 100, steps: 0, clip_sample: true };
    assert!(field(ActionHead::build(cfg, &zero, 2, &fx.file, "edm.")).starts_with("sampler.steps"));
    let mut inverted = Sampler::edm_heun(5);
    if let Sampler::Edm { sigma_min, .. } = &mut inverted {
        *sigma_min = 100.0;
    }
    assert!(field(ActionHead::build(cfg, &inverted, 2, &fx.file, "edm.")).contains("sigma_min"));
    assert!(field(ActionHead::build(cfg, &Sampler::ctm(1, 1.5), 2, &fx.file, "ctm.")).contains("gamma"));
    // CTM on a teacher network.
    assert!(field(ActionHead::build(cfg, &Sampler::ctm(1, 0.0), 2, &fx.file, "edm.")).contains("student"));
    // A memory layout that does not match the weights: every mismatched tensor is listed.
    let mut three_cams = cfg.clone();
    three_cams.cameras = 3;
    three_cams.feature_dim = 40;
    match ActionHead::build(&three_cams, &Sampler::edm_heun(2), 2, &fx.file, "edm.") {
        Err(Error::Weights { problems, .. }) => {
            let all = problems.join("\n");
            assert!(all.contains("edm.camera_emb") && all.contains("edm.cond_proj.weight"), "{all}");
        }
        other => panic!("{:?}", other.map(|_| ())),
    }
    // Missing weights: the wrong prefix finds nothing, and says what it expected.
    match ActionHead::build(cfg, &Sampler::edm_heun(2), 2, &fx.file, "nope.") {
        Err(Error::Weights { problems, .. }) => {
            assert!(problems.iter().any(|p| p.contains("missing `nope.head.weight`")))
        }
        other => panic!("{:?}", other.map(|_| ())),
    }
}

#[test]
fn the_same_seed_gives_the_same_actions_on_every_backend() {
    let fx = fixture();
    let cfg = &fx.nets["eps"];
    let sampler = Sampler::ddpm(10);
    let g = ActionHead::build(cfg, &sampler, 2, &fx.file, "eps.").unwrap();
    let draw = |seed| ActionHead::noise(cfg, &sampler, 2, &mut imitdiff::Rng::new(seed));
    let inputs = |seed| vec![fx.get("inputs.f_sem"), fx.get("inputs.proprio"), draw(seed)];
    let mut cpu = CpuExecutable::new(g.clone()).unwrap();
    let a = cpu.run(&inputs(7)).unwrap();
    assert_eq!(a, cpu.run(&inputs(7)).unwrap(), "same seed, same CPU actions");
    assert!(rel_l2(&a[0].data, &cpu.run(&inputs(8)).unwrap()[0].data) > 1e-2, "another seed, other actions");
    if let Some(gpu) = common::gpu() {
        let b = gpu.load(g, GpuOptions::default()).unwrap().run(&inputs(7)).unwrap();
        assert!(rel_l2(&b[0].data, &a[0].data) < 1e-4, "same seed on the GPU");
    }
}
