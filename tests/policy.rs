//! The policy end to end: tests/fixtures/tiny_policy against tools/reference/make_policy.py's PyTorch run of the same
//! directory (preprocessing, perception, observation stacking, CTM and EDM sampling, unnormalisation), on the CPU
//! and the GPU; bad observations, configs and weight files; seeds; device loss.

mod common;

use imitdiff::diffusion::Sampler;
use imitdiff::image::{GrayImage, RgbImage};
use imitdiff::model::weights::WeightFile;
use imitdiff::policy::preprocess::{
    compose_mask, declare_clip_images, declare_mask_image, push_clip_tensor, CLIP_MEAN, CLIP_STD,
};
use imitdiff::policy::MaskStyle;
use imitdiff::tensor::nmse;
use imitdiff::{BackendChoice, CameraObservation, Error, Executable, Masks, Observation, Policy, Tensor};
use std::path::{Path, PathBuf};

fn tiny_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tiny_policy")
}

fn fixture() -> WeightFile {
    WeightFile::open(Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/policy_e2e.safetensors")).unwrap()
}

fn get(f: &WeightFile, key: &str) -> Tensor {
    f.get(key).unwrap_or_else(|| panic!("fixture lacks `{key}`"))
}

fn observation(f: &WeightFile, o: usize) -> Observation {
    let cameras = ["left", "right"]
        .iter()
        .map(|cam| {
            let frame = get(f, &format!("obs{o}.{cam}.frame"));
            let (h, w) = (frame.shape.dims()[0] as u32, frame.shape.dims()[1] as u32);
            let frame = RgbImage::from_raw(w, h, frame.data.iter().map(|&v| v as u8).collect()).unwrap();
            let masks = (0..2)
                .map(|k| {
                    let m = get(f, &format!("obs{o}.{cam}.mask{k}"));
                    GrayImage::from_raw(w, h, m.data.iter().map(|&v| (v * 255.0) as u8).collect()).unwrap()
                })
                .collect();
            CameraObservation { frame, masks: Masks::Objects(masks) }
        })
        .collect();
    Observation { cameras, state: get(f, &format!("obs{o}.state")).data.clone() }
}

fn rel_l2(got: &[f32], want: &[f32]) -> f64 {
    assert_eq!(got.len(), want.len());
    nmse(got, want).sqrt()
}

fn backends() -> Vec<(BackendChoice, f64)> {
    let mut all = vec![(BackendChoice::Cpu, 1e-4)];
    if common::gpu().is_some() {
        all.push((BackendChoice::Gpu(Default::default()), 1e-3));
    }
    all
}

#[test]
fn preprocessing_matches_torch_antialiased_resize_and_mask_composition() {
    let f = fixture();
    let policy = Policy::load(tiny_dir(), BackendChoice::Cpu).unwrap();
    let (lr, masks, hr) = policy.preprocess(&observation(&f, 1)).unwrap();
    for (name, got) in [("lr_frames", &lr), ("masks", &masks), ("hr_frames", &hr)] {
        let want = get(&f, &format!("expected.{name}.obs1"));
        assert_eq!(&got.shape, &want.shape, "{name}");
        let e = rel_l2(&got.data, &want.data);
        assert!(e < 1e-5, "{name}: relative L2 {e:.2e} against torch");
    }
    let dir = edited_policy("masked-frame", |c| c["mask_style"] = serde_json::json!("masked_frame"));
    let (_, masks, _) = Policy::load(&dir, BackendChoice::Cpu).unwrap().preprocess(&observation(&f, 1)).unwrap();
    let e = rel_l2(&masks.data, &get(&f, "expected.masks_masked_frame.obs1").data);
    assert!(e < 1e-5, "masked_frame masks: relative L2 {e:.2e} against torch");

    // mask_style "none" (a policy trained without masks): whatever the masks, the mask image is black.
    let dir = edited_policy("no-masks", |c| c["mask_style"] = serde_json::json!("none"));
    let (_, masks, _) = Policy::load(&dir, BackendChoice::Cpu).unwrap().preprocess(&observation(&f, 1)).unwrap();
    let black: Vec<f32> = (0..3).flat_map(|c| vec![-CLIP_MEAN[c] / CLIP_STD[c]; 32 * 32]).collect();
    assert_eq!(masks.data, [black.clone(), black].concat());
}

/// A camera's frame [3, h, w] (0..1) and masks [objects, 1, h, w] (0 / 1) as a segmenter stage takes them.
fn frame_and_masks(frame: &RgbImage, masks: &[GrayImage]) -> [Tensor; 2] {
    let (w, h) = (frame.width() as usize, frame.height() as usize);
    let on = masks.iter().flat_map(|m| m.as_raw().iter().map(|&v| (v > 0) as u8 as f32)).collect();
    [imitdiff::segment::frame_tensor(frame), Tensor::new([masks.len(), 1, h, w], on).unwrap()]
}

/// The mask image of `style` composed in a graph ([`declare_mask_image`], as a segmenter stage composes it) on
/// the CPU backend and, where there is one, on the GPU adapter.
fn mask_image_in_graph(style: MaskStyle, inputs: &[Tensor; 2], side: usize) -> Vec<(String, Vec<f32>)> {
    let mut g = imitdiff::Graph::new();
    let frame = g.input("frame", inputs[0].shape.clone()).unwrap();
    let masks = g.input("masks", inputs[1].shape.clone()).unwrap();
    let image = declare_mask_image(&mut g, style, frame, masks, side).unwrap().expect("a style with masks");
    g.output(image);
    let mut out = vec![("cpu".to_string(), imitdiff::CpuExecutable::new(g.clone()).unwrap().run(inputs).unwrap())];
    if let Some(gpu) = common::gpu() {
        let options = imitdiff::GpuOptions { poison: true, ..Default::default() };
        out.push(("gpu".to_string(), gpu.load(g, options).unwrap().run(inputs).unwrap()));
    }
    out.into_iter().map(|(name, mut t)| (name, t.remove(0).data)).collect()
}

#[test]
fn mask_images_composed_in_a_graph_match_the_host_and_torch() {
    let f = fixture();
    let obs = observation(&f, 1);
    for (style, key) in
        [(MaskStyle::ColorCoded, "expected.masks.obs1"), (MaskStyle::MaskedFrame, "expected.masks_masked_frame.obs1")]
    {
        let want = get(&f, key);
        let side = want.shape.dims()[2];
        let per_camera = 3 * side * side;
        for (i, cam) in obs.cameras.iter().enumerate() {
            let Masks::Objects(masks) = &cam.masks else { unreachable!() };
            let mut host = Vec::new();
            let composed = compose_mask("cam", &cam.frame, &cam.masks, style).unwrap();
            push_clip_tensor(&composed, side, &mut host);
            let want = &want.data[i * per_camera..][..per_camera];
            for (backend, got) in mask_image_in_graph(style, &frame_and_masks(&cam.frame, masks), side) {
                let (to_torch, to_host) = (rel_l2(&got, want), rel_l2(&got, &host));
                println!("{style:?} camera {i} {backend}: rel L2 {to_torch:.1e} to torch, {to_host:.1e} to the host");
                assert!(to_torch < 1e-5 && to_host < 1e-6, "{style:?} camera {i} on {backend}");
            }
        }
    }
    // Up and down, from a frame that is not square, with overlapping masks in both styles.
    let mut rng = imitdiff::tensor::Rng::new(7);
    let noise = Tensor::randn([23 * 37 * 3], 1.0, &mut rng);
    let frame = RgbImage::from_raw(37, 23, noise.data.iter().map(|v| (v.abs() * 90.0).min(255.0) as u8).collect());
    let frame = frame.unwrap();
    let masks: Vec<GrayImage> = (0..3)
        .map(|k| {
            GrayImage::from_fn(37, 23, |x, y| {
                imitdiff::image::Luma([if (x + 2 * y + 5 * k) % 7 < 3 { 255 } else { 0 }])
            })
        })
        .collect();
    let given = Masks::Objects(masks.clone());
    for style in [MaskStyle::ColorCoded, MaskStyle::MaskedFrame] {
        for side in [48, 16] {
            let mut host = Vec::new();
            push_clip_tensor(&compose_mask("cam", &frame, &given, style).unwrap(), side, &mut host);
            for (backend, got) in mask_image_in_graph(style, &frame_and_masks(&frame, &masks), side) {
                let e = rel_l2(&got, &host);
                assert!(e < 1e-6, "{style:?} to {side} on {backend}: rel L2 {e:.2e} to the host");
            }
        }
    }
}

/// Frames resized and CLIP-normalised in a graph ([`declare_clip_images`], as the input stage makes perception's
/// frames) on the CPU backend and, where there is one, on the GPU adapter (outputs poisoned first).
fn clip_images_in_graph(frames: &[RgbImage], side: usize) -> Vec<(String, Vec<f32>)> {
    let mut g = imitdiff::Graph::new();
    let inputs: Vec<Tensor> = frames.iter().map(imitdiff::segment::frame_tensor).collect();
    let ids: Vec<_> =
        inputs.iter().enumerate().map(|(i, t)| g.input(&format!("f{i}"), t.shape.clone()).unwrap()).collect();
    let [images] = declare_clip_images(&mut g, &ids, [side]).unwrap();
    g.output(images);
    let mut out = vec![("cpu".to_string(), imitdiff::CpuExecutable::new(g.clone()).unwrap().run(&inputs).unwrap())];
    if let Some(gpu) = common::gpu() {
        let options = imitdiff::GpuOptions { poison: true, ..Default::default() };
        out.push(("gpu".to_string(), gpu.load(g, options).unwrap().run(&inputs).unwrap()));
    }
    out.into_iter().map(|(name, mut t)| (name, t.remove(0).data)).collect()
}

#[test]
fn frames_resized_in_a_graph_match_the_host_and_torch_on_both_backends() {
    let f = fixture();
    let frames: Vec<RgbImage> = observation(&f, 1).cameras.into_iter().map(|c| c.frame).collect();
    for key in ["expected.lr_frames.obs1", "expected.hr_frames.obs1"] {
        let want = get(&f, key);
        let side = want.shape.dims()[2];
        let mut host = Vec::new();
        frames.iter().for_each(|frame| push_clip_tensor(frame, side, &mut host));
        for (backend, got) in clip_images_in_graph(&frames, side) {
            let (to_torch, to_host) = (rel_l2(&got, &want.data), rel_l2(&got, &host));
            println!("{key} {backend}: rel L2 {to_torch:.1e} to torch, {to_host:.1e} to the host");
            assert!(to_torch < 1e-5 && to_host < 1e-6, "{key} on {backend}");
        }
    }
    // Cameras of different sizes (not square, and one already at a side: only normalised), down and up.
    let mut rng = imitdiff::tensor::Rng::new(11);
    let frame = |w: u32, h: u32, rng: &mut imitdiff::tensor::Rng| {
        let noise = Tensor::randn([(w * h * 3) as usize], 1.0, rng);
        RgbImage::from_raw(w, h, noise.data.iter().map(|v| (v.abs() * 90.0).min(255.0) as u8).collect()).unwrap()
    };
    let frames = [frame(37, 23, &mut rng), frame(37, 23, &mut rng), frame(48, 48, &mut rng), frame(5, 61, &mut rng)];
    for side in [48, 16, 97] {
        let mut host = Vec::new();
        frames.iter().for_each(|frame| push_clip_tensor(frame, side, &mut host));
        for (backend, got) in clip_images_in_graph(&frames, side) {
            assert_eq!(got.len(), host.len());
            assert!(got.iter().all(|v| v.is_finite()), "{side} on {backend}");
            let e = rel_l2(&got, &host);
            assert!(e < 1e-6, "to {side} on {backend}: rel L2 {e:.2e} to the host");
        }
    }
}

#[test]
fn actions_match_pytorch_for_ctm_and_edm_with_stacked_observations() {
    for (backend, limit) in backends() {
        actions_match_pytorch(&mut Policy::load(tiny_dir(), backend).unwrap(), limit);
    }
}

/// CTM after one and two observations, then EDM Heun 4 through the teacher, against the fixture's PyTorch run.
fn actions_match_pytorch(policy: &mut Policy, limit: f64) {
    let f = fixture();
    let (obs0, obs1) = (observation(&f, 0), observation(&f, 1));
    let name = policy.backend_name();
    let noise = &get(&f, "noise.ctm");
    let a0 = policy.act_with_noise(&obs0, noise).unwrap();
    let a1 = policy.act_with_noise(&obs1, noise).unwrap();
    for (act, got) in [("act0", &a0), ("act1", &a1)] {
        let e = rel_l2(&got.actions, &get(&f, &format!("expected.ctm.{act}")).data);
        println!("{name} ctm {act}: rel L2 {e:.2e}");
        assert!(e <= limit, "{name} ctm {act}: relative L2 {e:.3e} > {limit:.0e}");
    }
    assert_eq!((a1.chunk_len, a1.action_dim, a1.execute.clone()), (8, 3, 1..5));

    policy.set_sampler(Sampler::edm_heun(4)).unwrap();
    policy.reset();
    let noise = &get(&f, "noise.edm");
    policy.act_with_noise(&obs0, noise).unwrap();
    let got = policy.act_with_noise(&obs1, noise).unwrap();
    let e = rel_l2(&got.actions, &get(&f, "expected.edm.act1").data);
    println!("{name} edm act1: rel L2 {e:.2e}");
    assert!(e <= limit, "{name} edm act1: relative L2 {e:.3e} > {limit:.0e}");
}

/// Values a control step given masks uploads: each camera's frame at its own size and its mask image (composed on
/// the host) at the low resolution, the stacked state, the noise. The frames are resized on the device.
fn uploaded_values(c: &imitdiff::PolicyConfig, obs: &Observation) -> u64 {
    let lr = c.perception.vit.image_size;
    let pixels: u32 = obs.cameras.iter().map(|cam| cam.frame.width() * cam.frame.height()).sum();
    let h = &c.action_head;
    (3 * pixels as usize + obs.cameras.len() * 3 * lr * lr + h.proprio_dim + h.chunk_len * h.action_dim) as u64
}

#[test]
fn a_failed_step_changes_nothing() {
    let f = fixture();
    let noise = &get(&f, "noise.ctm");
    let mut bad = observation(&f, 1);
    bad.state[2] = f32::NAN;
    // Infinite noise passes the input checks and makes the chunk non-finite: on a GPU the step fails after its
    // F_sem was written into the ring.
    let mut inf_noise = noise.clone();
    inf_noise.data[0] = f32::INFINITY;
    for (backend, limit) in backends() {
        let mut policy = Policy::load(tiny_dir(), backend).unwrap();
        policy.act_with_noise(&observation(&f, 0), noise).unwrap();
        assert!(matches!(policy.act_with_noise(&bad, noise), Err(Error::Input { .. })));
        let failed = policy.act_with_noise(&observation(&f, 1), &inf_noise);
        assert!(matches!(failed, Err(Error::NonFinite { .. })), "{failed:?}");
        // The history still holds only obs0, so the next step is the fixture's second one.
        let got = policy.act_with_noise(&observation(&f, 1), noise).unwrap();
        let e = rel_l2(&got.actions, &get(&f, "expected.ctm.act1").data);
        assert!(e < limit, "{}: rel L2 {e:.2e}", policy.backend_name());
    }
    // Nor does a failure shift the seeded noise of the steps after it.
    let run = |fail: bool| {
        let mut policy = Policy::load(tiny_dir(), BackendChoice::Cpu).unwrap();
        policy.set_seed(5);
        if fail {
            policy.act(&bad).unwrap_err();
        }
        policy.act(&observation(&f, 0)).unwrap()
    };
    assert_eq!(run(true), run(false));
}

#[test]
fn a_gpu_control_step_is_one_submission_that_reads_back_only_the_chunk() {
    if common::gpu().is_none() {
        return;
    }
    let f = fixture();
    let mut policy = Policy::load(tiny_dir(), BackendChoice::Gpu(Default::default())).unwrap();
    let obs = observation(&f, 0);
    let chunk = policy.act(&obs).unwrap();
    let s = policy.step_stats();
    assert_eq!(s.submissions, 1);
    assert!(s.dispatches > 50, "{s:?}");
    // Up: the frames, mask images, state and noise as f32; down: the chunk and at most the six timestamps of its
    // three passes (the input stage's, perception's and the action head's).
    assert_eq!(s.uploaded_bytes, 4 * uploaded_values(policy.config(), &obs));
    let down = 4 * chunk.actions.len() as u64;
    assert!(s.read_back_bytes == down || s.read_back_bytes == down + 48, "{s:?}");
    let cpu = Policy::load(tiny_dir(), BackendChoice::Cpu).unwrap();
    assert_eq!(cpu.step_stats().submissions, 0);
}

/// Relative L2 bound of the f16 storage tier's actions against PyTorch's f32 run: every weight and activation
/// rounded to 11 significant bits (2^-11 relative), arithmetic in f32; on lavapipe CTM gives 5e-4 to 6e-4 and EDM
/// Heun 4 3.4e-3.
const F16_ACTIONS: f64 = 1e-2;

#[test]
fn f16_storage_from_the_config_matches_pytorch_within_its_limit_and_halves_the_upload() {
    let Some(gpu) = common::gpu() else { return };
    if !gpu.supports(imitdiff::backend::gpu::Precision::F16) {
        println!("{} lacks SHADER_F16: the f16 tier is not run", gpu.describe());
        return;
    }
    let dir = edited_policy("f16", |c| c["gpu_precision"] = serde_json::json!("f16"));
    let mut policy = Policy::load(&dir, BackendChoice::Gpu(Default::default())).unwrap();
    assert!(policy.backend_name().contains("f16"), "{}", policy.backend_name());
    actions_match_pytorch(&mut policy, F16_ACTIONS);
    // The sampler switch kept the precision, and a step uploads f16.
    assert!(policy.backend_name().contains("f16"), "{}", policy.backend_name());
    let obs = observation(&fixture(), 0);
    assert_eq!(policy.step_stats().uploaded_bytes, 2 * uploaded_values(policy.config(), &obs));
}

/// Relative L2 bound of the CPU's bf16 GEMMs' actions against PyTorch's f32 run: the GEMMs' operands rounded to 8
/// significant bits, sums in f32; CTM gives 2.2e-3 and 2.1e-3, EDM Heun 4 1.0e-2.
const BF16_ACTIONS: f64 = 2e-2;

#[test]
fn bf16_gemms_from_the_config_match_pytorch_within_their_limit_or_fall_back_to_f32() {
    let dir = edited_policy("bf16", |c| c["cpu_precision"] = serde_json::json!("bf16"));
    let mut policy = Policy::load(&dir, BackendChoice::Cpu).unwrap();
    if !imitdiff::CpuPrecision::Bf16.runs_here() {
        // Without AVX512-BF16 the config's bf16 falls back to f32 (with a logged note), as f16 does on the GPU.
        assert!(!policy.backend_name().contains("bf16"), "{}", policy.backend_name());
        return actions_match_pytorch(&mut policy, 1e-4);
    }
    assert!(policy.backend_name().ends_with(", bf16)"), "{}", policy.backend_name());
    actions_match_pytorch(&mut policy, BF16_ACTIONS);
    // The sampler switch kept the precision.
    assert!(policy.backend_name().ends_with(", bf16)"), "{}", policy.backend_name());
}

#[test]
fn same_seed_same_actions_on_every_backend() {
    let obs = observation(&fixture(), 0);
    let mut runs = Vec::new();
    for (backend, _) in backends() {
        let mut policy = Policy::load(tiny_dir(), backend).unwrap();
        policy.set_seed(42);
        let first = policy.act(&obs).unwrap();
        let second = policy.act(&obs).unwrap();
        assert_ne!(first.actions, second.actions, "fresh noise each step");
        policy.reset();
        policy.set_seed(42);
        assert_eq!(policy.act(&obs).unwrap(), first, "same seed, same episode start, same actions");
        runs.push(first);
    }
    for r in &runs[1..] {
        assert!(rel_l2(&r.actions, &runs[0].actions) < 1e-3, "backends agree for one seed");
    }
}

fn input_error(policy: &mut Policy, obs: &Observation) -> String {
    match policy.act(obs) {
        Err(e @ Error::Input { .. }) => e.to_string(),
        other => panic!("expected an input error, got {other:?}"),
    }
}

#[test]
fn bad_observations_get_typed_errors_naming_the_culprit() {
    let f = fixture();
    let mut policy = Policy::load(tiny_dir(), BackendChoice::Cpu).unwrap();
    let good = observation(&f, 0);

    let mut obs = good.clone();
    obs.cameras.pop();
    assert!(input_error(&mut policy, &obs).contains("1 cameras given, the policy takes 2"));

    let mut obs = good.clone();
    obs.cameras[1].frame = RgbImage::new(0, 10);
    assert!(input_error(&mut policy, &obs).contains("right.frame"));

    let mut obs = good.clone();
    obs.state[4] = f32::INFINITY;
    assert!(input_error(&mut policy, &obs).contains("element 4 is inf"));

    let mut obs = good.clone();
    obs.state.push(0.0);
    assert!(input_error(&mut policy, &obs).contains("state_dim = 5"));

    let mut obs = good.clone();
    obs.cameras[0].masks = Masks::Objects(vec![GrayImage::new(45, 37), GrayImage::new(44, 37)]);
    let msg = input_error(&mut policy, &obs);
    assert!(msg.contains("left.masks[1]") && msg.contains("44x37"), "{msg}");

    let mut obs = good.clone();
    obs.cameras[1].masks = Masks::Image(RgbImage::new(10, 10));
    assert!(input_error(&mut policy, &obs).contains("right.mask_image"));

    // A prepared mask image of the right size, and no masks at all, are fine.
    let mut obs = good;
    obs.cameras[0].masks = Masks::Image(RgbImage::new(45, 37));
    obs.cameras[1].masks = Masks::Objects(Vec::new());
    policy.act(&obs).unwrap();
}

/// A copy of the tiny policy in a scratch directory, its config edited by `edit`.
fn edited_policy(name: &str, edit: impl FnOnce(&mut serde_json::Value)) -> tempfile::TempDir {
    let dir = tempfile::Builder::new().prefix(&format!("imitdiff-test-{name}-")).tempdir().unwrap();
    let mut config: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(tiny_dir().join("config.json")).unwrap()).unwrap();
    edit(&mut config);
    std::fs::write(dir.path().join("config.json"), serde_json::to_string_pretty(&config).unwrap()).unwrap();
    std::fs::copy(tiny_dir().join("model.safetensors"), dir.path().join("model.safetensors")).unwrap();
    dir
}

