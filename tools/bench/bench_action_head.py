#!/usr/bin/env python3
"""The action-head table of the paper ("Benchmarking of Perception Stack and Action Head"), measured in one run:
for DDPM (100 steps), DDIM (8), EDM Heun (18 steps, 35 evaluations) and CTM (1 step), the network evaluations and
the time of one control step's action head on the runtime's CPU backend (and, with --gpu, its GPU backend), beside
PyTorch CPU eager running the same head with the same weights and steps (tools/reference/action_head_ref.py).

The head is the paper-sized decoder of ../shared/PLATFORM.md: 8 blocks, width 512, 8 heads, a 16 x 7 action chunk,
memory of 2 cameras x 196 F_sem tokens (768-d) + proprio + time = 394 tokens. Weights are random (PyTorch's init).
The two sides alternate, --rounds times (each round: every sampler on the runtime, then in PyTorch), and each
ratio reported is the median of the rounds' ratios: this machine is shared, and its speed drifts by tens of percent
within minutes, so only times taken side by side compare.
Usage: python tools/bench/bench_action_head.py [--gpu] [--reps 5] [--rounds 3] [--out results.md]
"""
import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

import torch
from safetensors.torch import save_file

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # the repository root
sys.path.insert(0, ROOT)  # for the tools.<folder>.<module> imports
from tools.reference import action_head_ref as ref  # noqa: E402

BASE = dict(width=512, depth=8, heads=8, mlp_ratio=4, chunk_len=16, action_dim=7, cameras=2, tokens_per_camera=196,
            feature_dim=768, proprio_dim=9, time_embed_dim=256)
NETS = {"teacher": dict(BASE, time_input_scale=1000.0, student=False),
        "student": dict(BASE, time_input_scale=1000.0, student=True),
        "eps": dict(BASE, time_input_scale=1.0, student=False)}
SAMPLERS = [("ddpm", 100, "DDPM"), ("ddim", 8, "DDIM"), ("edm", 18, "EDM (Heun)"), ("ctm", 1, "CTM")]
NFE = {"ddpm": lambda s: s, "ddim": lambda s: s, "edm": lambda s: 2 * s - 1, "ctm": lambda s: s}


def own_layer_weights(net):
    """nn.TransformerDecoder deep-copies one layer, so every layer starts with the same weights. A trained network's
    layers differ, and a runtime that finds them equal may share them: ONNX Runtime and OpenVINO merge the equal
    initializers and then the equal memory projections, so with cloned layers they project the memory once per
    evaluation instead of once per layer, and stream one layer's weights from cache instead of eight from memory.
    Each layer is drawn again by its modules' own reset_parameters, as PyTorch initialises them."""
    for layer in net.decoder.layers:
        for m in layer.modules():
            reset = getattr(m, "_reset_parameters", None) or getattr(m, "reset_parameters", None)
            if reset is not None and m is not layer:
                reset()


def write_nets(folder):
    """The three networks (seeded), and their weights and configs written into `folder` for the runtime's example:
    returns (nets, weights path, config path)."""
    torch.manual_seed(0)
    nets, tensors = {}, {}
    for name, cfg in NETS.items():
        nets[name] = ref.ActionHead(cfg).eval()
        own_layer_weights(nets[name])
        tensors.update({f"{name}.{k}": v.detach().clone().contiguous() for k, v in nets[name].state_dict().items()})
    weights, config = os.path.join(folder, "weights.safetensors"), os.path.join(folder, "config.json")
    save_file(tensors, weights)
    with open(config, "w") as f:
        json.dump(NETS, f)
    return nets, weights, config


