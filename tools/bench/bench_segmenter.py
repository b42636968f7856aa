#!/usr/bin/env python3
"""The segmenter's time per frame (a 640 x 480 camera frame, 1 and 3 box prompts) on the runtime's CPU backend beside
PyTorch CPU eager running MobileSAM (ultralytics' build_mobile_sam) with the same random weights, converted by
tools/train/convert_mobile_sam.py, in one run. Both sides do the whole step: SAM's preprocessing (resize the longest
side, normalise, pad), the image encoder, the prompt encoder and mask decoder for every box, and the masks upsampled
to the frame and thresholded. The input size is MobileSAM's 1024 px and smaller ones (the weights do not depend on
it). The sides alternate, --rounds times; each ratio is the median of the rounds' ratios.
Usage: python tools/bench/bench_segmenter.py [--sizes 1024 512 256] [--objects 1 3] [--reps 3] [--rounds 3]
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
from safetensors.torch import save_file
from ultralytics.models.sam.build import build_mobile_sam

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # the repository root
sys.path.insert(0, ROOT)  # for the tools.<folder>.<module> imports
from tools.train.convert_mobile_sam import convert  # noqa: E402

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


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", nargs="+", type=int, default=[1024, 512, 256])
    ap.add_argument("--objects", nargs="+", type=int, default=[1, 3])
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    torch.set_num_threads(os.cpu_count())
    torch.manual_seed(0)
    sam = build_mobile_sam().eval()
    tmp = tempfile.mkdtemp(prefix="imitdiff_segmenter_")
    weights = os.path.join(tmp, "segmenter.safetensors")
    save_file(convert(sam.state_dict()), weights)
    subprocess.run(["cargo", "build", "--release", "--quiet", "--example", "segmenter_bench"], cwd=ROOT, check=True)
    exe = os.path.join(ROOT, "target", "release", "examples", "segmenter_bench")
    ys, xs = torch.meshgrid(torch.arange(480.0), torch.arange(640.0), indexing="ij")
    frame = torch.stack([xs / 3, ys / 2, (xs + ys) / 5]).floor()  # the example's frame
    rows = []
    for size in args.sizes:
        resize_model(sam, size)
        ours, theirs = {n: [] for n in args.objects}, {n: [] for n in args.objects}
        for r in range(args.rounds):
            print(f"{size} px: round {r + 1}/{args.rounds}: imitdiff ...", file=sys.stderr, flush=True)
            out = subprocess.run([exe, weights, "cpu", str(size), str(args.reps), *map(str, args.objects)],
                                 capture_output=True, text=True, check=True).stdout
            for line in out.splitlines():
                row = json.loads(line)
                ours[row["objects"]].append(row["median_ms"])
                backend = row["backend"]
            print(f"{size} px: round {r + 1}/{args.rounds}: torch ...", file=sys.stderr, flush=True)
            for n in args.objects:
                boxes = torch.tensor([[40.0 * i, 30.0, 40.0 * i + 200.0, 300.0] for i in range(n)])
                with torch.inference_mode():
                    torch_step(sam, frame, boxes, size)
                    times = []
                    for _ in range(args.reps):
                        t0 = time.perf_counter()
                        torch_step(sam, frame, boxes, size)
                        times.append((time.perf_counter() - t0) * 1e3)
                theirs[n].append(statistics.median(times))
        for n in args.objects:
            ratio = statistics.median(o / t for o, t in zip(ours[n], theirs[n]))
            rows.append((size, n, statistics.median(ours[n]), statistics.median(theirs[n]), ratio))
    print("| input | boxes | imitdiff CPU (ms) | PyTorch CPU eager (ms) | imitdiff / PyTorch |")
    print("|---|---|---|---|---|")
    for size, n, o, t, ratio in rows:
        print(f"| {size} px | {n} | {o:.0f} | {t:.0f} | {ratio:.2f} |")
    print(f"\nA 640 x 480 frame, the whole step each side; {backend}; torch {torch.__version__}, "
          f"{torch.get_num_threads()} threads, f32, random weights; medians over {args.rounds} rounds of {args.reps} "
          f"runs, the ratio the median of the rounds' ratios.")


if __name__ == "__main__":
    main()