fn load_error(dir: &Path) -> Error {
    match Policy::load(&dir, BackendChoice::Cpu) {
        Err(e) => e,
        Ok(_) => panic!("{} loaded", dir.display()),
    }
}

#[test]
fn a_wrong_config_lists_every_problem() {
    let dir = edited_policy("config", |c| {
        c["cameras"] = serde_json::json!(["left", "left", "right"]);
        c["action_horizon"] = serde_json::json!(9);
        c["normalization"]["action"]["max"] = serde_json::json!([1.0, -1.0]);
        c["perception"]["hr_level"] = serde_json::json!(7);
    });
    let Error::Policy { problems, .. } = load_error(dir.path()) else { panic!("expected Error::Policy") };
    let text = problems.join("\n");
    for want in ["`left` is listed twice", "action_horizon", "normalization.action", "hr_level", "action_head.cameras"]
    {
        assert!(text.contains(want), "missing `{want}` in:\n{text}");
    }

    let dir = edited_policy("typo", |c| c["action_horizn"] = serde_json::json!(4));
    assert!(load_error(dir.path()).to_string().contains("unknown field `action_horizn`"));
    let dir = edited_policy("sampler", |c| c["sampler"]["steps"] = serde_json::json!(0));
    assert!(load_error(dir.path()).to_string().contains("sampler.steps"));
    let dir = edited_policy("student", |c| {
        c["sampler"] = serde_json::json!({"kind": "ddim", "train_steps": 100, "steps": 8, "clip_sample": true})
    });
    assert!(load_error(dir.path()).to_string().contains("action_head.student"));
    assert!(matches!(load_error(&tiny_dir().join("nonexistent")), Error::Policy { .. }));
}

