#!/usr/bin/env python3
"""The segmenter's time per frame (1 and 3 box prompts) on the runtime's backends beside PyTorch CPU eager running
the same model with the same weights, in one run:
- by default MobileSAM (ultralytics' build_mobile_sam) with random weights, converted by
  tools/train/convert_mobile_sam.py, on a 640 x 480 frame, at MobileSAM's 1024 px input and smaller ones (the weights
  do not depend on the input size);
- with --config, a shipped segmenter (segmenter.json and the segmenter.safetensors beside it, run in PyTorch through
  the reference modules of tools/train/train_segmenter.py) on a --frame of its cameras' size.
Both sides do the whole step: SAM's preprocessing (resize the longest side, normalise, pad), the image encoder, the
prompt encoder and mask decoder for every box, and the masks upsampled to the frame and thresholded. The sides
alternate, --rounds times; each ratio is the median of the rounds' ratios. `gpu` in --backends is the runtime's GPU
adapter (absolute times count only on a real GPU; lavapipe's are a sanity check).
Usage: python tools/bench/bench_segmenter.py [--sizes 1024 512 256] [--objects 1 3] [--reps 3] [--rounds 3]
       python tools/bench/bench_segmenter.py --config weights/demo/segmenter.json --frame 128x128 --backends cpu gpu
--exe runs a segmenter_bench binary built elsewhere (tools/bench/gpu_check.sh's, on a machine with no Rust) instead
of building it here; --json also writes the rows and the setting to a file.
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
import torch.nn.functional as F
from safetensors.torch import load_file, save_file
from ultralytics.models.sam.build import build_mobile_sam

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # the repository root
sys.path.insert(0, ROOT)  # for the tools.<folder>.<module> imports
from tools.train.convert_mobile_sam import convert  # noqa: E402
from tools.train.train_segmenter import Sam  # noqa: E402

MEAN = torch.tensor([123.675, 116.28, 103.53]).view(3, 1, 1)
STD = torch.tensor([58.395, 57.12, 57.375]).view(3, 1, 1)


def torch_step(sam, frame, boxes, size):
    """SAM's whole step on a [3, H, W] float frame (0..255) and [N, 4] boxes in its pixels."""
    h, w = frame.shape[1:]
    scale = size / max(h, w)
    rh, rw = int(h * scale + 0.5), int(w * scale + 0.5)
    x = F.interpolate(frame[None], size=(rh, rw), mode="bilinear", align_corners=False)[0]
    x = F.pad((x - MEAN) / STD, (0, size - rw, 0, size - rh))
    embedding = sam.image_encoder(x[None])
    scaled = boxes * torch.tensor([rw / w, rh / h, rw / w, rh / h])
    sparse, dense = sam.prompt_encoder(points=None, boxes=scaled, masks=None)
    masks, iou = sam.mask_decoder.predict_masks(image_embeddings=embedding, image_pe=sam.prompt_encoder.get_dense_pe(),
                                                sparse_prompt_embeddings=sparse, dense_prompt_embeddings=dense)
    masks = F.interpolate(masks[:, :1], size=(size, size), mode="bilinear", align_corners=False)[..., :rh, :rw]
    masks = F.interpolate(masks, size=(h, w), mode="bilinear", align_corners=False)
    return masks > 0, iou[:, 0]


