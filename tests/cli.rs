//! The `imitdiff` binary as a user runs it: demo (from anywhere), run (both input forms), bench --json, help,
//! completions, and its errors.

mod common;

use std::path::Path;
use std::process::Command;

fn imitdiff(args: &[&str]) -> (bool, String, String) {
    imitdiff_in(Path::new(env!("CARGO_MANIFEST_DIR")), args)
}

/// The binary started in `dir`, with no IMITDIFF_POLICY and no XDG_RUNTIME_DIR (as on a bare server).
fn imitdiff_in(dir: &Path, args: &[&str]) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_imitdiff"))
        .args(args)
        .current_dir(dir)
        .env_remove("IMITDIFF_POLICY")
        .env_remove("XDG_RUNTIME_DIR")
        .output()
        .expect("the binary runs");
    (out.status.success(), String::from_utf8_lossy(&out.stdout).into(), String::from_utf8_lossy(&out.stderr).into())
}

/// A scratch directory, removed when dropped.
fn scratch() -> tempfile::TempDir {
    tempfile::Builder::new().prefix("imitdiff-cli-").tempdir().unwrap()
}

#[test]
fn demo_prints_the_chunk_and_writes_the_overlay_png() {
    let scratch = scratch();
    let png = scratch.path().join("demo.png").display().to_string();
    let (ok, stdout, stderr) = imitdiff(&["demo", "--backend", "cpu", "--out", &png]);
    assert!(ok, "{stdout}\n{stderr}");
    for want in ["trained on Meta-World", "action chunk (16 x 4", "timings: preprocess", "wrote"] {
        assert!(stdout.contains(want), "missing `{want}` in:\n{stdout}");
    }
    let img = imitdiff::image::open(&png).unwrap().to_rgb8();
    let frame = |cam: &str| imitdiff::image::open(format!("weights/demo/sample/{cam}.png")).unwrap().to_rgb8();
    let (front, wrist) = (frame("front"), frame("wrist"));
    // Views upscaled to at least 384 px, side by side, with room for the words.
    assert!(img.height() > 384 && img.width() >= 2 * 384, "{:?}", img.dimensions());
    assert!(front.height() < 384 && wrist.height() < 384);
    let has = |c: [u8; 3]| img.pixels().any(|p| p.0 == c);
    // The start of the predicted path in cyan, the first object's outline in its palette colour, and text.
    assert!(has([0, 220, 255]), "no path drawn");
    assert!(has(imitdiff::policy::preprocess::PALETTE[0]), "no mask outline drawn");
    assert!(has([235, 235, 235]), "no text written");
}

#[test]
fn demo_finds_the_shipped_policy_from_any_directory_and_the_loader_stays_quiet() {
    let scratch = scratch();
    let dir = scratch.path();
    let (ok, stdout, stderr) = imitdiff_in(dir, &["demo", "--backend", "cpu", "--out", "here.png"]);
    assert!(ok, "{stdout}\n{stderr}");
    assert!(dir.join("here.png").is_file());
    // `info` opens every adapter, so the Vulkan loader speaks here if it speaks at all.
    let (ok, _, stderr) = imitdiff_in(dir, &["info"]);
    assert!(ok && !stderr.contains("XDG_RUNTIME_DIR"), "{stderr}");
}

#[test]
fn run_prints_json_for_an_observation_file_and_for_options() {
    let (ok, stdout, stderr) = imitdiff(&["run", "--backend", "cpu", "--obs", "weights/demo/sample/observation.json"]);
    assert!(ok, "{stderr}");
    let a: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    assert_eq!(a["actions"].as_array().unwrap().len(), 16);
    assert_eq!(a["execute"], serde_json::json!([0, 8]));

    // The same observation as options, built from the JSON's file names and state.
    let s = "weights/demo/sample";
    let sample: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(format!("{s}/observation.json")).unwrap()).unwrap();
    let mut args: Vec<String> = ["run", "--backend", "cpu"].map(String::from).to_vec();
    for (cam, c) in sample["cameras"].as_object().unwrap() {
        args.extend(["--image".into(), format!("{cam}={s}/{}", c["frame"].as_str().unwrap())]);
        for m in c["masks"].as_array().unwrap() {
            args.extend(["--mask".into(), format!("{cam}={s}/{}", m.as_str().unwrap())]);
        }
    }
    let state: Vec<String> = sample["state"].as_array().unwrap().iter().map(|v| v.to_string()).collect();
    args.extend(["--state".into(), state.join(",")]);
    let (ok, stdout, stderr) = imitdiff(&args.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(ok, "{stderr}");
    let b: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    assert_eq!(a["actions"], b["actions"], "the same observation, however it is given, gives the same actions");
}

