//! Bad input as a hostile or careless user gives it: every row of docs/testing.md's bad-input table. Configs and
//! files go through the `imitdiff` binary under an 8 GiB address-space cap and a time limit, so an abort, a panic,
//! a memory blow-up or a hang fails the test as surely as a missing error would.

use imitdiff::policy::preprocess::object_mask;
use imitdiff::{BackendChoice, Budget, CameraObservation, Error, Masks, Observation, Policy};
use serde_json::{json, Value};
use std::path::Path;
use std::process::Command;
use tempfile::TempDir;

const TINY: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/tiny_policy");

/// A scratch directory, removed when dropped.
fn scratch(name: &str) -> TempDir {
    tempfile::Builder::new().prefix(&format!("imitdiff-hardening-{name}-")).tempdir().unwrap()
}

fn tiny_config() -> Value {
    serde_json::from_str(&std::fs::read_to_string(Path::new(TINY).join("config.json")).unwrap()).unwrap()
}

/// A copy of the tiny policy with its config edited.
fn policy_with(name: &str, edit: impl FnOnce(&mut Value)) -> TempDir {
    let dir = scratch(name);
    let mut cfg = tiny_config();
    edit(&mut cfg);
    std::fs::write(dir.path().join("config.json"), serde_json::to_string(&cfg).unwrap()).unwrap();
    std::fs::copy(Path::new(TINY).join("model.safetensors"), dir.path().join("model.safetensors")).unwrap();
    dir
}

/// `imitdiff run` on the policy (never written to), on blank 32-px frames, under an 8 GiB address-space cap and 120 s.
fn run_cli(dir: &Path, state: &str) -> (bool, String) {
    let scratch = scratch("frame");
    let frame = scratch.path().join("frame.png");
    imitdiff::image::RgbImage::new(32, 32).save(&frame).unwrap();
    let image = |cam: &str| format!("{cam}={}", frame.display());
    let out = Command::new("prlimit")
        .args(["--as=8589934592", "--", "timeout", "120", env!("CARGO_BIN_EXE_imitdiff"), "run", "--backend", "cpu"])
        .args(["--policy", dir.to_str().unwrap(), "--image", &image("left"), "--image", &image("right")])
        .args(["--state", state])
        .output()
        .expect("prlimit and timeout run");
    let stderr = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(!stderr.contains("panicked") && !stderr.contains("memory allocation"), "{stderr}");
    assert_ne!(out.status.code(), Some(124), "timed out: {stderr}");
    (out.status.success(), stderr)
}

fn expect_error(name: &str, edit: impl FnOnce(&mut Value), want: &[&str]) {
    let dir = policy_with(name, edit);
    let (ok, stderr) = run_cli(dir.path(), "0,0.5,0.2,0,0.3");
    assert!(!ok, "{name}: accepted");
    for w in want {
        assert!(stderr.contains(w), "{name}: expected `{w}` in:\n{stderr}");
    }
}

fn set(cfg: &mut Value, path: &str, v: Value) {
    let mut at = cfg;
    let keys: Vec<&str> = path.split('.').collect();
    for k in &keys[..keys.len() - 1] {
        at = at.get_mut(*k).unwrap();
    }
    at[keys[keys.len() - 1]] = v;
}

#[test]
fn the_tiny_policy_itself_runs() {
    let (ok, stderr) = run_cli(Path::new(TINY), "0,0.5,0.2,0,0.3");
    assert!(ok, "{stderr}");
}

#[test]
fn config_sizes_past_the_budget_are_refused_before_allocating() {
    for (field, value, want) in [
        ("action_head.width", json!(1_000_000_000u64), "action_head"),
        ("action_head.chunk_len", json!(1_000_000_000u64), "max_tensor_elements"),
        ("perception.vit.width", json!(1_000_000_000u64), "feature_dim"),
        ("perception.vit.image_size", json!(1_000_000u64), "max_frame_pixels"),
        ("perception.hr_image_size", json!(1u64 << 20), "max_frame_pixels"),
        ("perception.vit.layers", json!(1_000_000u64), "max_layers"),
        ("action_head.depth", json!(1_000_000u64), "max_layers"),
        ("sampler.steps", json!(1_000_000u64), "max_sampler_steps"),
        ("obs_horizon", json!(1u64 << 62), "obs_horizon"),
        ("action_horizon", json!(1u64 << 62), "action_horizon"),
        ("perception.vit.patch_size", json!(0), "patch_size"),
        ("perception.vit.mlp_ratio", json!(1e300), "mlp_ratio"),
        ("perception.hr_image_size", json!(0), "hr_image_size"),
        ("action_head.width", json!(1u64 << 62), "action_head"),
    ] {
        expect_error(&format!("{field}-{value}"), |c| set(c, field, value.clone()), &[want]);
    }
    expect_error(
        "convnext-63-stages",
        |c| {
            set(c, "perception.convnext.depths", json!(vec![1; 63]));
            set(c, "perception.convnext.dims", json!(vec![8; 63]));
        },
        &["convnext.dims"],
    );
    expect_error(
        "ddpm-train-steps",
        |c| {
            c["sampler"] =
                json!({"kind": "ddpm", "train_steps": 1_000_000_000_000u64, "steps": 10, "clip_sample": true})
        },
        &["max_sampler_steps"],
    );
}