def torch_ms(kind, steps, nets, reps):
    g = torch.Generator().manual_seed(0)
    n = BASE["cameras"] * BASE["tokens_per_camera"]
    f_sem, proprio = torch.randn(1, n, BASE["feature_dim"], generator=g), torch.randn(1, BASE["proprio_dim"], generator=g)
    shape = (1, BASE["chunk_len"], BASE["action_dim"])
    k = {"ddpm": steps, "ddim": 1, "edm": 1, "ctm": 1}[kind]
    noise = torch.randn(k, *shape, generator=g)
    run = {
        "ddpm": lambda: ref.sample_diffusers("ddpm", nets["eps"], f_sem, proprio, noise, steps),
        "ddim": lambda: ref.sample_diffusers("ddim", nets["eps"], f_sem, proprio, noise, steps),
        "edm": lambda: ref.sample_edm(nets["teacher"], f_sem, proprio, noise, steps),
        "ctm": lambda: ref.sample_ctm(nets["student"], f_sem, proprio, noise, steps),
    }[kind]
    with torch.inference_mode():
        run()
        times = []
        for _ in range(reps):
            t0 = time.perf_counter()
            run()
            times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--gpu", action="store_true", help="also time the GPU backend (slow on lavapipe)")
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--out", default=None, help="also write the table to this Markdown file")
    args = ap.parse_args()
    torch.set_num_threads(os.cpu_count())
    tmp = tempfile.mkdtemp(prefix="imitdiff_bench_")
    nets, weights, config = write_nets(tmp)
    print("building the benchmark example ...", file=sys.stderr, flush=True)
    subprocess.run(["cargo", "build", "--release", "--quiet", "--example", "action_head_bench"], cwd=ROOT, check=True)
    exe = os.path.join(ROOT, "target", "release", "examples", "action_head_bench")
    specs = [f"{k}:{s}" for k, s, _ in SAMPLERS]

    def rust(backend, reps):
        print(f"timing imitdiff {backend} ...", file=sys.stderr, flush=True)
        out = subprocess.run([exe, weights, config, backend, str(reps), *specs], capture_output=True, text=True, check=True)
        rows = [json.loads(line) for line in out.stdout.splitlines() if line.startswith("{")]
        return {r["sampler"].split("_")[0]: r for r in rows}, (rows[0]["backend"] if rows else backend)

    gpu, gpu_name = rust("gpu", max(1, args.reps // 3)) if args.gpu else ({}, None)
    rounds = []
    for r in range(args.rounds):
        print(f"round {r + 1}/{args.rounds}", file=sys.stderr, flush=True)
        cpu, cpu_name = rust("cpu", args.reps)
        theirs = {}
        for kind, steps, _ in SAMPLERS:
            print(f"timing torch eager {kind} ...", file=sys.stderr, flush=True)
            theirs[kind] = torch_ms(kind, steps, nets, args.reps if kind != "ddpm" else max(1, args.reps // 2))
        rounds.append(({k: v["median_ms"] for k, v in cpu.items()}, theirs))
    med = statistics.median
    ours = {k: med(r[0][k] for r in rounds) for k, _, _ in SAMPLERS}
    theirs = {k: med(r[1][k] for r in rounds) for k, _, _ in SAMPLERS}
    speedup = {k: med(r[1][k] / r[0][k] for r in rounds) for k, _, _ in SAMPLERS}
    ctm_ours = med(r[0]["edm"] / r[0]["ctm"] for r in rounds)
    ctm_theirs = med(r[1]["edm"] / r[1]["ctm"] for r in rounds)
    head = "| sampler | steps | NFE | imitdiff CPU (ms) | PyTorch CPU eager (ms) | speed-up |"
    sep = "|---|---|---|---|---|---|"
    if gpu:
        head += f" imitdiff GPU, {gpu_name} (ms) |"
        sep += "---|"
    lines = [head, sep]
    for kind, steps, label in SAMPLERS:
        row = f"| {label} | {steps} | {NFE[kind](steps)} | {ours[kind]:.1f} | {theirs[kind]:.1f} | {speedup[kind]:.1f}x |"
        if gpu:
            row += f" {gpu[kind]['median_ms']:.1f} |"
        lines.append(row)
    lines.append("")
    lines.append(f"CTM vs EDM teacher on the CPU backend: {ctm_ours:.1f}x faster; PyTorch eager: {ctm_theirs:.1f}x. "
                 f"Backend: {cpu_name}; torch {torch.__version__}, {torch.get_num_threads()} threads, batch 1, f32; "
                 f"medians over {args.rounds} rounds of {args.reps} runs each side (DDPM in PyTorch: "
                 f"{max(1, args.reps // 2)}), each ratio the median of the rounds' ratios.")
    if gpu:
        lines.append(f"CTM vs EDM on the GPU backend: {gpu['edm']['median_ms'] / gpu['ctm']['median_ms']:.1f}x.")
    table = "\n".join(lines)
    print(table)
    if args.out:
        with open(args.out, "w") as f:
            f.write(table + "\n")


if __name__ == "__main__":
    main()