def resize_model(sam, size):
    sam.image_encoder.set_imgsz([size, size])
    sam.prompt_encoder.input_image_size = (size, size)
    sam.prompt_encoder.image_embedding_size = (size // 16, size // 16)


def gradient(width, height):
    """examples/segmenter_bench.rs's frame: a 640 x 480 gradient's pattern at width x height."""
    ys, xs = torch.meshgrid(torch.arange(height) * 480 // height, torch.arange(width) * 640 // width, indexing="ij")
    return torch.stack([xs // 3, ys // 2, (xs + ys) // 5]).float()


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", nargs="+", type=int, help="input sizes (default 1024 512 256; the config's own)")
    ap.add_argument("--objects", nargs="+", type=int, default=[1, 3])
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--config", help="a shipped segmenter.json (its weights beside it) instead of MobileSAM")
    ap.add_argument("--frame", default="640x480", help="WIDTHxHEIGHT of the camera frame")
    ap.add_argument("--backends", nargs="+", default=["cpu"], help="the runtime's: cpu, gpu")
    ap.add_argument("--exe", help="a built examples/segmenter_bench (default: cargo builds it here)")
    ap.add_argument("--json", help="also write the rows and the setting to this file")
    args = ap.parse_args()
    torch.set_num_threads(os.cpu_count())
    torch.manual_seed(0)
    width, height = map(int, args.frame.split("x"))
    if args.config:
        with open(args.config) as f:
            cfg = json.load(f)
        weights = os.path.join(os.path.dirname(args.config), "segmenter.safetensors")
        sam = Sam(cfg).eval()
        sam.load_state_dict({k: v.float() for k, v in load_file(weights).items()})
        config, sizes, model = args.config, args.sizes or [cfg["encoder"]["image_size"]], os.path.dirname(args.config)
    else:
        sam = build_mobile_sam().eval()
        weights = os.path.join(tempfile.mkdtemp(prefix="imitdiff_segmenter_"), "segmenter.safetensors")
        save_file(convert(sam.state_dict()), weights)
        config, sizes, model = "mobile_sam", args.sizes or [1024, 512, 256], "MobileSAM (random weights)"
    exe = args.exe
    if exe is None:
        subprocess.run(["cargo", "build", "--release", "--quiet", "--example", "segmenter_bench"], cwd=ROOT, check=True)
        exe = os.path.join(ROOT, "target", "release", "examples", "segmenter_bench")
    frame = gradient(width, height)
    rows, names = [], {}
    for size in sizes:
        resize_model(sam, size)
        ours = {(b, n): [] for b in args.backends for n in args.objects}
        theirs = {n: [] for n in args.objects}
        for r in range(args.rounds):
            for b in args.backends:
                print(f"{size} px: round {r + 1}/{args.rounds}: imitdiff {b} ...", file=sys.stderr, flush=True)
                out = subprocess.run([exe, weights, config, b, str(size), args.frame, str(args.reps),
                                      *map(str, args.objects)], capture_output=True, text=True, check=True).stdout
                for line in out.splitlines():
                    row = json.loads(line)
                    ours[(b, row["objects"])].append(row["median_ms"])
                    names[b] = row["backend"]
            print(f"{size} px: round {r + 1}/{args.rounds}: torch ...", file=sys.stderr, flush=True)
            for n in args.objects:
                boxes = torch.tensor([[40.0 * i, 30.0, 40.0 * i + 200.0, 300.0] for i in range(n)])
                boxes *= torch.tensor([width / 640, height / 480, width / 640, height / 480])
                with torch.inference_mode():
                    torch_step(sam, frame, boxes, size)
                    times = []
                    for _ in range(args.reps):
                        t0 = time.perf_counter()
                        torch_step(sam, frame, boxes, size)
                        times.append((time.perf_counter() - t0) * 1e3)
                theirs[n].append(statistics.median(times))
        for n in args.objects:
            for b in args.backends:
                ratio = statistics.median(o / t for o, t in zip(ours[(b, n)], theirs[n]))
                rows.append((size, n, b, statistics.median(ours[(b, n)]), statistics.median(theirs[n]), ratio))
    print("| input | boxes | imitdiff backend | imitdiff (ms) | PyTorch CPU eager (ms) | imitdiff / PyTorch |")
    print("|---|---|---|---|---|---|")
    for size, n, b, o, t, ratio in rows:
        print(f"| {size} px | {n} | {b} | {o:.1f} | {t:.1f} | {ratio:.2f} |")
    setting = (f"{model}; a {width} x {height} frame, the whole step each side; "
               + "; ".join(f"{b}: {name}" for b, name in names.items())
               + f"; torch {torch.__version__}, {torch.get_num_threads()} threads, f32; medians over {args.rounds} "
               f"rounds of {args.reps} runs, the ratio the median of the rounds' ratios.")
    print(f"\n{setting}")
    if args.json:
        keys = ["image_size", "objects", "backend", "imitdiff_ms", "torch_cpu_ms", "ratio"]
        with open(args.json, "w") as f:
            json.dump({"setting": setting, "backends": names, "rows": [dict(zip(keys, r)) for r in rows]}, f, indent=1)


if __name__ == "__main__":
    main()
