//! Where time goes: per-dispatch profiles on both backends, the cost model behind the roofline figures, the
//! devices' probed peaks, and `Auto`'s refusal of software adapters.

mod common;

use imitdiff::backend::gpu::{adapters, is_software, AutoChoice};
use imitdiff::backend::{cpu, gpu};
use imitdiff::graph::Graph;
use imitdiff::{BackendChoice, CpuExecutable, Executable, Gpu, GpuOptions, Policy, Rng, Tensor};
use std::path::Path;

/// x [2, 37, 45] -> linear to 67 -> layer norm -> a concatenation (two copy dispatches on the GPU).
fn small_graph() -> (Graph, Vec<Tensor>) {
    let mut rng = Rng::new(3);
    let mut g = Graph::new();
    let x = g.input("x", [2, 37, 45]).unwrap();
    let w = g.weight("w", Tensor::randn([67, 45], 0.2, &mut rng)).unwrap();
    let h = g.linear(x, w, None, None).unwrap();
    let n = g.layer_norm(h, None, None, 1e-5).unwrap();
    let c = g.concat(&[n, h], 2).unwrap();
    g.output(c);
    (g, vec![Tensor::randn([2, 37, 45], 1.0, &mut rng)])
}

#[test]
fn the_cost_model_counts_multiply_adds_and_bytes() {
    let (g, _) = small_graph();
    let linear = g.cost(&g.nodes[0]);
    assert_eq!(linear.flops, 2 * 2 * 37 * 67 * 45);
    assert_eq!(linear.bytes, 4 * (2 * 37 * 45 + 67 * 45 + 2 * 37 * 67));
}

#[test]
fn both_backends_time_every_op_with_its_cost() {
    let (g, inputs) = small_graph();
    let mut cpu = CpuExecutable::new(g.clone()).unwrap();
    let times = cpu.profile(&inputs).unwrap();
    assert_eq!(times.len(), g.nodes.len());
    let flops: u64 = times.iter().map(|t| t.cost.flops).sum();
    assert!(flops >= 2 * 2 * 37 * 67 * 45);
    assert!(times.iter().all(|t| t.seconds.is_finite() && t.seconds >= 0.0));
    assert_eq!(times[0].kernel, "linear");
    assert_eq!(times[0].shapes, "[2, 37, 45] [67, 45]");
    let Some(gpu) = common::gpu() else { return };
    let mut exe = gpu.load(g, GpuOptions::default()).unwrap();
    let times = exe.profile(&inputs).unwrap();
    assert_eq!(times.len(), exe.dispatch_count());
    // The concatenation's two copies: its cost is counted once.
    let gpu_flops: u64 = times.iter().map(|t| t.cost.flops).sum();
    assert_eq!(gpu_flops, flops);
    assert!(times.iter().all(|t| t.seconds.is_finite() && t.seconds >= 0.0));
    assert!(times[0].kernel.starts_with("matmul"), "{}", times[0].kernel);
    // Profiling leaves the executable as it was: a plain run still matches the CPU's.
    let want = CpuExecutable::new(exe.graph().clone()).unwrap().run(&inputs).unwrap();
    let got = exe.run(&inputs).unwrap();
    assert!(imitdiff::tensor::nmse(&got[0].data, &want[0].data) < 1e-9);
}

#[test]
fn a_policy_profiles_its_stages_and_leaves_its_history_and_trackers_alone() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("weights/demo");
    let obs = imitdiff_sample(&dir);
    let mut backends = vec![BackendChoice::Cpu];
    if common::gpu().is_some() {
        backends.push(BackendChoice::Gpu(Default::default()));
    }
    for backend in backends {
        let mut policy = Policy::load(&dir, backend).unwrap();
        let before = policy.act(&obs).unwrap();
        let [inputs, perception, head] = policy.profile(&obs).unwrap();
        // The observation brings its masks: the input stage resizes and normalises the frames, and segments nothing.
        assert!(inputs.iter().any(|t| t.kernel.contains("resample")), "{inputs:?}");
        assert!(!inputs.iter().any(|t| t.kernel.contains("attention")), "{inputs:?}");
        assert!(perception.iter().any(|t| t.kernel.contains("attention")));
        assert!(!head.is_empty());
        // A first step from boxes profiles the segmenter too, and starts no tracker.
        let mut boxed = obs.clone();
        boxed.cameras[0].masks = imitdiff::Masks::Prompts(vec![imitdiff::segment::Prompt::Box([8.0, 8.0, 40.0, 30.0])]);
        let [inputs, ..] = policy.profile(&boxed).unwrap();
        assert!(inputs.iter().any(|t| t.kernel.contains("attention")), "{}", policy.backend_name());
        assert!(inputs.iter().all(|t| t.seconds.is_finite() && t.seconds >= 0.0));
        let mut tracking = obs.clone();
        tracking.cameras[0].masks = imitdiff::Masks::Track;
        assert!(policy.profile(&tracking).is_err(), "nothing is tracked yet");
        policy.reset();
        policy.set_seed(0);
        assert_eq!(policy.act(&obs).unwrap(), before, "{}", policy.backend_name());
    }
}

fn imitdiff_sample(dir: &Path) -> imitdiff::Observation {
    let text = std::fs::read_to_string(dir.join("sample/observation.json")).unwrap();
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    let frame = |cam: &str| imitdiff::image::open(dir.join(format!("sample/{cam}.png"))).unwrap().to_rgb8();
    let cameras = ["front", "wrist"]
        .iter()
        .map(|&cam| imitdiff::CameraObservation { frame: frame(cam), masks: imitdiff::Masks::Objects(vec![]) })
        .collect();
    let state = v["state"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap() as f32).collect();
    imitdiff::Observation { cameras, state }
}

#[test]
fn probed_peaks_are_positive_and_finite() {
    let p = cpu::probe::peaks();
    assert!(p.gflops.is_finite() && p.gflops > 0.1 && p.gbps.is_finite() && p.gbps > 0.1, "cpu {p:?}");
    let Some(gpu) = common::gpu() else { return };
    let p = gpu::probe::peaks(gpu).unwrap();
    assert!(p.gflops.is_finite() && p.gflops > 0.01 && p.gbps.is_finite() && p.gbps > 0.01, "gpu {p:?}");
    // bench --kernels's square matmuls and 3x3 convolution, on both tiles and the subgroup kernel (small sizes).
    for tiles in [gpu::MatmulTiles::Small, gpu::MatmulTiles::Large, gpu::MatmulTiles::BarrierFree] {
        let s = gpu::probe::square_matmul_seconds(gpu, 96, tiles).unwrap();
        assert!(s.is_finite() && s > 0.0, "{tiles:?}: {s} s");
        let s = gpu::probe::conv3x3_seconds(gpu, 16, 20, tiles).unwrap();
        assert!(s.is_finite() && s > 0.0, "{tiles:?}: conv {s} s");
    }
}

#[test]
fn auto_never_takes_a_software_adapter_unless_named() {
    if std::env::var("IMITDIFF_ADAPTER").is_ok_and(|v| !v.trim().is_empty()) {
        return; // the variable names the adapter, software or not
    }
    let all = adapters();
    match Gpu::auto().unwrap() {
        AutoChoice::Gpu(gpu) => assert!(!is_software(gpu.info()), "auto took {}", gpu.describe()),
        AutoChoice::Cpu { reason } => {
            assert!(all.iter().all(is_software) || all.is_empty(), "auto passed over a hardware GPU: {reason}");
            if let Some(soft) = all.first() {
                assert!(reason.contains(&soft.name), "{reason}");
            }
        }
    }
}