#[test]
fn limits_that_overflow_are_refused() {
    expect_error(
        "action-limits",
        |c| {
            set(c, "normalization.action.min", json!([-3e38, -0.5, 0.0]));
            set(c, "normalization.action.max", json!([3e38, 0.5, 2.0]));
        },
        &["normalization.action", "finite range"],
    );
    expect_error(
        "state-limits",
        |c| {
            set(c, "normalization.state.min", json!([-3e38, 0.2, 0.0, -1.0, 0.3]));
            set(c, "normalization.state.max", json!([3e38, 0.9, 0.4, 1.0, 0.30005]));
        },
        &["normalization.state"],
    );
}

#[test]
fn unknown_fields_are_refused_at_every_level_with_the_nearest_name() {
    for (path, key, want) in [
        ("perception", "fpn_chanels", "did you mean `fpn_channels`?"),
        ("perception.vit", "dropout", "perception.vit.dropout: unknown field `dropout`"),
        ("sampler", "clip_denoise", "did you mean `clip_denoised`?"),
        ("action_head", "widht", "did you mean `width`?"),
    ] {
        expect_error(
            &format!("unknown-{key}"),
            |c| {
                let mut at = &mut *c;
                for k in path.split('.') {
                    at = at.get_mut(k).unwrap();
                }
                at[key] = json!(1);
            },
            &[want],
        );
    }
    expect_error(
        "s_chrun",
        |c| {
            c["sampler"] = json!({"kind": "edm", "steps": 4, "sigma_min": 0.002, "sigma_max": 80.0, "rho": 7.0,
                                  "sigma_data": 0.5, "solver": "heun", "s_chrun": 40});
            c["action_head"]["student"] = json!(false);
        },
        &["did you mean `s_churn`?"],
    );
}

#[cfg(unix)]
#[test]
fn files_that_are_not_regular_files_are_refused_without_reading() {
    for (file, target) in [("config.json", "/dev/zero"), ("model.safetensors", "/dev/zero")] {
        let dir = policy_with(&format!("dev-zero-{file}"), |_| {});
        std::fs::remove_file(dir.path().join(file)).unwrap();
        std::os::unix::fs::symlink(target, dir.path().join(file)).unwrap();
        let (ok, stderr) = run_cli(dir.path(), "0,0.5,0.2,0,0.3");
        assert!(!ok && stderr.contains("not a regular file"), "{file}: {stderr}");
    }
    let dir = policy_with("fifo", |_| {});
    std::fs::remove_file(dir.path().join("config.json")).unwrap();
    assert!(Command::new("mkfifo").arg(dir.path().join("config.json")).status().unwrap().success());
    let (ok, stderr) = run_cli(dir.path(), "0,0.5,0.2,0,0.3");
    assert!(!ok && stderr.contains("not a regular file"), "{stderr}");
}

#[test]
fn a_config_larger_than_the_budget_is_refused() {
    let dir = policy_with("big-config", |c| c["description"] = json!("x".repeat(1000)));
    let budget = Budget { max_config_bytes: 500, ..Budget::default() };
    let err = Policy::load_with(&dir, BackendChoice::Cpu, budget).err().expect("refused");
    assert!(err.to_string().contains("more than the limit of 500 bytes"), "{err}");
}

/// The tiny policy's weights with `edit` applied to the (name, dtype, shape, bytes) list.
fn weights_with(name: &str, edit: impl FnOnce(&mut Vec<(String, safetensors::Dtype, Vec<usize>, Vec<u8>)>)) -> TempDir {
    let dir = policy_with(name, |_| {});
    let bytes = std::fs::read(dir.path().join("model.safetensors")).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let mut tensors: Vec<_> =
        st.tensors().into_iter().map(|(k, v)| (k, v.dtype(), v.shape().to_vec(), v.data().to_vec())).collect();
    tensors.sort_by(|a, b| a.0.cmp(&b.0));
    edit(&mut tensors);
    let views: Vec<_> = tensors
        .iter()
        .map(|(k, d, s, b)| (k.clone(), safetensors::tensor::TensorView::new(*d, s.clone(), b).unwrap()))
        .collect();
    std::fs::write(dir.path().join("model.safetensors"), safetensors::serialize(views, None).unwrap()).unwrap();
    dir
}

