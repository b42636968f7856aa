#!/usr/bin/env python3
"""imitdiff's CPU backend beside the runtimes a team would otherwise deploy on a CPU: ONNX Runtime and OpenVINO,
with PyTorch eager as the reference, on the same random models in one run.

The models are those of bench_perception.py (the paper's perception stack at the simulation and real-world presets,
two cameras) and bench_action_head.py (the paper-sized DiT head, one control step per sampler). Each is exported to
ONNX with torch.onnx.export; ONNX Runtime (CPU execution provider, every graph optimisation) and OpenVINO (CPU
plugin, latency hint, one stream; f32, and its default precision as a second column where that differs) run the
exported graph. For the samplers, the exported network is one evaluation and the sampler loop is the reference's
own (tools/reference/action_head_ref.py) calling that runtime, so every peer runs the same steps on the same noise;
like any single-network export, it projects the memory keys and values again in every evaluation, where imitdiff's
graph computes them once per control step.

Where the CPU has AVX512-BF16, imitdiff runs a second time with its bf16 GEMMs (IMITDIFF_CPU_PRECISION=bf16), and
its ratio is taken against OpenVINO at its default precision where that is bf16; the f32 subjects are compared
with the f32 peers only.

Every peer's output is checked against PyTorch eager's (relative L2, printed in the table; the run fails above
--max-rel-l2, or --max-rel-l2-low for OpenVINO at a lower default precision). imitdiff's outputs are checked against the same reference modules by tests/perception.rs and
tests/action_head.rs. The subjects take turns: --rounds rounds, each subject once per round per workload in an
order that rotates between rounds, and every ratio is the median of the rounds' ratios (this machine is shared
and its speed drifts within minutes, so only times taken side by side compare).

Usage: python tools/bench/bench_peers.py [--workloads ...] [--rounds 3] [--reps 3] [--threads 2] [--out FILE.md]
Needs: pip install -r tools/requirements.txt (torch, onnx, onnxruntime, openvino and the reference packages).
"""
import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
import warnings

import numpy as np
import onnxruntime as ort
import openvino as ov
import torch
from safetensors.torch import save_file

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # the repository root
sys.path.insert(0, ROOT)  # for the tools.<folder>.<module> imports
from tools.bench.bench_action_head import BASE, NETS, write_nets  # noqa: E402
from tools.reference import action_head_ref as ref  # noqa: E402
from tools.reference import perception_ref  # noqa: E402

# name -> (label, what runs). Perception workloads take a preset; head workloads a sampler and its steps.
WORKLOADS = {
    "perception_simulation": ("perception, simulation (128 / 256 px, 2 cameras)", ("perception", "simulation")),
    "perception_real_world": ("perception, real_world (224 / 448 px, 2 cameras)", ("perception", "real_world")),
    "head_eval": ("action head, 1 evaluation (teacher, memory included)", ("head", "edm", 1)),
    "head_ctm1": ("action head, CTM 1 step (NFE 1)", ("head", "ctm", 1)),
    "head_edm18": ("action head, EDM Heun 18 (NFE 35)", ("head", "edm", 18)),
    "head_ddim8": ("action head, DDIM 8 (NFE 8)", ("head", "ddim", 8)),
    "head_ddpm100": ("action head, DDPM 100 (NFE 100)", ("head", "ddpm", 100)),
}
NET_OF = {"edm": "teacher", "ctm": "student", "ddim": "eps", "ddpm": "eps"}


def log(msg):
    print(msg, file=sys.stderr, flush=True)


def export(model, args, names, path):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation notice
        torch.onnx.export(model, args, path, input_names=names, output_names=["out"], opset_version=17, dynamo=False)


class Session:
    """One exported graph in one peer runtime, called like the PyTorch module it came from (torch tensors in and
    out), so the reference's sampler loops drive it unchanged."""

    def __init__(self, run, names):
        self.run, self.names = run, names

    def __call__(self, *args):
        feeds = {n: a.detach().cpu().numpy() for n, a in zip(self.names, args) if a is not None}
        return torch.from_numpy(self.run(feeds))


