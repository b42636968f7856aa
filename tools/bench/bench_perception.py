#!/usr/bin/env python3
"""Perception time of one control step with two cameras (frames and mask images through the ViT, high-res frames through
ConvNeXt + FPN, fusion and injection), on the runtime's CPU backend beside PyTorch CPU running the same model
(tools/reference/perception_ref.py) with the same random weights, in one run, for the paper's presets. Also prints the
planner's peak of live activation bytes, beside the growth of PyTorch's peak RSS during one forward.
The two sides alternate, --rounds times (each round: the runtime's median of --reps, then PyTorch's), and the ratio
reported is the median of the rounds' ratios: this machine is shared, and its speed drifts by tens of percent
within minutes, so only times taken side by side compare.
Usage: python tools/bench/bench_perception.py [--presets simulation real_world] [--reps 3] [--rounds 3]
"""
import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time

import torch
from safetensors.torch import save_file

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # the repository root
sys.path.insert(0, ROOT)  # for the tools.<folder>.<module> imports
from tools.reference import perception_ref  # noqa: E402



def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--presets", nargs="+", default=["simulation", "real_world"])
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--cameras", type=int, default=2)
    ap.add_argument("--keep", action="store_true",
                    help="keep each preset's weights.safetensors and config.json (the temporary folder is printed), "
                         "e.g. for IMITDIFF_PROFILE=shapes target/release/examples/perception_bench run ...")
    args = ap.parse_args()
    torch.set_num_threads(os.cpu_count())
    subprocess.run(["cargo", "build", "--release", "--quiet", "--example", "perception_bench"], cwd=ROOT, check=True)
    exe = os.path.join(ROOT, "target", "release", "examples", "perception_bench")
    rows = []
    for preset in args.presets:
        cfg = json.loads(subprocess.run([exe, "config", preset], capture_output=True, text=True, check=True).stdout)
        torch.manual_seed(0)
        model = perception_ref.Perception(cfg).eval()
        c, s, hs = args.cameras, cfg["vit"]["image_size"], cfg["hr_image_size"]
        lr, masks, hr = torch.randn(c, 3, s, s), torch.randn(c, 3, s, s), torch.randn(c, 3, hs, hs)
        # PyTorch's activation peak, approximated by how much the process's peak RSS grows during its first forward,
        # measured before anything else (saving the weights copies them) and only for the first preset of a run.
        rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
        with torch.inference_mode():
            model(lr, masks, hr)
        rss_growth = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 - rss_before
        tmp = tempfile.mkdtemp(prefix="imitdiff_perception_")
        weights, config = os.path.join(tmp, "weights.safetensors"), os.path.join(tmp, "config.json")
        save_file({k: v.detach().clone().contiguous() for k, v in model.state_dict().items()}, weights)
        with open(config, "w") as f:
            json.dump(cfg, f)
        ours_ms, theirs_ms, ratios = [], [], []
        for r in range(args.rounds):
            print(f"{preset}: round {r + 1}/{args.rounds}: timing imitdiff cpu ...", file=sys.stderr, flush=True)
            ours = json.loads(subprocess.run([exe, "run", weights, config, str(args.cameras), str(args.reps)],
                                             capture_output=True, text=True, check=True).stdout)
            print(f"{preset}: round {r + 1}/{args.rounds}: timing torch ...", file=sys.stderr, flush=True)
            with torch.inference_mode():
                times = []
                for _ in range(args.reps):
                    t0 = time.perf_counter()
                    model(lr, masks, hr)
                    times.append((time.perf_counter() - t0) * 1e3)
            ours_ms.append(ours["median_ms"])
            theirs_ms.append(statistics.median(times))
            ratios.append(ours_ms[-1] / theirs_ms[-1])
        ours["median_ms"], theirs = statistics.median(ours_ms), statistics.median(theirs_ms)
        ours["ratio"] = statistics.median(ratios)
        rows.append((preset, cfg, ours, theirs, rss_growth))
        if args.keep:
            print(f"{preset}: kept {weights} and {config}", file=sys.stderr)
        else:
            for path in (weights, config):
                os.remove(path)
    print("| preset | low-res / high-res | M | imitdiff CPU (ms) | PyTorch CPU (ms) | imitdiff / PyTorch "
          "| planner's peak live activations | PyTorch peak-RSS growth in one forward |")
    print("|---|---|---|---|---|---|---|---|")
    for preset, cfg, ours, theirs, rss in rows:
        m = cfg["hr_image_size"] // (4 << cfg["hr_level"]) // (cfg["vit"]["image_size"] // cfg["vit"]["patch_size"])
        print(f"| {preset} | {cfg['vit']['image_size']} / {cfg['hr_image_size']} | {m} | {ours['median_ms']:.0f} | "
              f"{theirs:.0f} | {ours['ratio']:.2f} | {ours['peak_live_bytes'] / 2**20:.0f} MiB | "
              f"{rss / 2**20:.0f} MiB |")
    print(f"\n{args.cameras} cameras, batch of frames + masks through one ViT pass; torch {torch.__version__}, "
          f"{torch.get_num_threads()} threads, f32, random weights; times are medians over {args.rounds} rounds of "
          f"{args.reps} runs each side, the ratio the median of the rounds' ratios.")


if __name__ == "__main__":
    main()