/// The chunk of `imitdiff run` on the sample with IMITDIFF_CPU set (or not).
fn actions_on_tier(tier: Option<&str>) -> Result<Vec<f64>, String> {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_imitdiff"));
    cmd.args(["run", "--backend", "cpu", "--obs", "weights/demo/sample/observation.json"])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .env_remove("IMITDIFF_CPU");
    if let Some(tier) = tier {
        cmd.env("IMITDIFF_CPU", tier);
    }
    let out = cmd.output().expect("the binary runs");
    if !out.status.success() {
        return Err(String::from_utf8_lossy(&out.stderr).into());
    }
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    Ok(v["actions"]
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|r| r.as_array().unwrap().clone())
        .map(|x| x.as_f64().unwrap())
        .collect())
}

#[test]
fn every_cpu_tier_this_machine_runs_gives_the_same_chunk() {
    let detected = actions_on_tier(None).unwrap();
    let tiers = imitdiff::CpuTier::available();
    assert!(tiers.contains(&imitdiff::CpuTier::Scalar));
    for tier in tiers {
        let got = actions_on_tier(Some(tier.name())).unwrap();
        let err = got.iter().zip(&detected).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
        // Fused and unfused multiply-adds and other summation orders; the actions are of order 1.
        assert!(err <= 1e-4, "IMITDIFF_CPU={tier}: the chunk departs from the detected tier's by {err}");
        eprintln!("IMITDIFF_CPU={tier}: max |difference| {err:.1e}");
    }
    let err = actions_on_tier(Some("sse9")).unwrap_err();
    assert!(err.contains("IMITDIFF_CPU") && err.contains("sse9") && err.contains("scalar"), "{err}");
    let foreign = if cfg!(target_arch = "aarch64") { "avx2" } else { "neon" };
    let err = actions_on_tier(Some(foreign)).unwrap_err();
    assert!(err.contains("IMITDIFF_CPU") && err.contains("does not run"), "{err}");
}

#[test]
fn bench_json_has_stages_and_samplers() {
    let tiny = Path::new("tests/fixtures/tiny_policy").display().to_string();
    let (ok, stdout, stderr) =
        imitdiff(&["bench", "--policy", &tiny, "--backend", "cpu", "--iters", "1", "--warmup", "0", "--json"]);
    assert!(ok, "{stderr}");
    let r: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    let names = |key: &str| -> Vec<String> {
        r[key].as_array().unwrap().iter().map(|s| s["name"].as_str().unwrap().to_string()).collect()
    };
    assert_eq!(names("stages"), ["segment", "preprocess", "perception", "action_head", "total"]);
    assert!(r.get("stages_from_boxes").is_none(), "the tiny policy has no segmenter");
    assert_eq!(names("samplers"), ["ddpm", "ddim", "edm_heun", "ctm"]);
    for s in r["samplers"].as_array().unwrap() {
        assert!(s["median_ms"].as_f64().unwrap() > 0.0 && s["backend"].as_str().unwrap().starts_with("cpu"));
    }
    assert_eq!(r["samplers"][2]["nfe"], 35, "EDM Heun 18 steps: 35 evaluations");
    assert_eq!(r["control_step"][0]["submissions"], 0, "the CPU backend submits nothing");

    // Once per SIMD tier, each labelled with its tier.
    let (ok, stdout, stderr) = imitdiff(&[
        "bench",
        "--policy",
        &tiny,
        "--backend",
        "cpu",
        "--cpu-tiers",
        "all",
        "--iters",
        "1",
        "--warmup",
        "0",
        "--json",
    ]);
    assert!(ok, "{stderr}");
    let r: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    let labels: Vec<&str> =
        r["control_step"].as_array().unwrap().iter().map(|s| s["backend"].as_str().unwrap()).collect();
    let tiers = imitdiff::CpuTier::available();
    assert_eq!(labels.len(), tiers.len(), "{labels:?}");
    for (label, tier) in labels.iter().zip(&tiers) {
        assert!(label.starts_with("cpu (") && label.ends_with(&format!(", {tier})")), "{label}");
    }
    let (ok, _, stderr) = imitdiff(&["bench", "--policy", &tiny, "--backend", "cpu", "--cpu-tiers", "sse9"]);
    assert!(!ok && stderr.contains("sse9"), "{stderr}");
}