def open_peers(path, names, threads, ov_core, ov_default):
    so = ort.SessionOptions()
    so.intra_op_num_threads, so.inter_op_num_threads = threads, 1
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    sess = ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])
    peers = {"ONNX Runtime": Session(lambda f: sess.run(None, f)[0], names)}
    base = {"INFERENCE_NUM_THREADS": threads, "NUM_STREAMS": 1, "PERFORMANCE_HINT": "LATENCY"}
    precisions = [("OpenVINO f32", "f32")] + ([(f"OpenVINO {ov_default}", ov_default)] if ov_default != "f32" else [])
    for label, precision in precisions:
        compiled = ov_core.compile_model(path, "CPU", dict(base, INFERENCE_PRECISION_HINT=precision))
        request = compiled.create_infer_request()
        peers[label] = Session(lambda f, r=request: next(iter(r.infer(f).values())).copy(), names)
    return peers


def timed(fn, reps):
    fn()  # warm-up: first-call allocations and, for OpenVINO, its lazy kernel compilation
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


def rel_l2(got, want):
    got, want = np.asarray(got, dtype=np.float64), np.asarray(want, dtype=np.float64)
    return float(np.linalg.norm(got - want) / max(np.linalg.norm(want), 1e-30))


def perception_subjects(preset, args, tmp, ov_core, ov_default):
    """Returns {subject: (callable timing one run over reps -> median ms, output or None)} for one preset."""
    exe = os.path.join(ROOT, "target", "release", "examples", "perception_bench")
    cfg = json.loads(subprocess.run([exe, "config", preset], capture_output=True, text=True, check=True).stdout)
    torch.manual_seed(0)
    model = perception_ref.Perception(cfg).eval()
    c, s, hs = 2, cfg["vit"]["image_size"], cfg["hr_image_size"]
    inputs = (torch.randn(c, 3, s, s), torch.randn(c, 3, s, s), torch.randn(c, 3, hs, hs))
    weights, config, onnx = (os.path.join(tmp, f"{preset}.{ext}") for ext in ("safetensors", "json", "onnx"))
    save_file({k: v.detach().clone().contiguous() for k, v in model.state_dict().items()}, weights)
    with open(config, "w") as f:
        json.dump(cfg, f)
    log(f"{preset}: exporting to ONNX ...")
    export(model, inputs, ["lr", "masks", "hr"], onnx)
    peers = open_peers(onnx, ["lr", "masks", "hr"], args.threads, ov_core, ov_default)

    def imitdiff(reps, precision):
        out = subprocess.run([exe, "run", weights, config, str(c), str(reps)], capture_output=True, text=True,
                             check=True, env=dict(os.environ, IMITDIFF_CPU_PRECISION=precision))
        return json.loads(out.stdout)["median_ms"]

    subjects = {name: (lambda reps, p=precision: imitdiff(reps, p), None) for name, precision in imitdiff_subjects()}

    def eager():
        with torch.inference_mode():
            return model(*inputs)

    subjects["PyTorch eager"] = (lambda reps: timed(eager, reps), eager())
    for name, peer in peers.items():
        subjects[name] = (lambda reps, p=peer: timed(lambda: p(*inputs), reps), peer(*inputs))
    return subjects


