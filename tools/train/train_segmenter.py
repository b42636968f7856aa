#!/usr/bin/env python3
"""Trains a small box-prompted segmenter of MobileSAM's architecture on Meta-World frames and their ground-truth
masks, for the policies' directories (segmenter.json + segmenter.safetensors).

The model is the reference code itself: ultralytics' TinyViT (ultralytics/models/sam/modules/tiny_encoder.py) as the
image encoder, segment_anything's PromptEncoder, MaskDecoder and TwoWayTransformer, under the official checkpoint's
key names, so tools/train/convert_mobile_sam.py's `convert` writes the weight file and the runtime loads it like the
published model. It is trained from scratch (no weights can be downloaded here) at the SMALL preset below.

Data: tools/sim/collect_demos.py's files (both cameras, every level found under --data). A sample is one frame of
one camera, one task object whose ground-truth mask has at least MIN_PIXELS pixels, and a box prompt made from the
ground truth as a detector or the runtime's tracker would give it:
- detector: the object's bounding box with every side moved by N(0, 0.06 x the box's side) (tools/sim/detector.py);
- tracker: the bounding box of the same object 1 to 8 steps earlier in the episode (the object or the wrist camera
  has moved since), widened by the tracker's margin (0.1 of its side on every side) -- what Tracker prompts with;
- with --point-share, that share of the detector's prompts is one foreground point instead (a pixel of the object
  drawn at random, as an operator's click), SAM's point prompt with its padding point.
Frames are flipped left-right at random, and their brightness and contrast jittered by up to 10%.
With --start-share, that share of every batch is drawn from the first --start-steps steps of the episodes: the
frames where a policy is prompted by the detector and tracking begins, which decide an episode (on the wrist camera
they show the objects cut by the frame's edge, their boxes nearly one inside the other), and which a uniform draw
visits too rarely. --init starts from another run's checkpoint (its weights; a fresh optimiser and schedule), so a
trained segmenter can be fine-tuned that way.

Loss, on the single-mask output (mask token 0, the one the runtime's Segmenter reads), computed at the frame's
resolution after the runtime's postprocessing (low-res logits bilinear to the input size, then to the frame):
binary cross-entropy + dice, plus the IoU head's squared error against the mask's actual IoU (SAM's recipe, with
BCE in place of its focal term). The three multimask outputs are not trained and not used.

Usage: python tools/train/train_segmenter.py --data data/seg_train --out runs/segmenter [--steps 3000]
       [--batch 16] [--lr 1e-3] [--threads 2] [--seed 0] [--init runs/other/checkpoint.pt]
       [--start-share 0.5 --start-steps 16] [--point-share 0.25]
Writes <out>/segmenter.json, <out>/segmenter.safetensors (float16) and <out>/train.json (loss curve, timing),
and a checkpoint every --save-every steps (<out>/checkpoint.pt; a rerun resumes from it).
"""
import argparse
import glob
import json
import math
import os
import sys
import time

import numpy as np
import torch
import torch.nn.functional as F
from safetensors.torch import save_file
from segment_anything.modeling import MaskDecoder, PromptEncoder, TwoWayTransformer
from torch import nn
from ultralytics.models.sam.modules.tiny_encoder import TinyViT

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, ROOT)
from tools.sim.detector import MIN_PIXELS, bounding_box, click, jittered  # noqa: E402
from tools.train.convert_mobile_sam import convert  # noqa: E402

# The shipped preset (SegmenterConfig in src/segment/mod.rs). Input 256 px (the 128-px cameras upsampled 2x) gives a
# 16 x 16 image embedding and 64 x 64 low-resolution masks. TinyViT's last merge keeps the map (stride 1) only when
# the last stage is 320 wide, so that width stays; the neck's 256 is fixed by TinyViT and the decoder follows it.
SMALL = {
    "encoder": {"image_size": 256, "embed_dims": [32, 64, 96, 320], "depths": [1, 1, 2, 1],
                "num_heads": [1, 2, 3, 10], "window_sizes": [7, 7, 14, 7], "mlp_ratio": 2.0,
                "mbconv_expand_ratio": 4.0},
    "decoder": {"embed_dim": 256, "image_size": 256, "embedding_side": 16, "depth": 2, "heads": 8, "mlp_dim": 512,
                "iou_head_hidden": 128},
    "tracking": {"box_margin": 0.1, "min_iou": 0.5, "hold_steps": 3, "grow_masks": 3},
}
PIXEL_MEAN = torch.tensor([123.675, 116.28, 103.53]).view(1, 3, 1, 1)
PIXEL_STD = torch.tensor([58.395, 57.12, 57.375]).view(1, 3, 1, 1)
CAMERAS = ("front", "wrist")