#[test]
fn bench_measures_each_gpu_precision_and_a_bad_override_is_named() {
    if common::gpu().is_none_or(|g| !g.supports(imitdiff::backend::gpu::Precision::F16)) {
        return;
    }
    let tiny = Path::new("tests/fixtures/tiny_policy").display().to_string();
    let args = ["bench", "--policy", &tiny, "--backend", "gpu", "--gpu-precisions", "f32,f16"];
    let (ok, stdout, stderr) = imitdiff(&[&args[..], &["--iters", "1", "--warmup", "0", "--json"]].concat());
    assert!(ok, "{stderr}");
    let r: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    let steps = r["control_step"].as_array().unwrap();
    assert_eq!(steps.len(), 2, "{steps:?}");
    assert!(!steps[0]["backend"].as_str().unwrap().contains("f16"), "{steps:?}");
    assert!(steps[1]["backend"].as_str().unwrap().ends_with(", f16 storage)"), "{steps:?}");
    let up = |i: usize| steps[i]["uploaded_bytes"].as_u64().unwrap();
    assert_eq!(up(0), 2 * up(1), "f16 halves the upload");
    a_bad_variable_is_named("IMITDIFF_GPU_PRECISION", "f64");
}

#[test]
fn bench_measures_each_cpu_precision_and_a_bad_override_is_named() {
    let tiny = Path::new("tests/fixtures/tiny_policy").display().to_string();
    let args = ["bench", "--policy", &tiny, "--backend", "cpu", "--cpu-precisions", "f32,bf16"];
    let (ok, stdout, stderr) = imitdiff(&[&args[..], &["--iters", "1", "--warmup", "0", "--json"]].concat());
    if !imitdiff::CpuPrecision::Bf16.runs_here() {
        assert!(!ok && stderr.contains("AVX512-BF16"), "{stderr}");
    } else {
        assert!(ok, "{stderr}");
        let r: serde_json::Value = serde_json::from_str(&stdout).unwrap();
        let steps = r["control_step"].as_array().unwrap();
        assert_eq!(steps.len(), 2, "{steps:?}");
        assert!(!steps[0]["backend"].as_str().unwrap().contains("bf16"), "{steps:?}");
        assert!(steps[1]["backend"].as_str().unwrap().ends_with(", bf16)"), "{steps:?}");
    }
    let out = Command::new(env!("CARGO_BIN_EXE_imitdiff"))
        .args(["run", "--backend", "cpu", "--obs", "weights/demo/sample/observation.json"])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .env("IMITDIFF_CPU_PRECISION", "bf17")
        .output()
        .expect("the binary runs");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && stderr.contains("IMITDIFF_CPU_PRECISION") && stderr.contains("bf17"), "{stderr}");
}

#[test]
fn a_bad_attention_split_override_is_named() {
    if common::gpu().is_none() {
        return;
    }
    a_bad_variable_is_named("IMITDIFF_ATTENTION_SPLITS", "sometimes");
}

#[test]
fn a_bad_barrier_free_value_is_named() {
    if common::gpu().is_none() {
        return;
    }
    a_bad_variable_is_named("IMITDIFF_BARRIER_FREE", "sometimes");
}

#[test]
fn a_bad_loop_bounds_value_is_named() {
    if common::gpu().is_none() {
        return;
    }
    a_bad_variable_is_named("IMITDIFF_LOOP_BOUNDS", "sometimes");
}

/// The kernels built without wgpu's loop counters compute what they compute with them.
#[test]
fn kernels_without_loop_bounds_give_the_same_chunk() {
    if common::gpu().is_none() {
        return;
    }
    let chunk = |bounds: &str| {
        let out = Command::new(env!("CARGO_BIN_EXE_imitdiff"))
            .args(["run", "--backend", "gpu", "--seed", "3", "--obs", "weights/demo/sample/observation.json"])
            .current_dir(env!("CARGO_MANIFEST_DIR"))
            .env("IMITDIFF_LOOP_BOUNDS", bounds)
            .output()
            .expect("the binary runs");
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        let actions: Vec<f32> = v["actions"]
            .as_array()
            .unwrap()
            .iter()
            .flat_map(|row| row.as_array().unwrap().iter().map(|x| x.as_f64().unwrap() as f32).collect::<Vec<_>>())
            .collect();
        actions
    };
    let (on, off) = (chunk("on"), chunk("off"));
    assert!(!on.is_empty() && on.iter().all(|x| x.is_finite()));
    let e = imitdiff::tensor::nmse(&off, &on).sqrt();
    assert!(e <= 1e-6, "relative L2 {e:.2e}");
}