def head_subjects(specs, args, tmp, ov_core, ov_default):
    """Returns {workload: {subject: (timer, output)}} for the head workloads, the networks exported once."""
    nets, weights, config = write_nets(tmp)
    g = torch.Generator().manual_seed(0)
    n = BASE["cameras"] * BASE["tokens_per_camera"]
    f_sem, proprio = torch.randn(1, n, BASE["feature_dim"], generator=g), torch.randn(1, BASE["proprio_dim"], generator=g)
    shape = (1, BASE["chunk_len"], BASE["action_dim"])
    noise = {k: torch.randn(steps if k == "ddpm" else 1, *shape, generator=g) for _, (_, k, steps) in specs.items()}
    peer_nets = {}
    for name in sorted({NET_OF[k] for _, (_, k, _) in specs.items()}):
        log(f"action head: exporting the {name} network to ONNX ...")
        names = ["x", "t", "f_sem", "proprio"] + (["s"] if NETS[name]["student"] else [])
        example = [torch.randn(*shape), torch.ones(1), f_sem, proprio] + ([torch.ones(1)] if NETS[name]["student"] else [])
        path = os.path.join(tmp, f"head_{name}.onnx")
        export(nets[name], tuple(example), names, path)
        peer_nets[name] = open_peers(path, names, args.threads, ov_core, ov_default)

    def sample(kind, steps, net):
        if kind in ("ddpm", "ddim"):
            return ref.sample_diffusers(kind, net, f_sem, proprio, noise[kind], steps)
        if kind == "edm":
            return ref.sample_edm(net, f_sem, proprio, noise[kind], steps)
        return ref.sample_ctm(net, f_sem, proprio, noise[kind], steps)

    exe = os.path.join(ROOT, "target", "release", "examples", "action_head_bench")
    cache = {"round": 0}  # main() sets the round

    def imitdiff(workload, reps, precision):
        # One process times every head workload of a round (each its own median over reps), so the weights load once.
        key = (cache["round"], reps, precision)
        if key not in cache:
            spec_args = [f"{k}:{s}" for _, k, s in specs.values()]
            out = subprocess.run([exe, weights, config, "cpu", str(reps), *spec_args], capture_output=True, text=True,
                                 check=True, env=dict(os.environ, IMITDIFF_CPU_PRECISION=precision))
            cache[key] = [json.loads(line)["median_ms"] for line in out.stdout.splitlines() if line.startswith("{")]
        return cache[key][list(specs).index(workload)]

    result = {}
    for workload, (_, kind, steps) in specs.items():
        net = NET_OF[kind]
        with torch.inference_mode():
            eager = lambda k=kind, s=steps, m=nets[net]: sample(k, s, m)
            subjects = {name: (lambda reps, w=workload, p=precision: imitdiff(w, reps, p), None)
                        for name, precision in imitdiff_subjects()}
            subjects["PyTorch eager"] = (lambda reps, e=eager: timed(e, reps), eager())
            for name, peer in peer_nets[net].items():
                run = lambda k=kind, s=steps, p=peer: sample(k, s, p)
                subjects[name] = (lambda reps, r=run: timed(r, reps), run())
        result[workload] = subjects
    return result, cache


def has_bf16():
    """Whether this CPU runs imitdiff's bf16 GEMMs (AVX512-BF16)."""
    try:
        with open("/proc/cpuinfo") as f:
            return any(line.startswith("flags") and "avx512_bf16" in line.split() for line in f)
    except OSError:
        return False


def imitdiff_subjects():
    """(subject, IMITDIFF_CPU_PRECISION) for each precision imitdiff runs at on this CPU."""
    return [("imitdiff CPU", "f32")] + ([("imitdiff CPU bf16", "bf16")] if has_bf16() else [])