class Sam(nn.Module):
    """MobileSAM's three parts under the checkpoint's names, with a forward batched over (image, box) pairs."""

    def __init__(self, cfg):
        super().__init__()
        e, d = cfg["encoder"], cfg["decoder"]
        self.image_encoder = TinyViT(img_size=e["image_size"], in_chans=3, num_classes=0, embed_dims=e["embed_dims"],
                                     depths=e["depths"], num_heads=e["num_heads"], window_sizes=e["window_sizes"],
                                     mlp_ratio=e["mlp_ratio"], drop_rate=0.0, drop_path_rate=0.0,
                                     mbconv_expand_ratio=e["mbconv_expand_ratio"], local_conv_size=3)
        side, size = d["embedding_side"], d["image_size"]
        self.prompt_encoder = PromptEncoder(embed_dim=d["embed_dim"], image_embedding_size=(side, side),
                                            input_image_size=(size, size), mask_in_chans=16)
        self.mask_decoder = MaskDecoder(num_multimask_outputs=3, transformer_dim=d["embed_dim"], iou_head_depth=3,
                                        iou_head_hidden_dim=d["iou_head_hidden"],
                                        transformer=TwoWayTransformer(depth=d["depth"], embedding_dim=d["embed_dim"],
                                                                      mlp_dim=d["mlp_dim"], num_heads=d["heads"]))

    def forward(self, images, boxes, is_point=None):
        """images [B, 3, S, S] normalised, boxes [B, 4] in input pixels -> low-res logits [B, 4, s, s], IoU [B, 4].
        Where is_point [B] holds, the row is a foreground point (x, y, unused, unused) instead of a box; a point with
        SAM's padding point is two tokens, like a box's two corners. MaskDecoder.predict_masks with one prompt per
        image: its repeat_interleave (one image, many prompts) dropped."""
        d = self.mask_decoder
        embedding = self.image_encoder(images)
        sparse, dense = self.prompt_encoder(points=None, boxes=boxes, masks=None)
        if is_point is not None and is_point.any():
            coords = boxes[is_point, None, :2]
            labels = torch.ones(len(coords), 1, dtype=torch.int)
            sparse = sparse.clone()
            sparse[is_point] = self.prompt_encoder(points=(coords, labels), boxes=None, masks=None)[0]
        tokens = torch.cat([d.iou_token.weight, d.mask_tokens.weight], 0).unsqueeze(0).expand(len(boxes), -1, -1)
        tokens = torch.cat((tokens, sparse), 1)
        src = embedding + dense
        pos = self.prompt_encoder.get_dense_pe().expand(len(boxes), -1, -1, -1)
        b, c, h, w = src.shape
        hs, src = d.transformer(src, pos, tokens)
        upscaled = d.output_upscaling(src.transpose(1, 2).reshape(b, c, h, w))
        hyper = torch.stack([d.output_hypernetworks_mlps[i](hs[:, 1 + i]) for i in range(d.num_mask_tokens)], 1)
        b, c, h, w = upscaled.shape
        masks = (hyper @ upscaled.view(b, c, h * w)).view(b, -1, h, w)
        return masks, d.iou_prediction_head(hs[:, 0])


def check_forward(model, images, boxes):
    """The batched forward against segment_anything's own predict_masks, image by image (the last as a point)."""
    is_point = torch.arange(len(boxes)) == len(boxes) - 1
    with torch.no_grad():
        masks, iou = model(images, boxes, is_point)
        for i in range(len(boxes)):
            emb = model.image_encoder(images[i:i + 1])
            if is_point[i]:
                points = (boxes[i:i + 1, None, :2], torch.ones(1, 1, dtype=torch.int))
                sparse, dense = model.prompt_encoder(points=points, boxes=None, masks=None)
            else:
                sparse, dense = model.prompt_encoder(points=None, boxes=boxes[i:i + 1], masks=None)
            ref_m, ref_i = model.mask_decoder.predict_masks(emb, model.prompt_encoder.get_dense_pe(), sparse, dense)
            assert torch.allclose(masks[i:i + 1], ref_m, atol=1e-4, rtol=1e-4), "batched masks differ"
            assert torch.allclose(iou[i:i + 1], ref_i, atol=1e-4, rtol=1e-4), "batched IoU differ"


