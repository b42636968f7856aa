//! Planner properties on seeded random graphs: no two tensors that are live at the same step share bytes, every
//! placement is aligned and inside its slab and the binding limit, and the arena never exceeds the sum of all
//! tensors (nor undercuts the peak of live bytes). A small binding limit forces several slabs, and the GPU must
//! still compute the same as the CPU across them.

mod common;

use imitdiff::graph::planner::{plan, PlanLimits};
use imitdiff::graph::{Graph, TensorId};
use imitdiff::tensor::{nmse, Rng, Tensor};
use imitdiff::{CpuExecutable, Error, Executable, GpuOptions};

/// A random DAG of elementwise, matmul, reshape, concat and slice ops over a few widths.
fn random_graph(seed: u64) -> (Graph, Vec<Tensor>) {
    let mut rng = Rng::new(seed);
    let mut g = Graph::new();
    let rows = 3 + (rng.next_u64() % 20) as usize;
    let mut live: Vec<TensorId> = Vec::new();
    let mut inputs = Vec::new();
    for i in 0..2 {
        let cols = 4 + (rng.next_u64() % 60) as usize;
        live.push(g.input(&format!("x{i}"), [rows, cols]).unwrap());
        inputs.push(Tensor::randn([rows, cols], 1.0, &mut rng));
    }
    let steps = 10 + (rng.next_u64() % 30) as usize;
    for s in 0..steps {
        let pick = |rng: &mut Rng, live: &Vec<TensorId>| live[(rng.next_u64() % live.len() as u64) as usize];
        let a = pick(&mut rng, &live);
        let cols = g.shape(a).dims()[1];
        let t = match rng.next_u64() % 6 {
            0 => g.scale(a, 0.5).unwrap(),
            1 => {
                let n = 1 + (rng.next_u64() % 70) as usize;
                let w = g.weight(&format!("w{s}"), Tensor::randn([n, cols], 0.3, &mut rng)).unwrap();
                g.linear(a, w, None, None).unwrap()
            }
            2 => {
                let b = pick(&mut rng, &live);
                if g.shape(b) == g.shape(a) {
                    g.add(a, b).unwrap()
                } else {
                    g.unary(a, imitdiff::Activation::Silu).unwrap()
                }
            }
            3 => {
                let b = pick(&mut rng, &live);
                g.concat(&[a, b], 1).unwrap()
            }
            4 if cols > 1 => g.slice(a, 1, 1, cols).unwrap(),
            _ => {
                let r = g.reshape(a, [rows * cols]).unwrap();
                g.reshape(r, [rows, cols]).unwrap()
            }
        };
        live.push(t);
        // Let early tensors die so that storage gets reused.
        if live.len() > 4 && rng.next_u64() % 2 == 0 {
            live.remove(0);
        }
    }
    let out = *live.last().unwrap();
    g.output(out);
    if live.len() > 2 {
        g.output(live[live.len() / 2]);
    }
    (g, inputs)
}

fn check_plan(g: &Graph, limits: PlanLimits) {
    let p = plan(g, limits).unwrap();
    let placed: Vec<usize> = (0..g.tensors.len()).filter(|&t| p.placement[t].is_some()).collect();
    for &a in &placed {
        let pa = p.placement[a].unwrap();
        assert_eq!(pa.offset % limits.offset_alignment, 0, "misaligned {}", g.tensors[a].name);
        assert!(pa.offset + pa.bytes <= p.slab_bytes[pa.slab], "{} overruns its slab", g.tensors[a].name);
        assert!(pa.offset + pa.bytes <= limits.max_binding_bytes, "{} exceeds the binding limit", g.tensors[a].name);
        let (a0, a1) = p.lifetime[a].unwrap();
        for &b in &placed {
            if a >= b {
                continue;
            }
            let pb = p.placement[b].unwrap();
            if pa == pb {
                continue; // a view and its source
            }
            let (b0, b1) = p.lifetime[b].unwrap();
            let live_together = a0 <= b1 && b0 <= a1;
            let overlap = pa.slab == pb.slab && pa.offset < pb.offset + pb.bytes && pb.offset < pa.offset + pa.bytes;
            assert!(
                !(live_together && overlap),
                "{} and {} are live together and share bytes",
                g.tensors[a].name,
                g.tensors[b].name
            );
        }
    }
    assert!(
        p.arena_bytes <= p.total_bytes + 256 * placed.len() as u64,
        "arena {} > total {}",
        p.arena_bytes,
        p.total_bytes
    );
    assert!(p.peak_live_bytes <= p.arena_bytes, "peak {} > arena {}", p.peak_live_bytes, p.arena_bytes);
}

#[test]
fn random_graphs_never_share_live_bytes() {
    let mut reused = 0;
    for seed in 0..200 {
        let (g, _) = random_graph(seed);
        check_plan(&g, PlanLimits { max_binding_bytes: 128 << 20, offset_alignment: 256, elem_bytes: 4 });
        // A limit just above the largest tensor forces several slabs.
        let largest = g.tensors.iter().map(|t| t.shape.bytes()).max().unwrap();
        check_plan(&g, PlanLimits { max_binding_bytes: largest.max(4096), offset_alignment: 64, elem_bytes: 4 });
        let p = plan(&g, PlanLimits::default()).unwrap();
        if p.arena_bytes < p.total_bytes {
            reused += 1;
        }
    }
    // The planner is worth having only if it reuses memory on most graphs.
    assert!(reused > 150, "storage was reused in only {reused} of 200 graphs");
}

#[test]
fn a_tensor_larger_than_the_binding_limit_is_refused_at_plan_time() {
    let mut g = Graph::new();
    let x = g.input("x", [64, 64]).unwrap();
    let y = g.scale(x, 2.0).unwrap();
    g.output(y);
    let err = plan(&g, PlanLimits { max_binding_bytes: 8192, offset_alignment: 256, elem_bytes: 4 }).unwrap_err();
    match err {
        Error::Plan { tensor, msg } => {
            assert_eq!(tensor, "x");
            assert!(msg.contains("16384") && msg.contains("8192"), "{msg}");
        }
        e => panic!("wrong error {e}"),
    }
}

#[test]
fn gpu_runs_plans_split_over_several_slabs() {
    let Some(gpu) = common::gpu() else { return };
    let mut slabs_seen = 0;
    for seed in 0..12 {
        let (g, inputs) = random_graph(1000 + seed);
        let want = CpuExecutable::new(g.clone()).unwrap().run(&inputs).unwrap();
        let options = GpuOptions { poison: true, max_binding_bytes: Some(16 << 10), ..Default::default() };
        let mut exe = match gpu.load(g, options) {
            Ok(e) => e,
            Err(Error::Plan { .. }) => continue, // a tensor above 16 KiB: refused, as it should be
            Err(e) => panic!("{e}"),
        };
        slabs_seen = slabs_seen.max(exe.plan().slab_bytes.len());
        let got = exe.run(&inputs).unwrap();
        for (g, w) in got.iter().zip(&want) {
            assert!(nmse(&g.data, &w.data) < 1e-9, "seed {seed}: nmse {}", nmse(&g.data, &w.data));
        }
    }
    assert!(slabs_seen > 1, "no graph needed more than one slab");
}