/// `run` on the GPU with `var` set to `value` fails, naming both.
fn a_bad_variable_is_named(var: &str, value: &str) {
    let out = Command::new(env!("CARGO_BIN_EXE_imitdiff"))
        .args(["run", "--backend", "gpu", "--obs", "weights/demo/sample/observation.json"])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .env(var, value)
        .output()
        .expect("the binary runs");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && stderr.contains(var) && stderr.contains(value), "{stderr}");
}

#[test]
fn bench_profile_and_kernels_report_every_stage() {
    let tiny = Path::new("tests/fixtures/tiny_policy").display().to_string();
    let (ok, stdout, stderr) = imitdiff(&["bench", "--policy", &tiny, "--backend", "cpu", "--profile", "--json"]);
    assert!(ok, "{stderr}");
    let r: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    let rows = r["profile"][0]["rows"].as_array().unwrap();
    for stage in ["perception", "action_head"] {
        let share: f64 = rows.iter().filter(|x| x["stage"] == stage).map(|x| x["share"].as_f64().unwrap()).sum();
        assert!((share - 1.0).abs() < 1e-6, "{stage}: shares add to {share}");
    }
    let (ok, stdout, stderr) = imitdiff(&["bench", "--policy", &tiny, "--backend", "cpu", "--kernels", "--json"]);
    assert!(ok, "{stderr}");
    let r: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    let k = &r["kernels"][0];
    assert!(k["peaks"]["gflops"].as_f64().unwrap() > 0.0 && k["peaks"]["gbps"].as_f64().unwrap() > 0.0);
    let linear = k["rows"].as_array().unwrap().iter().find(|x| x["kernel"] == "linear").expect("a linear row");
    assert!(linear["gflops"].as_f64().unwrap() > 0.0 && linear["of_peak_flops"].as_f64().unwrap() > 0.0);
    assert!(linear["shapes"].as_str().unwrap().starts_with('['));
}

#[test]
fn every_command_has_its_own_help_and_completions_exist() {
    for (cmd, option) in [("demo", "--out"), ("run", "--mask-image"), ("bench", "--kernels"), ("info", "")] {
        let (ok, stdout, stderr) = imitdiff(&[cmd, "--help"]);
        assert!(ok, "{stderr}");
        assert!(stdout.contains(&format!("Usage: imitdiff {cmd}")) && stdout.contains(option), "{stdout}");
    }
    let (ok, stdout, _) = imitdiff(&["completions", "bash"]);
    assert!(ok && stdout.contains("_imitdiff") && stdout.contains("--policy"));
}

#[test]
fn errors_name_the_culprit_and_fail() {
    for (args, want) in [
        (vec!["run", "--polcy", "x"], "a similar argument exists: '--policy'"),
        (vec!["run", "--obs", "a.json", "--state", "1"], "cannot be used with"),
        (vec!["bench", "--iters", "0"], "--iters"),
        (vec!["run", "--policy", "nowhere", "--image", "front=f.png", "--state", "1"], "nowhere/config.json"),
        (vec!["run", "--backend", "tpu"], "backend"),
        (vec!["demo", "--backend", "cpu", "--obs", "Cargo.toml"], "Cargo.toml"),
        (vec!["run", "--backend", "cpu", "--image", "front=missing.png", "--state", "0,0,0,0"], "missing.png"),
        (
            vec!["run", "--backend", "cpu", "--image", "front=weights/demo/sample/front.png", "--state", "0,0,0,0"],
            "no observation for camera `wrist`",
        ),
        (vec!["run", "--backend", "cpu", "--image", "top=a.png", "--state", "0"], "camera `top` is not one of"),
    ] {
        let (ok, _, stderr) = imitdiff(&args);
        assert!(!ok && stderr.contains(want), "{args:?}: expected `{want}` in:\n{stderr}");
    }
    let (ok, _, stderr) = imitdiff(&["bnech"]);
    assert!(!ok && stderr.contains("unrecognized subcommand") && stderr.contains("'bench'"), "{stderr}");
}
