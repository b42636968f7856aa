#!/usr/bin/env python3
"""The kernel table: every case of benches/cases on the runtime's CPU backend (examples/kernel_timing.rs) beside the
same op in PyTorch CPU, alternating in one run on the same machine, so that machine noise hits both alike.

Each round times every case once on each side (median over --seconds of repeated calls after warm-up), the two in
an order that alternates between rounds. Prints each round, then a table of the medians over rounds and the median
of the rounds' ratios (imitdiff's rate over PyTorch's; above 1 where imitdiff is faster); --json for a JSON object.
Both sides use the same number of threads (all cores; rayon's default and torch.set_num_threads).
Usage: python tools/bench/compare_kernels.py [--only conv2d] [--rounds 3] [--seconds 2] [--json]
"""
import argparse
import json
import os
import platform
import statistics
import subprocess
import time

import torch
import torch.nn.functional as F

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # the repository root


def torch_cases():
    """{family/id: (work, unit, fn)}: benches/cases' shapes under its names, f32."""
    g = torch.Generator().manual_seed(0)
    r = lambda *s: torch.randn(*s, generator=g)
    cases = {}
    for m, k, n in [(1024, 1024, 1024), (197, 768, 3072)]:
        a, b, out = r(m, k), r(k, n), torch.empty(m, n)
        cases[f"matmul/{m}x{k}x{n}"] = (2 * m * k * n, "GFLOP/s", lambda a=a, b=b, out=out: torch.mm(a, b, out=out))
    convs = [
        ("depthwise7x7_128x56x56", (1, 128, 56, 56), (128, 1, 7, 7), 1, 3, 128),
        ("depthwise7x7_512x16x16", (1, 512, 16, 16), (512, 1, 7, 7), 1, 3, 512),
        ("depthwise3x3_256x256x256", (1, 256, 256, 256), (256, 1, 3, 3), 1, 1, 256),
        ("3x3_64to64_56x56", (1, 64, 56, 56), (64, 64, 3, 3), 1, 1, 1),
        ("patchify16_3x224x224", (1, 3, 224, 224), (768, 3, 16, 16), 16, 0, 1),
    ]
    for name, xs, ws, s, p, groups in convs:
        x, w = r(*xs), r(*ws)
        ho, wo = (xs[2] + 2 * p - ws[2]) // s + 1, (xs[3] + 2 * p - ws[3]) // s + 1
        flops = 2 * xs[0] * ws[0] * ho * wo * ws[1] * ws[2] * ws[3]
        cases[f"conv2d/{name}"] = (flops, "GFLOP/s", lambda x=x, w=w, s=s, p=p, gr=groups: F.conv2d(x, w, stride=s, padding=p, groups=gr))
    for lq, lk, d, h in [(197, 197, 768, 12), (16, 394, 512, 8), (16, 129, 64, 4)]:
        q, k, v = r(1, h, lq, d // h), r(1, h, lk, d // h), r(1, h, lk, d // h)
        cases[f"attention/q{lq}_k{lk}_d{d}_h{h}"] = (
            4 * lq * lk * d, "GFLOP/s", lambda q=q, k=k, v=v: F.scaled_dot_product_attention(q, k, v, scale=0.125))
    x = r(8 * 197, 768)
    cases["layer_norm/1576x768"] = (2 * 4 * x.numel(), "GB/s", lambda x=x: F.layer_norm(x, (768,), eps=1e-5))
    return cases


def torch_rate(work, fn, seconds):
    with torch.inference_mode():
        for _ in range(3):
            fn()
        times, start = [], time.perf_counter()
        while time.perf_counter() - start < seconds or len(times) < 10:
            t0 = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t0)
    return work / statistics.median(times) / 1e9


def imitdiff_rate(exe, case, seconds):
    out = subprocess.run([exe, case, str(seconds)], capture_output=True, text=True, check=True).stdout
    return json.loads(out)["rate"]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--only", default=None, help="a family (matmul, conv2d, attention, layer_norm) or one case")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=2)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    threads = os.cpu_count()
    torch.set_num_threads(threads)
    subprocess.run(["cargo", "build", "--release", "--quiet", "--example", "kernel_timing"], cwd=ROOT, check=True)
    exe = os.path.join(ROOT, "target", "release", "examples", "kernel_timing")
    listed = subprocess.run([exe, "--list"], capture_output=True, text=True, check=True).stdout.split()
    twins = torch_cases()
    if sorted(listed) != sorted(twins):
        raise SystemExit(f"benches/cases and this script's cases differ: {sorted(set(listed) ^ set(twins))}")
    names = [n for n in listed if args.only in (None, n, n.split("/")[0])]
    ours, theirs = {n: [] for n in names}, {n: [] for n in names}
    for r in range(args.rounds):
        for name in names:
            work, unit, fn = twins[name]
            for side in (("imitdiff", "torch") if r % 2 == 0 else ("torch", "imitdiff")):
                if side == "imitdiff":
                    ours[name].append(imitdiff_rate(exe, name, args.seconds))
                else:
                    theirs[name].append(torch_rate(work, fn, args.seconds))
            print(f"round {r + 1}/{args.rounds}: {name:<36} imitdiff {ours[name][-1]:8.1f}  torch "
                  f"{theirs[name][-1]:8.1f} {unit}", flush=True)
    rows = []
    for name in names:
        ratios = [a / b for a, b in zip(ours[name], theirs[name])]
        rows.append({"case": name, "unit": twins[name][1], "imitdiff": statistics.median(ours[name]),
                     "torch": statistics.median(theirs[name]), "ratio": statistics.median(ratios),
                     "ratios": [round(x, 3) for x in ratios]})
    cpu = next((l.split(":", 1)[1].strip() for l in open("/proc/cpuinfo") if l.startswith("model name")),
               platform.processor()) if os.path.exists("/proc/cpuinfo") else platform.processor()
    meta = {"cpu": cpu, "threads": threads, "torch": torch.__version__, "rounds": args.rounds,
            "seconds": args.seconds}
    if args.json:
        print(json.dumps({**meta, "results": rows}))
        return
    print(f"\n{cpu}, {threads} threads, torch {torch.__version__}, {args.rounds} rounds; medians, ratio = median of "
          "the rounds' imitdiff / PyTorch")
    print("| case | imitdiff CPU | PyTorch CPU | imitdiff / PyTorch (rounds) |\n|---|---|---|---|")
    for row in rows:
        print(f"| {row['case']} | {row['imitdiff']:.1f} {row['unit']} | {row['torch']:.1f} {row['unit']} | "
              f"{row['ratio']:.2f} ({', '.join(f'{x:.2f}' for x in row['ratios'])}) |")


if __name__ == "__main__":
    main()