def load(data_dir):
    """Every collect_demos file under data_dir: frames [N, S, S, 3], masks [N, K, S, S] bool per camera, with each
    step's episode start index, and the samples (step, camera, object) whose mask is large enough."""
    files = sorted(glob.glob(os.path.join(data_dir, "*", "*.npz")))
    if not files:
        sys.exit(f"{data_dir}: no collect_demos .npz files (python tools/sim/collect_demos.py --out {data_dir})")
    frames, masks, starts, samples, offset = {c: [] for c in CAMERAS}, {c: [] for c in CAMERAS}, [], [], 0
    for path in files:
        z = np.load(path)
        n = len(z["state"])
        ends = z["episode_ends"]
        begin = np.repeat(np.concatenate([[0], ends[:-1]]), np.diff(np.concatenate([[0], ends])))
        starts.append(begin + offset)
        for ci, c in enumerate(CAMERAS):
            frames[c].append(z[c])
            m = z[f"masks_{c}"] > 0
            masks[c].append(m)
            area = m.sum((2, 3))
            for step, k in zip(*np.nonzero(area >= MIN_PIXELS)):
                samples.append((offset + step, ci, k))
        offset += n
        print(f"  {os.path.relpath(path, data_dir)}: {n} steps, {len(ends)} episodes")
    return ({c: np.concatenate(frames[c]) for c in CAMERAS}, {c: np.concatenate(masks[c]) for c in CAMERAS},
            np.concatenate(starts), np.array(samples, np.int64))


def prompt_box(rng, masks, starts, step, cam, k, side, point_share=0.0):
    """A prompt for object k at `step`, as a detector (jittered box, or with `point_share` a point on the object) or
    the tracker (an earlier mask's box, widened) would give it; in frame pixels, clamped to the frame. Returns the
    box (or the point, padded to 4) and whether it is a point."""
    box = bounding_box(masks[cam][step, k])
    if rng.random() < 0.5:
        back = step - rng.integers(1, 9)
        if back >= starts[step] and masks[cam][back, k].sum() >= MIN_PIXELS:
            b = bounding_box(masks[cam][back, k])
            m = (b[2:] - b[:2]) * SMALL["tracking"]["box_margin"]
            return np.clip(np.concatenate([b[:2] - m, b[2:] + m]), 0, side), False
    if point_share and rng.random() < point_share:
        return np.concatenate([click(masks[cam][step, k], rng), [0, 0]]).astype(np.float32), True
    return jittered(box, rng, side), False


def batch(rng, frames, masks, starts, samples, size, n, early=None, early_share=0.0, point_share=0.0):
    """n samples: normalised input images [n, 3, S, S], prompts in input pixels [n, 4] (boxes, or points where the
    fourth output [n] holds), target masks [n, side, side]. A share `early_share` of them is drawn from the rows
    `early` of `samples`, the rest from all."""
    n_early = int(round(n * early_share)) if early is not None and len(early) else 0
    idx = np.concatenate([samples[rng.integers(0, len(samples), n - n_early)],
                          samples[early[rng.integers(0, len(early), n_early)]] if n_early else samples[:0]])
    imgs, boxes, targets, points = [], [], [], []
    for step, ci, k in idx:
        cam = CAMERAS[ci]
        frame, target = frames[cam][step], masks[cam][step, k]
        side = frame.shape[0]
        box, point = prompt_box(rng, masks, starts, step, cam, k, side, point_share)
        if rng.random() < 0.5:
            frame, target = frame[:, ::-1], target[:, ::-1]
            if point:  # pixel indices: x -> side - 1 - x
                box = np.array([side - 1 - box[0], box[1], 0, 0], np.float32)
            else:  # pixel edges: x -> side - x
                box = np.array([side - box[2], box[1], side - box[0], box[3]], np.float32)
        points.append(point)
        img = torch.from_numpy(np.ascontiguousarray(frame)).permute(2, 0, 1).float()
        img = (img - img.mean()) * rng.uniform(0.9, 1.1) + img.mean() * rng.uniform(0.9, 1.1)
        imgs.append(img.clamp(0, 255))
        boxes.append(box * (size / side))
        targets.append(torch.from_numpy(np.ascontiguousarray(target)))
    imgs = F.interpolate(torch.stack(imgs), size=(size, size), mode="bilinear", align_corners=False)
    return ((imgs - PIXEL_MEAN) / PIXEL_STD, torch.from_numpy(np.stack(boxes)), torch.stack(targets).float(),
            torch.tensor(points))


def to_frame(low, size, side):
    """The runtime's postprocessing: low-res logits to the input size, then to the (square) frame."""
    up = F.interpolate(low, size=(size, size), mode="bilinear", align_corners=False)
    return F.interpolate(up, size=(side, side), mode="bilinear", align_corners=False)


def losses(model, images, boxes, targets, is_point):
    size, side = images.shape[-1], targets.shape[-1]
    masks, iou = model(images, boxes, is_point)
    logits = to_frame(masks[:, :1], size, side)[:, 0]
    bce = F.binary_cross_entropy_with_logits(logits, targets)
    p = logits.sigmoid()
    dice = 1 - (2 * (p * targets).sum((1, 2)) + 1) / (p.sum((1, 2)) + targets.sum((1, 2)) + 1)
    with torch.no_grad():
        hard = logits > 0
        inter = (hard & (targets > 0)).sum((1, 2)).float()
        union = (hard | (targets > 0)).sum((1, 2)).float()
        actual = inter / union.clamp(min=1)
    iou_err = F.mse_loss(iou[:, 0], actual)
    return bce, dice.mean(), iou_err, actual.mean()


