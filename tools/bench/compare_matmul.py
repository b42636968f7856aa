#!/usr/bin/env python3
"""Side-by-side f32 matmul throughput: the runtime's CPU backend (examples/matmul_timing.rs) against PyTorch CPU,
alternating rounds in one run on the same machine, so that machine noise hits both alike.

Prints each round and the ratio of the medians (runtime / PyTorch throughput).
Usage: python tools/bench/compare_matmul.py [--size 1024] [--rounds 5] [--seconds 2]
"""
import argparse
import json
import os
import statistics
import subprocess
import time

import torch

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # the repository root


def torch_gflops(n, seconds):
    torch.set_num_threads(os.cpu_count())
    a, b = torch.randn(n, n), torch.randn(n, n)
    out = torch.empty(n, n)
    for _ in range(3):
        torch.mm(a, b, out=out)
    times, start = [], time.perf_counter()
    while time.perf_counter() - start < seconds or len(times) < 10:
        t0 = time.perf_counter()
        torch.mm(a, b, out=out)
        times.append(time.perf_counter() - t0)
    return 2 * n**3 / statistics.median(times) / 1e9


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", type=int, default=1024)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--seconds", type=int, default=2)
    args = ap.parse_args()
    subprocess.run(["cargo", "build", "--release", "--quiet", "--example", "matmul_timing"], cwd=ROOT, check=True)
    exe = os.path.join(ROOT, "target", "release", "examples", "matmul_timing")
    ours, theirs = [], []
    for r in range(args.rounds):
        n = args.size
        line = subprocess.run([exe, str(n), str(n), str(n), str(args.seconds)], capture_output=True, text=True, check=True).stdout
        ours.append(json.loads(line)["gflops"])
        theirs.append(torch_gflops(n, args.seconds))
        print(f"round {r + 1}/{args.rounds}: imitdiff cpu {ours[-1]:7.1f} GFLOP/s   torch {theirs[-1]:7.1f} GFLOP/s", flush=True)
    ratio = statistics.median(ours) / statistics.median(theirs)
    print(f"median: imitdiff {statistics.median(ours):.1f} GFLOP/s, torch {torch.__version__} {statistics.median(theirs):.1f} "
          f"GFLOP/s, ratio {ratio:.2f} ({os.cpu_count()} threads, {args.size}^3 f32)")


if __name__ == "__main__":
    main()
