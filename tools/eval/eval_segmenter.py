#!/usr/bin/env python3
"""Mask IoU of a policy's segmenter, run by the Rust runtime (the `imitdiff` module), on held-out Meta-World episodes
(tools/sim/collect_demos.py files of seeds the segmenter was not trained on), per task, camera and distraction level:

- `frame`: every --stride-th step on its own, each object in view prompted with its detector box (the ground-truth
  box jittered, tools/sim/detector.py): the IoU of the predicted mask with the ground truth; `point`: the same
  with one point per object instead (a pixel of the object drawn at random, detector.click); `start`: the frame IoU
  over the steps among the first --start-steps of each episode, the frames where an episode is prompted.
- `track`: whole episodes at the control step's cadence (every --every-th step, the policy's action horizon), the
  objects in view at the first step prompted with detector boxes, then tracked by the runtime (`masks="track"`).
  Over the later steps where an object is in view (ground-truth mask of MIN_PIXELS or more): the mean IoU (a lost
  object, or one never prompted because it was out of view at the first step, counts 0) and the share of those
  steps on which it was tracked (not held or lost); over the steps where it is out of view, the share on which the
  runtime nevertheless gave it a non-empty mask (`ghost`).

An object's IoU is |predicted & truth| / |predicted | truth|. Writes a JSON file of every cell and prints the table.
Usage: python tools/eval/eval_segmenter.py --policy weights/demo --data data/seg_heldout
       [--stride 2] [--every 8] [--backend cpu] [--out results/segmenter.json]
"""
import argparse
import glob
import json
import os
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, ROOT)
import imitdiff  # noqa: E402
from tools.eval.evaluate import act  # noqa: E402
from tools.sim.detector import MIN_PIXELS, click, detect  # noqa: E402

CAMERAS = ("front", "wrist")


def iou(pred, truth):
    union = np.count_nonzero(pred | truth)
    return np.count_nonzero(pred & truth) / union if union else 1.0


def step(policy, z, i, prompts, kind="boxes"):
    """One policy step on step i of file z; prompts per camera: a list of boxes (or of points, kind "points"),
    "track", or [] (no masks). Returns the runtime's objects by camera (only cameras that were segmented)."""
    obs = {c: z[c][i] for c in CAMERAS}
    obs.update(state=z["state"][i], masks={c: z[f"masks_{c}"][i] for c in CAMERAS})
    return act(policy, obs, prompts, kind)[1]


def frame_ious(policy, z, stride, rng, start_steps):
    """Per camera, the IoU of every object in view on every stride-th step, each step prompted afresh: with
    detector boxes, with one click per object, and with the boxes on the steps among each episode's first
    `start_steps`."""
    out = {(c, kind): [] for c in CAMERAS for kind in ("boxes", "points", "start")}
    ends = z["episode_ends"]
    for i in range(0, len(z["state"]), stride):
        begin = ends[ends <= i].max(initial=0)
        prompts, which = {}, {}
        for c in CAMERAS:
            prompts[c], which[c] = detect(z[f"masks_{c}"][i], rng)
        clicks = {c: [click(z[f"masks_{c}"][i, k] > 0, rng) for k in which[c]] for c in CAMERAS}
        for kind, given in (("boxes", prompts), ("points", clicks)):
            policy.reset()
            objects = step(policy, z, i, given, kind)
            for c in CAMERAS:
                for o, k in zip(objects.get(c, []), which[c]):
                    out[c, kind].append(iou(o["mask"] > 0, z[f"masks_{c}"][i, k] > 0))
                    if kind == "boxes" and i - begin < start_steps:
                        out[c, "start"].append(out[c, kind][-1])
    return out


