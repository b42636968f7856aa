#!/usr/bin/env python3
"""The segmenter's masks for recorded demonstrations, so that a policy can be trained on the masks it will be given.

A policy trained on exact ground-truth masks fails as soon as a mask falls short of its object (tools/eval/evaluate.py
--grow-truth -1: drawer-open 4/50), and the runtime's segmenter never gives exact masks. This replays every episode of
tools/sim/collect_demos.py's files through a policy's segmenter and tracker exactly as the closed-loop evaluation runs
them (tools/eval/evaluate.py --masks segmenter): the segmenter sees every --every-th frame (the policy's action
horizon, the closed loop's cadence), so an episode is covered by --every chains, each starting at one of its first
--every steps with a box per task object in view from tools/sim/detector.py (seeded by the episode's reset seed)
and tracking on its own from there. Each step keeps the masks the policy used; an object not in view at its
chain's first step has an empty mask all along that chain, as in the evaluation.

Writes <level>_segmented.npz beside each <level>.npz (train.py --train-masks reads it), or <name>_segmented.npz beside
each of --files (tools/sim/collect_rollouts.py's rollouts, for train.py --rollouts):
  masks_front, masks_wrist   uint8 [N, K, S, S], 0/255, in the data file's object order
  tracked                    uint8 [N, cams, K], 1 where that object's status was "tracked" (not held, lost or
                             out of view at the first step)
and a JSON sidecar saying which policy and segmenter made it.

Usage: python tools/sim/segment_demos.py --policy weights/drawer-open --tasks drawer-open --levels clean,severe
       [--data data/metaworld] [--every 8] [--backend cpu] [--force]
       python tools/sim/segment_demos.py --policy weights/drawer-open --files data/rollouts/drawer-open/severe_0.npz
"""
import argparse
import datetime
import json
import os
import sys
import time

import numpy as np
from tqdm import tqdm

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # the repository root
sys.path.insert(0, ROOT)  # for the tools.<folder>.<module> imports
from tools.sim.collect_demos import save_npz  # noqa: E402
from tools.sim.detector import detect  # noqa: E402
from tools.eval.evaluate import act, load_policy  # noqa: E402

CAMERAS = ["front", "wrist"]


def segment_episode(policy, data, lo, hi, seed, every):
    """The masks the policy's segmenter gives for steps lo..hi of one episode at the control step's cadence (the
    segmenter sees every `every`-th frame, as in closed loop): `every` chains, chain o prompted at step lo + o and
    tracking through steps lo + o + every, lo + o + 2 every, ... Returns {camera: u8 [T, K, S, S]}, the tracked flags
    [T, cams, K] and how many object-steps were prompted (objects in view at a chain's first step)."""
    k, side = data["masks_front"].shape[1], data["masks_front"].shape[-1]
    masks = {c: np.zeros((hi - lo, k, side, side), np.uint8) for c in CAMERAS}
    tracked = np.zeros((hi - lo, len(CAMERAS), k), np.uint8)
    prompted = 0
    # evaluate.py's detector draws: chain 0 of a scene gets the evaluation's boxes.
    rng = np.random.default_rng(seed)
    for offset in range(min(every, hi - lo)):
        steps = range(offset, hi - lo, every)
        prompted += len(steps) * segment_chain(policy, data, lo, steps, seed, rng, masks, tracked)
    return masks, tracked, prompted