#[test]
fn weight_files_are_checked_before_upcasting() {
    // A NaN in the teacher is found at load, not when a teacher sampler is first asked for.
    let dir = weights_with("nan-teacher", |t| {
        let w = t.iter_mut().find(|x| x.0 == "teacher.cond_proj.weight").unwrap();
        w.3[..4].copy_from_slice(&f32::NAN.to_le_bytes());
    });
    let err = Policy::load(&dir, BackendChoice::Cpu).err().expect("refused");
    assert!(err.to_string().contains("teacher.cond_proj.weight") && err.to_string().contains("NaN"), "{err}");
    // An unexpected 32 MiB bf16 tensor is named, never upcast.
    let dir = weights_with("unexpected-bf16", |t| {
        t.push(("perception.stray".into(), safetensors::Dtype::BF16, vec![4096, 4096], vec![0; 2 * 4096 * 4096]))
    });
    let err = Policy::load(&dir, BackendChoice::Cpu).err().expect("refused");
    assert!(err.to_string().contains("unexpected `perception.stray`"), "{err}");
}

#[test]
fn duplicate_tensor_names_are_refused() {
    // safetensors' own writer cannot produce one: the header is written by hand.
    let header = r#"{"a.x":{"dtype":"F32","shape":[1],"data_offsets":[0,4]},"a.x":{"dtype":"F32","shape":[1],"data_offsets":[0,4]}}"#;
    let mut bytes = (header.len() as u64).to_le_bytes().to_vec();
    bytes.extend(header.as_bytes());
    bytes.extend(1.0f32.to_le_bytes());
    let err = imitdiff::model::weights::WeightFile::from_bytes(&bytes, "dup.safetensors").err().expect("refused");
    assert!(err.to_string().contains("given twice"), "{err}");
}

fn tiny_observation(state: Vec<f32>) -> Observation {
    let cam = || CameraObservation { frame: imitdiff::image::RgbImage::new(32, 32), masks: Masks::Objects(vec![]) };
    Observation { cameras: vec![cam(), cam()], state }
}

#[test]
fn observations_past_the_budget_or_the_limits_are_input_errors() {
    let budget = Budget { max_frame_pixels: 100 * 100, max_masks: 2, ..Budget::default() };
    let mut policy = Policy::load_with(TINY, BackendChoice::Cpu, budget).unwrap();
    // A state that the limits map past f32: named as the input it is, not as the network's NaN.
    match policy.act(&tiny_observation(vec![1e38, 0.5, 0.2, 0.0, 0.3])) {
        Err(Error::Input { name, msg }) => assert!(name == "observation.state" && msg.contains("element 0"), "{msg}"),
        other => panic!("{other:?}"),
    }
    let mut big = tiny_observation(vec![0.0, 0.5, 0.2, 0.0, 0.3]);
    big.cameras[0].frame = imitdiff::image::RgbImage::new(101, 100);
    match policy.act(&big) {
        Err(Error::Input { name, msg }) => assert!(name == "left.frame" && msg.contains("max_frame_pixels"), "{msg}"),
        other => panic!("{other:?}"),
    }
    let mut many = tiny_observation(vec![0.0, 0.5, 0.2, 0.0, 0.3]);
    many.cameras[1].masks = Masks::Objects(vec![imitdiff::image::GrayImage::new(32, 32); 3]);
    match policy.act(&many) {
        Err(Error::Input { name, msg }) => assert!(name == "right.masks" && msg.contains("max_masks"), "{msg}"),
        other => panic!("{other:?}"),
    }
    // And the policy is still usable.
    policy.act(&tiny_observation(vec![0.0, 0.5, 0.2, 0.0, 0.3])).unwrap();
}

#[test]
fn actions_that_overflow_when_unnormalised_are_refused() {
    // Limits with a finite range of 2e38: any network output past 1 in magnitude unnormalises past f32.
    let dir = policy_with("huge-action-range", |c| {
        set(c, "normalization.action.min", json!([-1e38, -1e38, -1e38]));
        set(c, "normalization.action.max", json!([1e38, 1e38, 1e38]));
    });
    let mut policy = Policy::load(&dir, BackendChoice::Cpu).unwrap();
    let obs = tiny_observation(vec![0.0, 0.5, 0.2, 0.0, 0.3]);
    // Large noise drives the untrained student's output far past 1.
    let shape = [policy.sampler().noise_slices(), 1, 8, 3];
    let noise = imitdiff::Tensor::new(shape, vec![1e6; shape.iter().product()]).unwrap();
    match policy.act_with_noise(&obs, &noise) {
        Err(Error::NonFinite { stage, .. }) => assert_eq!(stage, "unnormalised actions"),
        other => panic!("{:?}", other.map(|c| c.actions)),
    }
}

#[test]
fn masks_mark_the_object_in_every_png_kind() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/masks");
    let want: Vec<bool> = (0..64).map(|i| (2..5).contains(&(i / 8)) && (3..6).contains(&(i % 8))).collect();
    for file in ["gray8.png", "label16.png", "rgb_blue3.png", "alpha_only.png", "rgba_opaque.png", "palette.png"] {
        let img = imitdiff::image::open(dir.join(file)).unwrap();
        let got: Vec<bool> = object_mask(&img).as_raw().iter().map(|&v| v != 0).collect();
        assert_eq!(got, want, "{file}");
    }
}