#[test]
fn mismatched_or_corrupt_weights_are_refused_with_every_culprit() {
    use safetensors::tensor::{serialize, TensorView};
    let weights = WeightFile::open(tiny_dir().join("model.safetensors")).unwrap();
    // Drop one perception tensor and one teacher tensor, mis-shape a student one, add a stray key.
    let mut owned: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::new();
    for key in weights.keys() {
        let t = weights.get(key).unwrap();
        if key == "perception.vit.ln_pre.weight" || key == "teacher.head.bias" {
            continue;
        }
        let shape = if key == "action_head.ln_f.weight" { vec![t.data.len() / 2] } else { t.shape.dims().to_vec() };
        let n: usize = shape.iter().product();
        owned.push((key.to_string(), shape, bytemuck::cast_slice(&t.data[..n]).to_vec()));
    }
    owned.push(("optimizer.step".into(), vec![1], bytemuck::cast_slice(&[1.0f32]).to_vec()));
    let views: Vec<(String, TensorView)> = owned
        .iter()
        .map(|(k, s, b)| (k.clone(), TensorView::new(safetensors::Dtype::F32, s.clone(), b).unwrap()))
        .collect();
    let dir = edited_policy("weights", |_| {});
    std::fs::write(dir.path().join("model.safetensors"), serialize(views, None).unwrap()).unwrap();
    let Error::Weights { problems, .. } = load_error(dir.path()) else { panic!("expected Error::Weights") };
    let text = problems.join("\n");
    for want in ["perception.vit.ln_pre.weight", "teacher.head.bias", "action_head.ln_f.weight", "optimizer.step"] {
        assert!(text.contains(want), "missing `{want}` in:\n{text}");
    }

    std::fs::write(dir.path().join("model.safetensors"), b"not a safetensors file").unwrap();
    assert!(load_error(dir.path()).to_string().contains("not a valid safetensors file"));
}