def segment_chain(policy, data, lo, steps, seed, rng, masks, tracked):
    """Tracks from a detector's boxes at steps[0] through `steps` (relative to lo), writing masks and tracked flags;
    returns how many objects were prompted."""
    policy.reset()
    policy.set_seed(seed)
    found, prompts = {}, {}
    for c in CAMERAS:
        boxes, found[c] = detect(data[f"masks_{c}"][lo + steps[0]], rng)
        prompts[c] = boxes
    for t in steps:
        # evaluate.py's observation; every camera has prompts, so its ground-truth masks go unused.
        obs = {c: data[c][lo + t] for c in CAMERAS}
        obs.update(masks={c: data[f"masks_{c}"][lo + t] for c in CAMERAS}, state=data["state"][lo + t])
        _, objects = act(policy, obs, prompts)
        for ci, c in enumerate(CAMERAS):
            for j, o in zip(found[c], objects.get(c, [])):
                masks[c][t, j] = o["mask"]
                tracked[t, ci, j] = o["status"] == "tracked"
        prompts = {c: "track" if p else [] for c, p in prompts.items()}
    return sum(len(f) for f in found.values())


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--policy", required=True, help="a policy directory with a segmenter")
    ap.add_argument("--data", default="data/metaworld")
    ap.add_argument("--tasks", help="with --levels: the demonstrations under --data to segment")
    ap.add_argument("--levels", default="clean")
    ap.add_argument("--files", metavar="NPZ,...", help="instead of --tasks: these files (rollouts, say)")
    ap.add_argument("--backend", default="cpu")
    ap.add_argument("--every", type=int, help="frames between the segmenter's calls (default: the policy's action "
                                               "horizon, the closed loop's cadence)")
    ap.add_argument("--force", action="store_true", help="redo files that exist")
    args = ap.parse_args()
    if bool(args.tasks) == bool(args.files):
        ap.error("give --tasks (with --levels) or --files")
    if args.files:
        sources = args.files.split(",")
    else:
        sources = [os.path.join(args.data, task, f"{level}.npz")
                   for task in args.tasks.split(",") for level in args.levels.split(",")]
    missing = [s for s in sources if not os.path.exists(s)]
    if missing:
        sys.exit(f"no such file: {', '.join(missing)}")
    policy, _ = load_policy(args.policy, args.backend, "ctm")
    if not policy.has_segmenter:
        sys.exit(f"{args.policy}: no segmenter (segmenter.json and segmenter.safetensors)")
    if policy.cameras != CAMERAS:
        sys.exit(f"{args.policy}: cameras {policy.cameras}, the demonstrations have {CAMERAS}")
    segmenter_cfg = json.load(open(os.path.join(args.policy, "segmenter.json")))
    every = args.every or policy.execute[1] - policy.execute[0]
    for src in sources:
        out = src[:-4] + "_segmented.npz"
        if os.path.exists(out) and not args.force:
            print(f"{out}: exists (--force redoes it)")
            continue
        data = dict(np.load(src))
        ends = data["episode_ends"]
        starts = np.concatenate([[0], ends[:-1]])
        parts = {"masks_front": [], "masks_wrist": [], "tracked": []}
        prompted = 0
        t0 = time.perf_counter()
        for lo, hi, seed in tqdm(list(zip(starts, ends, data["seeds"])), unit="episode", desc=os.path.basename(src)):
            masks, tracked, n = segment_episode(policy, data, int(lo), int(hi), int(seed), every)
            prompted += n
            for c in CAMERAS:
                parts[f"masks_{c}"].append(masks[c])
            parts["tracked"].append(tracked)
        share = float(sum(t.sum() for t in parts["tracked"])) / max(prompted, 1)
        save_npz(out, parts)
        meta = {"source": src, "policy": args.policy, "segmenter": segmenter_cfg, "backend": policy.backend,
                "prompts": "tools/sim/detector.py boxes at each chain's first step, seeded by the episode's "
                           "reset seed", "every": every,
                "frames": int(ends[-1]), "tracked_share": round(share, 4),
                "seconds": round(time.perf_counter() - t0, 1),
                "made": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")}
        with open(out[:-4] + ".json", "w") as f:
            json.dump(meta, f, indent=2)
            f.write("\n")
        print(f"{out}: {ends[-1]} frames, {share:.1%} of object-steps tracked, {meta['seconds']:.0f} s")


if __name__ == "__main__":
    main()