def cpu_name():
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--workloads", nargs="+", choices=list(WORKLOADS), default=list(WORKLOADS))
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--reps", type=int, default=3, help="runs per subject per round (DDPM 100 and real-world "
                                                         "perception: max(1, reps - 1))")
    ap.add_argument("--threads", type=int, default=os.cpu_count(), help="threads for every subject")
    ap.add_argument("--max-rel-l2", type=float, default=1e-4, help="fail when a peer's output is further from "
                                                                   "PyTorch eager's than this")
    ap.add_argument("--max-rel-l2-low", type=float, default=5e-2, help="the same for OpenVINO at its default "
                                                                       "precision where that is below f32")
    ap.add_argument("--out", default=None, help="also write the table to this Markdown file")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    os.environ["RAYON_NUM_THREADS"] = str(args.threads)
    log("building the benchmark examples ...")
    subprocess.run(["cargo", "build", "--release", "--quiet", "--example", "perception_bench", "--example",
                    "action_head_bench"], cwd=ROOT, check=True)
    ov_core = ov.Core()
    ov_default = ov_core.get_property("CPU", "INFERENCE_PRECISION_HINT").get_type_name()
    tmp = tempfile.mkdtemp(prefix="imitdiff_peers_")
    workloads, head_cache = {}, {}
    for name in args.workloads:
        what = WORKLOADS[name][1]
        if what[0] == "perception":
            workloads[name] = perception_subjects(what[1], args, tmp, ov_core, ov_default)
    head_specs = {n: WORKLOADS[n][1] for n in args.workloads if WORKLOADS[n][1][0] == "head"}
    if head_specs:
        heads, head_cache = head_subjects(head_specs, args, tmp, ov_core, ov_default)
        workloads.update(heads)
    workloads = {n: workloads[n] for n in args.workloads}

    subjects = list(next(iter(workloads.values())))
    ours = [s for s in subjects if s.startswith("imitdiff")]
    low = f"OpenVINO {ov_default}" if ov_default != "f32" else None  # OpenVINO at its lower default precision
    peers = [s for s in subjects if s not in ours and s != low]  # the f32 peers
    errors = {}
    for name, subs in workloads.items():
        want = subs["PyTorch eager"][1]
        for sub, (_, out) in subs.items():
            if out is not None and sub != "PyTorch eager":
                errors[(name, sub)] = rel_l2(out, want)
    bad = {k: v for k, v in errors.items() if not v <= (args.max_rel_l2_low if k[1] == low else args.max_rel_l2)}
    times = {(n, s): [] for n in workloads for s in subjects}
    for r in range(args.rounds):
        head_cache["round"] = r  # a fresh imitdiff head process each round
        order = subjects[r % len(subjects):] + subjects[:r % len(subjects)]
        for name, subs in workloads.items():
            heavy = name in ("head_ddpm100", "perception_real_world")
            reps = max(1, args.reps - 1) if heavy else args.reps
            for sub in order:
                log(f"round {r + 1}/{args.rounds}: {name}: {sub} ...")
                times[(name, sub)].append(subs[sub][0](reps))
    med = statistics.median
    bf16 = "imitdiff CPU bf16" in ours
    extra = ([f"imitdiff bf16 / {low or 'fastest f32 peer'}"] if bf16 else []) + ["f32 peers' rel. L2"]
    extra += [f"{low} rel. L2"] if low else []
    head = ("| workload | " + " | ".join(f"{s} (ms)" for s in subjects) + " | imitdiff / fastest f32 peer | " +
            " | ".join(extra) + " |")
    lines = [head, "|---" * (len(subjects) + 2 + len(extra)) + "|"]
    for name in workloads:
        cols = [med(times[(name, s)]) for s in subjects]
        # The ratio of each round against that round's fastest peer, then the median over rounds.
        ratios, winners, low_ratios = [], [], []
        for r in range(args.rounds):
            fastest = min(peers, key=lambda s: times[(name, s)][r])
            winners.append(fastest)
            ratios.append(times[(name, "imitdiff CPU")][r] / times[(name, fastest)][r])
            if bf16:
                low_ratios.append(times[(name, "imitdiff CPU bf16")][r] / times[(name, low or fastest)][r])
        winner = max(set(winners), key=winners.count)
        err = max(errors[(name, s)] for s in peers if (name, s) in errors)
        row = f"| {WORKLOADS[name][0]} | " + " | ".join(f"{c:.1f}" for c in cols) + f" | {med(ratios):.2f} (vs {winner})"
        row += f" | {med(low_ratios):.2f}" if bf16 else ""
        row += f" | <= {err:.1e}" + (f" | {errors[(name, low)]:.1e}" if low else "") + " |"
        lines.append(row)
    lines.append("")
    bf16_note = "; imitdiff CPU bf16: its GEMMs with bf16 operands and f32 sums" if bf16 else ""
    lines.append(f"{cpu_name()}, {args.threads} threads for every subject, f32 unless named (OpenVINO's default "
                 f"precision on this CPU: {ov_default}{bf16_note}); torch {torch.__version__}, onnxruntime {ort.__version__}, openvino "
                 f"{ov.__version__.split('-')[0]}; random weights; medians over {args.rounds} rounds of {args.reps} "
                 f"runs a subject (DDPM 100 and real-world perception: {max(1, args.reps - 1)}), ratios the median of "
                 f"the rounds' ratios against the round's fastest peer; imitdiff / fastest peer < 1 means imitdiff is "
                 f"faster. Reproduce: python tools/bench/bench_peers.py --rounds {args.rounds} --reps {args.reps}")
    table = "\n".join(lines)
    print(table)
    if args.out:
        with open(args.out, "w") as f:
            f.write(table + "\n")
    if bad:
        sys.exit(f"outputs differ from PyTorch eager's beyond {args.max_rel_l2}: {bad}")


if __name__ == "__main__":
    main()