#[test]
fn a_teacher_sampler_without_a_teacher_is_refused() {
    use safetensors::tensor::{serialize, TensorView};
    let weights = WeightFile::open(tiny_dir().join("model.safetensors")).unwrap();
    let kept: Vec<(String, Tensor)> = weights
        .keys()
        .filter(|k| !k.starts_with("teacher."))
        .map(|k| (k.to_string(), weights.get(k).unwrap()))
        .collect();
    let views: Vec<(String, TensorView)> = kept
        .iter()
        .map(|(k, t)| {
            (
                k.clone(),
                TensorView::new(safetensors::Dtype::F32, t.shape.dims().to_vec(), bytemuck::cast_slice(&t.data))
                    .unwrap(),
            )
        })
        .collect();
    let dir = edited_policy("no-teacher", |_| {});
    std::fs::write(dir.path().join("model.safetensors"), serialize(views, None).unwrap()).unwrap();
    let mut policy = Policy::load(&dir, BackendChoice::Cpu).unwrap();
    assert!(!policy.has_teacher());
    let e = policy.set_sampler(Sampler::ddim(8)).unwrap_err();
    assert!(e.to_string().contains("teacher"), "{e}");
    assert_eq!(policy.sampler().name(), "ctm", "the policy keeps its sampler");
    policy.act(&observation(&fixture(), 0)).unwrap();
}