def export(model, cfg, out):
    """segmenter.json and segmenter.safetensors (float16) from the model's state dict, through the converter."""
    tensors = convert({k: v for k, v in model.state_dict().items()}, half=True)
    save_file(tensors, os.path.join(out, "segmenter.safetensors"),
              metadata={"converted_by": "tools/train/train_segmenter.py"})
    with open(os.path.join(out, "segmenter.json"), "w") as f:
        json.dump(cfg, f, indent=2)
        f.write("\n")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--save-every", type=int, default=250)
    ap.add_argument("--init", help="a checkpoint.pt whose weights to start from (fresh optimiser and schedule)")
    ap.add_argument("--start-share", type=float, default=0.0,
                    help="share of each batch drawn from the episodes' first --start-steps steps")
    ap.add_argument("--start-steps", type=int, default=16)
    ap.add_argument("--point-share", type=float, default=0.0,
                    help="share of the detector's prompts given as one point on the object instead of a box")
    args = ap.parse_args()
    for name in ("start_share", "point_share"):
        if not 0.0 <= getattr(args, name) <= 1.0:
            sys.exit(f"--{name.replace('_', '-')} must be in [0, 1], got {getattr(args, name)}")
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    os.makedirs(args.out, exist_ok=True)
    print(f"loading {args.data}")
    frames, masks, starts, samples = load(args.data)
    print(f"{len(samples)} (frame, camera, object) samples")
    early = np.nonzero(samples[:, 0] - starts[samples[:, 0]] < args.start_steps)[0]
    if args.start_share:
        print(f"{len(early)} of them in the episodes' first {args.start_steps} steps, {args.start_share:.0%} of a batch")
    cfg, size = SMALL, SMALL["encoder"]["image_size"]
    model = Sam(cfg)
    print(f"{sum(p.numel() for p in model.parameters()) / 1e6:.2f} M parameters")
    opt = torch.optim.AdamW(model.parameters(), lr=args.lr, weight_decay=0.01)
    warmup = min(200, args.steps // 10)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: min(1.0, (s + 1) / warmup) * 0.5 * (1 + math.cos(math.pi * min(s, args.steps) / args.steps)))
    ckpt, history, start = os.path.join(args.out, "checkpoint.pt"), [], 0
    if os.path.exists(ckpt):
        state = torch.load(ckpt, map_location="cpu", weights_only=False)
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["opt"])
        sched.load_state_dict(state["sched"])
        rng.bit_generator.state = state["rng"]
        history, start = state["history"], state["step"]
        print(f"resumed at step {start}")
    else:
        if args.init:
            model.load_state_dict(torch.load(args.init, map_location="cpu", weights_only=False)["model"])
            print(f"starting from {args.init}")
        check_forward(model.eval(), *batch(rng, frames, masks, starts, samples, size, 3)[:2])
    model.train()
    t0, window = time.time(), []
    for step in range(start, args.steps):
        images, boxes, targets, is_point = batch(rng, frames, masks, starts, samples, size, args.batch, early,
                                                 args.start_share, args.point_share)
        bce, dice, iou_err, iou = losses(model, images, boxes, targets, is_point)
        loss = bce + dice + iou_err
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        sched.step()
        window.append([loss.item(), bce.item(), dice.item(), iou_err.item(), iou.item()])
        if (step + 1) % 50 == 0:
            m = np.mean(window, 0)
            window = []
            history.append({"step": step + 1, "loss": m[0], "bce": m[1], "dice": m[2], "iou_mse": m[3],
                            "train_iou": m[4], "lr": sched.get_last_lr()[0], "seconds": time.time() - t0})
            print(f"step {step + 1}: loss {m[0]:.4f} (bce {m[1]:.4f} dice {m[2]:.4f} iou-mse {m[3]:.4f}) "
                  f"train IoU {m[4]:.3f}, {(time.time() - t0) / (step + 1 - start):.2f} s/step", flush=True)
        if (step + 1) % args.save_every == 0 or step + 1 == args.steps:
            torch.save({"model": model.state_dict(), "opt": opt.state_dict(), "sched": sched.state_dict(),
                        "rng": rng.bit_generator.state, "history": history, "step": step + 1}, ckpt + ".tmp")
            os.replace(ckpt + ".tmp", ckpt)
            export(model, cfg, args.out)
    with open(os.path.join(args.out, "train.json"), "w") as f:
        json.dump({"args": vars(args), "samples": int(len(samples)), "history": history,
                   "versions": {"torch": torch.__version__}}, f, indent=1)
    print(f"wrote {args.out}/segmenter.json and segmenter.safetensors")


if __name__ == "__main__":
    main()