def track_episodes(policy, z, every, rng):
    """Per camera: the IoU on every later step where an object is in view, whether it was tracked then, and whether
    it got a mask on the steps where it is out of view."""
    out = {c: {"iou": [], "tracked": [], "ghost": []} for c in CAMERAS}
    ends = z["episode_ends"]
    for begin, end in zip(np.concatenate([[0], ends[:-1]]), ends):
        policy.reset()
        steps = range(begin, end, every)
        prompts, which = {}, {}
        for c in CAMERAS:
            prompts[c], which[c] = detect(z[f"masks_{c}"][begin], rng)
        for n, i in enumerate(steps):
            objects = step(policy, z, i, prompts)
            if n == 0:
                prompts = {c: "track" if p else [] for c, p in prompts.items()}
                continue
            for c in CAMERAS:
                found = dict(zip(which[c], objects.get(c, [])))
                for k, truth in enumerate(z[f"masks_{c}"][i] > 0):
                    o = found.get(k)
                    pred = o["mask"] > 0 if o else np.zeros_like(truth)
                    if np.count_nonzero(truth) >= MIN_PIXELS:
                        out[c]["iou"].append(iou(pred, truth))
                        out[c]["tracked"].append(bool(o) and o["status"] == "tracked")
                    else:
                        out[c]["ghost"].append(bool(pred.any()))
    return out


def mean(v):
    return float(np.mean(v)) if len(v) else None


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--policy", required=True, help="a policy directory with segmenter.json")
    ap.add_argument("--data", required=True, help="collect_demos output of held-out seeds")
    ap.add_argument("--stride", type=int, default=2)
    ap.add_argument("--every", type=int, help="steps between tracked steps (default: the policy's action horizon)")
    ap.add_argument("--backend", default="cpu")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--start-steps", type=int, default=16, help="an episode's first steps, for the `start` IoU")
    ap.add_argument("--out", default="results/segmenter.json")
    args = ap.parse_args()
    policy = imitdiff.Policy.load(args.policy, backend=args.backend)
    if not policy.has_segmenter:
        sys.exit(f"{args.policy}: no segmenter.json")
    every = args.every or policy.config["action_horizon"]
    files = sorted(glob.glob(os.path.join(args.data, "*", "*.npz")))
    if not files:
        sys.exit(f"{args.data}: no collect_demos .npz files")
    rng = np.random.default_rng(args.seed)
    cells, t0 = [], time.time()
    for path in files:
        task, level = os.path.basename(os.path.dirname(path)), os.path.splitext(os.path.basename(path))[0]
        z = dict(np.load(path))
        frames = frame_ious(policy, z, args.stride, rng, args.start_steps)
        tracks = track_episodes(policy, z, every, rng)
        for c in CAMERAS:
            t = tracks[c]
            cells.append(dict(task=task, level=level, camera=c, episodes=len(z["episode_ends"]),
                              frame_iou=mean(frames[c, "boxes"]), frame_objects=len(frames[c, "boxes"]),
                              point_iou=mean(frames[c, "points"]), start_iou=mean(frames[c, "start"]),
                              track_iou=mean(t["iou"]), tracked=mean(t["tracked"]), track_objects=len(t["iou"]),
                              ghost=mean(t["ghost"]), out_of_view=len(t["ghost"])))
            print(json.dumps(cells[-1]), flush=True)
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    with open(args.out, "w") as f:
        json.dump({"policy": args.policy, "data": args.data, "stride": args.stride, "every": every,
                   "start_steps": args.start_steps,
                   "backend": policy.backend, "seconds": time.time() - t0, "cells": cells}, f, indent=1)
        f.write("\n")
    fmt = lambda v: "" if v is None else f"{v:.3f}"  # noqa: E731
    print(f"\n| task | level | camera | frame IoU (objects) | first {args.start_steps} steps | from a point | "
          "tracking IoU | tracked | ghost masks |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in cells:
        print(f"| {r['task']} | {r['level']} | {r['camera']} | {fmt(r['frame_iou'])} ({r['frame_objects']}) | "
              f"{fmt(r['start_iou'])} | {fmt(r['point_iou'])} | {fmt(r['track_iou'])} | {fmt(r['tracked'])} | "
              f"{fmt(r['ghost'])} |")


if __name__ == "__main__":
    main()