#[test]
fn a_lost_device_is_an_error_and_the_policy_loads_again() {
    if common::gpu().is_none() {
        return;
    }
    let obs = observation(&fixture(), 0);
    let gpu = BackendChoice::Gpu(Default::default());
    let mut policy = Policy::load(tiny_dir(), gpu.clone()).unwrap();
    policy.act(&obs).unwrap();
    policy.simulate_device_loss();
    match policy.act(&obs) {
        Err(Error::Device(msg)) => println!("after device loss: {msg}"),
        other => panic!("expected a device error, got {other:?}"),
    }
    let mut policy = Policy::load(tiny_dir(), gpu).unwrap();
    policy.act(&obs).unwrap();
}

#[test]
fn the_shipped_policies_load_and_act_on_their_samples() {
    // weights/demo (button-press, what `imitdiff demo` runs) and weights/drawer-open; the README gives both tables.
    for name in ["demo", "drawer-open"] {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("weights").join(name);
        let mut policy = Policy::load(&dir, BackendChoice::Cpu).unwrap();
        assert!(policy.has_teacher(), "{name}");
        let cfg = policy.config().clone();
        assert!(cfg.trained, "{name}: README gives the shipped policy's success table; change both together");
        let sample: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("sample/observation.json")).unwrap()).unwrap();
        let cameras = cfg
            .cameras
            .iter()
            .map(|camera| {
                let cam = &sample["cameras"][camera];
                let open = |p: &serde_json::Value| {
                    imitdiff::image::open(dir.join("sample").join(p.as_str().unwrap())).unwrap()
                };
                let frame = open(&cam["frame"]).to_rgb8();
                let masks = cam["masks"].as_array().unwrap().iter().map(|m| open(m).to_luma8()).collect();
                CameraObservation { frame, masks: Masks::Objects(masks) }
            })
            .collect();
        let state = sample["state"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap() as f32).collect();
        let chunk = policy.act(&Observation { cameras, state }).unwrap();
        assert_eq!((chunk.chunk_len, chunk.action_dim), (cfg.action_head.chunk_len, cfg.action_head.action_dim));
        assert!(chunk.actions.iter().all(|v| v.is_finite()), "{name}");
    }
}

#[test]
fn policy_is_send() {
    fn send<T: Send>() {}
    send::<Policy>();
}
