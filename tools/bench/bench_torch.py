#!/usr/bin/env python3
"""Times, in PyTorch on the CPU, the shapes that benches/kernels.rs times on the runtime's CPU backend.

Same shapes, float32, the same number of threads as the Rust side uses (all cores by default), median of
repeated runs after warm-up. Prints a table, or JSON with --json.
Usage: python tools/bench/bench_torch.py [--threads N] [--only matmul] [--json]
"""
import argparse
import json
import os
import statistics
import time

import torch
import torch.nn.functional as F


def median_seconds(fn, min_time=2.0, warmup=3):
    for _ in range(warmup):
        fn()
    times = []
    start = time.perf_counter()
    while time.perf_counter() - start < min_time or len(times) < 10:
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def cases():
    g = torch.Generator().manual_seed(0)
    r = lambda *s: torch.randn(*s, generator=g)
    for m, k, n in [(1024, 1024, 1024), (197, 768, 3072)]:
        a, b = r(m, k), r(k, n)
        out = torch.empty(m, n)
        yield "matmul", f"{m}x{k}x{n}", 2 * m * k * n, "flop", lambda a=a, b=b, out=out: torch.mm(a, b, out=out)
    convs = [
        ("depthwise7x7_128x56x56", (1, 128, 56, 56), (128, 1, 7, 7), 1, 3, 128),
        ("3x3_64to64_56x56", (1, 64, 56, 56), (64, 64, 3, 3), 1, 1, 1),
        ("patchify16_3x224x224", (1, 3, 224, 224), (768, 3, 16, 16), 16, 0, 1),
    ]
    for name, xs, ws, s, p, groups in convs:
        x, w = r(*xs), r(*ws)
        ho, wo = (xs[2] + 2 * p - ws[2]) // s + 1, (xs[3] + 2 * p - ws[3]) // s + 1
        flops = 2 * xs[0] * ws[0] * ho * wo * ws[1] * ws[2] * ws[3]
        yield "conv2d", name, flops, "flop", lambda x=x, w=w, s=s, p=p, gr=groups: F.conv2d(x, w, stride=s, padding=p, groups=gr)
    for lq, lk, d, h in [(197, 197, 768, 12), (16, 394, 512, 8)]:
        q, k, v = r(1, h, lq, d // h), r(1, h, lk, d // h), r(1, h, lk, d // h)
        yield "attention", f"q{lq}_k{lk}_d{d}_h{h}", 4 * lq * lk * d, "flop", lambda q=q, k=k, v=v: F.scaled_dot_product_attention(q, k, v, scale=0.125)
    x = r(8 * 197, 768)
    yield "layer_norm", "1576x768", 2 * 4 * x.numel(), "byte", lambda x=x: F.layer_norm(x, (768,), eps=1e-5)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=os.cpu_count())
    ap.add_argument("--only", default=None, help="family name: matmul, conv2d, attention, layer_norm")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    rows = []
    with torch.inference_mode():
        for family, name, work, unit, fn in cases():
            if args.only and family != args.only:
                continue
            sec = median_seconds(fn)
            rate = work / sec / 1e9
            rows.append({"family": family, "shape": name, "median_ms": sec * 1e3, "rate": rate,
                         "unit": "GFLOP/s" if unit == "flop" else "GB/s"})
            if not args.json:
                print(f"torch cpu/{family}/{name:<28} {sec * 1e3:9.3f} ms  {rate:8.1f} {rows[-1]['unit']}", flush=True)
    if args.json:
        print(json.dumps({"torch": torch.__version__, "threads": args.threads, "results": rows}))


if __name__ == "__main__":
    main()
