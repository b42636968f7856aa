#!/usr/bin/env python3
"""PyTorch eager time of one control step of a policy directory, on CUDA or the CPU: the reference models
(tools/reference/perception_ref.py, tools/reference/action_head_ref.py) with the directory's own weights, on inputs of
its shapes. The same stages and samplers as `imitdiff bench --json` (perception of one observation, all cameras, frames
and mask images together; the action head with CTM 1, EDM Heun 18, DDIM 8 and DDPM 100), so the two compare row by row.
Times are medians of --iters runs after --warmup, each synchronised with the device.
Usage: python tools/bench/bench_policy_torch.py POLICY_DIR [--device cuda] [--iters 10] [--warmup 3] [--out FILE.json]
"""
import argparse
import json
import os
import statistics
import sys
import time

import torch

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # the repository root
sys.path.insert(0, ROOT)  # for the tools.<folder>.<module> imports
from tools.reference import action_head_ref as ref  # noqa: E402
from tools.reference.make_policy import load_policy  # noqa: E402

SAMPLERS = [("ctm", 1), ("edm", 18), ("ddim", 8), ("ddpm", 100)]


def timed(fn, device, iters, warmup):
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    with torch.inference_mode():
        for _ in range(warmup):
            fn()
        sync()
        times = []
        for _ in range(iters):
            t0 = time.perf_counter()
            fn()
            sync()
            times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("policy")
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--iters", type=int, default=10)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--out")
    args = ap.parse_args()
    device = torch.device(args.device)
    cfg, nets = load_policy(args.policy)
    nets = {k: v.to(device) for k, v in nets.items()}
    p, h = cfg["perception"], cfg["action_head"]
    cams, lr, hr = len(cfg["cameras"]), p["vit"]["image_size"], p["hr_image_size"]
    g = torch.Generator().manual_seed(0)
    frames, masks = torch.randn(cams, 3, lr, lr, generator=g), torch.randn(cams, 3, lr, lr, generator=g)
    hr_frames = torch.randn(cams, 3, hr, hr, generator=g)
    frames, masks, hr_frames = frames.to(device), masks.to(device), hr_frames.to(device)
    n = h["cameras"] * h["tokens_per_camera"]
    f_sem = torch.randn(1, n, h["feature_dim"], generator=g).to(device)
    proprio = torch.randn(1, h["proprio_dim"], generator=g).to(device)
    shape = (1, h["chunk_len"], h["action_dim"])

    stages = {"perception": timed(lambda: nets["perception"](frames, masks, hr_frames), device, args.iters,
                                  args.warmup)}
    print(f"perception: {stages['perception']:.3f} ms", file=sys.stderr, flush=True)
    samplers = []
    for kind, steps in SAMPLERS:
        slices = steps if kind == "ddpm" else 1
        noise = torch.randn(slices, *shape, generator=g).to(device)
        run = {
            "ctm": lambda: ref.sample_ctm(nets["action_head"], f_sem, proprio, noise, steps),
            "edm": lambda: ref.sample_edm(nets["teacher"], f_sem, proprio, noise, steps),
            "ddim": lambda: ref.sample_diffusers("ddim", nets["teacher"], f_sem, proprio, noise, steps),
            "ddpm": lambda: ref.sample_diffusers("ddpm", nets["teacher"], f_sem, proprio, noise, steps),
        }[kind]
        # DDPM's 100 steps take long on a CPU: fewer runs there.
        iters = args.iters if kind != "ddpm" or device.type == "cuda" else max(1, args.iters // 5)
        ms = timed(run, device, iters, min(args.warmup, 1) if kind == "ddpm" else args.warmup)
        print(f"{kind} {steps}: {ms:.3f} ms", file=sys.stderr, flush=True)
        samplers.append({"name": kind, "steps": steps, "median_ms": ms})
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu"
    report = {"policy": args.policy, "device": name, "torch": torch.__version__, "iters": args.iters,
              "stages": stages, "samplers": samplers}
    text = json.dumps(report, indent=2)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
