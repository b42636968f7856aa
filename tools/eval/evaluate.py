#!/usr/bin/env python3
"""Closed-loop evaluation in Meta-World through the Rust runtime (the `imitdiff` Python module drives the
simulated robot; PyTorch is not involved). For every task x distraction level x object variant, N episodes on seeds
disjoint from the training demonstrations' (10_000 + episode); each control step executes the chunk's rows
`policy.execute` before the next observation. Results are appended to a JSON-lines file, one line per cell, so a
long evaluation can be resumed (finished cells are skipped) and several policies compared by tools/eval/report.py.
A row's `outcomes` holds one character per episode, in seed order ("1" success, "0" failure): the seeds fix each
episode's scene, so two models' rows on one cell can be compared episode by episode. `closest_approach_m` holds,
per episode, the least distance (m) of the hand to the task object, which tells the failures that never reached the
object from the near misses, and `object_start_m` where the task object stood at the start (xyz), which tells the
scenes a model fails in (report.py splits the successes by the object's distance from the table's midline).
`--masks segmenter` gives the policy no masks: at an episode's first step each camera gets a box per task object in
view (the ground-truth box jittered as a detector's would be, tools/sim/detector.py, seeded by the episode), and
the runtime's segmenter and tracker make every step's masks from there (a camera with no object in view at the first
step gets none all episode); `--segment-cameras front` segments those cameras only and gives the others their
ground-truth masks, to tell which camera's masks cost success; `--prompts points` prompts one click per object
(a pixel of it drawn at random, tools/sim/detector.py's click) instead of its box, and `--redetect` prompts every
control step afresh from the ground truth instead of tracking (what the segmenter gives with a detector at every
step, to tell its own errors from the tracker's). Its rows carry `masks: "segmenter"` (and
`segmented_cameras`) and per episode the share of tracked object-steps.
`--backfill-starts` adds `object_start_m` to older rows of --results by resetting the environment on their seeds:
a reset places the scene from the seed alone, so this needs no policy (under a minute a row).

Usage: python tools/eval/evaluate.py --policy runs/pick-place/policy --name masks --tasks pick-place
       --levels clean,mild,severe [--variants none,shape,size,color] [--sampler ctm|edm_heun] [--episodes 50]
       [--backend auto|cpu|gpu] [--masks truth|segmenter [--segment-cameras CAMS] [--prompts boxes|points] [--redetect]]
       [--grow-truth N]
       --results results/eval.jsonl
       python tools/eval/evaluate.py --backfill-starts --results results/eval.jsonl
"""
import argparse
import json
import os
import sys
import time

import numpy as np
from scipy import ndimage
from tqdm import tqdm

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # the repository root
sys.path.insert(0, ROOT)  # for the tools.<folder>.<module> imports
import imitdiff  # noqa: E402  (bash python/test.sh builds and installs it)
from tools.sim.detector import click, detect  # noqa: E402
from tools.sim.metaworld_env import ImitDiffEnv  # noqa: E402

SEED_BASE = 10_000


# Meta-World's observation starts with the hand's xyz, then the gripper, then the object's xyz.
HAND, OBJECT = slice(0, 3), slice(4, 7)


def object_start(obs):
    """Where the task object stands in a freshly reset scene (xyz, m; rounded for the results file)."""
    return [round(float(v), 4) for v in obs["sim"][OBJECT]]


def load_policy(path, backend, sampler, steps=None):
    """The policy set to `sampler`, and the sampler's label in results rows: --steps labels it ("ctm-2": two-step
    CTM), so its rows stand apart from the default's."""
    policy = imitdiff.Policy.load(path, backend=backend)
    if sampler != policy.sampler or steps:
        policy.set_sampler(sampler, steps=steps)
    return policy, f"{policy.sampler}-{steps}" if steps else policy.sampler


def act(policy, obs, prompts=None, kind="boxes"):
    """The policy's chunk for an ImitDiffEnv observation: with its ground-truth masks, or with `prompts` (per
    camera: a list of boxes, or of points for kind "points", "track" or [] for no masks; a camera not in it gets
    its ground truth) for the policy's segmenter, then also the objects it found."""
    images = {c: obs[c] for c in policy.cameras}
    if prompts is None:
        return policy.act(images=images, masks=obs["masks"], state=obs["state"])
    given = {c: np.stack(p) for c, p in prompts.items() if isinstance(p, list) and p}
    masks = {c: prompts.get(c, obs["masks"][c]) for c in policy.cameras if c not in given}
    return policy.act(images=images, masks=masks, state=obs["state"], return_objects=True, **{kind: given})


def grown(masks, px):
    """Each object's mask (u8 [K, H, W] or a list of [H, W]) dilated by `px` pixels (eroded for negative `px`), with
    a 3 x 3 cross as the step."""
    if not len(masks):
        return masks
    op = ndimage.binary_dilation if px > 0 else ndimage.binary_erosion
    return np.stack([op(np.asarray(m) > 0, iterations=abs(px)).astype(np.uint8) * 255 for m in masks])


def episode(env, policy, seed, on_step=None, segment=(), kind="boxes", redetect=False, grow=0):
    """One closed-loop episode; `on_step(obs, row, next_obs)` (optional) sees every step: the observation, the
    chunk row executed on it and the observation after it. With `segment` (camera names), those cameras' masks
    come from the policy's segmenter (first-step boxes from tools/sim/detector.py); the last value returned is then
    the share of the tracked objects' steps on which they were tracked (not held or lost), else None. With kind
    "points" the first step prompts one click per object (detector.click) instead of its box; with `redetect`,
    every step is prompted afresh (nothing is tracked): what the segmenter gives from a detector at every step.
    `grow` (pixels) grows the ground-truth masks the policy is given (see `grown`)."""
    obs = env.reset(seed=seed)
    start_xyz = object_start(obs)
    policy.reset()
    policy.set_seed(seed)
    start, end = policy.execute
    head_ms, steps, closest, tracked = [], 0, np.inf, []
    prompts = None
    rng = np.random.default_rng(seed)

    def fresh(obs):
        detected = {c: detect(obs["masks"][c], rng) for c in segment}
        if kind == "points":
            return {c: [click(obs["masks"][c][k] > 0, rng) for k in found] for c, (_, found) in detected.items()}
        return {c: boxes for c, (boxes, _) in detected.items()}

    if segment:
        prompts = fresh(obs)
    while True:
        seen = dict(obs, masks={c: grown(m, grow) for c, m in obs["masks"].items()}) if grow else obs
        chunk = act(policy, seen, prompts, kind)
        if segment:
            chunk, objects = chunk
            tracked += [o["status"] == "tracked" for found in objects.values() for o in found]
            prompts = {c: "track" if p else [] for c, p in prompts.items()}
        head_ms.append(policy.timings["action_head"])
        for row in chunk[start:end]:
            next_obs, success, done = env.step(row)
            steps += 1
            closest = min(closest, float(np.linalg.norm(next_obs["sim"][HAND] - next_obs["sim"][OBJECT])))
            if on_step:
                on_step(obs, row, next_obs)
            obs = next_obs
            if done:
                share = float(np.mean(tracked)) if tracked else None
                return bool(success), steps, head_ms, closest, start_xyz, share
        if segment and redetect:
            prompts = fresh(obs)


def backfill_starts(path, size):
    """Add `object_start_m` to the rows of `path` that lack it (rows from before evaluate.py recorded it, or from
    before metaworld_env.py read drawer-open's drawer after its reset: remove the field from such rows first)."""
    with open(path) as f:
        rows = [json.loads(line) for line in f if line.strip()]
    starts = {}  # rows of one cell share its scenes: each cell is reset once
    for r in tqdm([r for r in rows if "outcomes" in r and "object_start_m" not in r], desc="backfill starts"):
        cell = (r["task"], r["level"], r["variant"], r["episodes"])
        if cell not in starts:
            env = ImitDiffEnv(r["task"], level=r["level"], variant=None if r["variant"] == "none" else r["variant"],
                              seed=SEED_BASE, size=size)
            starts[cell] = [object_start(env.reset(seed=SEED_BASE + ep)) for ep in range(r["episodes"])]
            env.close()
        r["object_start_m"] = starts[cell]
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        f.writelines(json.dumps(r) + "\n" for r in rows)
    os.replace(tmp, path)  # the results file is whole at every moment


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--policy")
    ap.add_argument("--name", help="the model's name in the tables (e.g. masks, no-masks)")
    ap.add_argument("--tasks", default="pick-place")
    ap.add_argument("--levels", default="clean")
    ap.add_argument("--variants", default="none")
    ap.add_argument("--sampler", default="ctm", help="ctm, or a teacher sampler: edm_heun, ddim, ddpm")
    ap.add_argument("--steps", type=int, help="sampler steps (default: the sampler's own)")
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--backend", default="auto")
    ap.add_argument("--size", type=int, default=128, help="render size (the training data's)")
    ap.add_argument("--masks", choices=["truth", "segmenter"], default="truth",
                    help="ground-truth masks, or the policy's segmenter and tracker from first-step boxes")
    ap.add_argument("--segment-cameras", help="with --masks segmenter: the cameras to segment (default: all)")
    ap.add_argument("--prompts", choices=["boxes", "points"], default="boxes",
                    help="with --masks segmenter: the first step's prompts, detector boxes or one click per object")
    ap.add_argument("--redetect", action="store_true",
                    help="with --masks segmenter: prompt every step afresh instead of tracking")
    ap.add_argument("--grow-truth", type=int, default=0, metavar="N",
                    help="grow the ground-truth masks by N pixels (shrink for negative N)")
    ap.add_argument("--results", default="results/eval.jsonl")
    ap.add_argument("--backfill-starts", action="store_true",
                    help="add object_start_m to the rows of --results that lack it, then exit "
                         "(not while an evaluation appends to the same file)")
    args = ap.parse_args()
    if args.backfill_starts:
        return backfill_starts(args.results, args.size)
    if not (args.policy and args.name):
        ap.error("--policy and --name are required (or --backfill-starts)")

    policy, sampler = load_policy(args.policy, args.backend, args.sampler, args.steps)
    segment = ()
    if args.masks == "segmenter":
        segment = tuple(args.segment_cameras.split(",")) if args.segment_cameras else tuple(policy.cameras)
        if unknown := set(segment) - set(policy.cameras):
            sys.exit(f"--segment-cameras: the policy has no camera {sorted(unknown)} (it has {policy.cameras})")
    if segment and not policy.has_segmenter:
        sys.exit(f"{args.policy}: --masks segmenter needs a segmenter (segmenter.json in the directory)")
    print(f"{args.policy}: {policy.backend}, sampler {sampler}; trained: {policy.config['trained']}")
    os.makedirs(os.path.dirname(args.results) or ".", exist_ok=True)
    done_cells = set()
    if os.path.exists(args.results):
        with open(args.results) as f:
            for line in f:
                r = json.loads(line)
                done_cells.add((r["name"], r["sampler"], r["task"], r["level"], r["variant"]))
    for task in args.tasks.split(","):
        for level in args.levels.split(","):
            for variant in args.variants.split(","):
                key = (args.name, sampler, task, level, variant)
                if key in done_cells:
                    print(f"skip {key}: already in {args.results}")
                    continue
                env = ImitDiffEnv(task, level=level, variant=None if variant == "none" else variant, seed=SEED_BASE,
                                  size=args.size)
                outcomes, lengths, head, closest, starts, tracked = "", [], [], [], [], []
                t0 = time.time()
                bar = tqdm(range(args.episodes), desc=f"{args.name} {sampler} {task} {level} {variant}")
                for ep in bar:
                    ok, steps, ms, near, start_xyz, share = episode(env, policy, SEED_BASE + ep, segment=segment,
                                                                    kind=args.prompts, redetect=args.redetect,
                                                                    grow=args.grow_truth)
                    tracked.append(share)
                    outcomes += "1" if ok else "0"
                    closest.append(round(near, 4))
                    starts.append(start_xyz)
                    lengths.append(steps)
                    head.extend(ms)
                    bar.set_postfix(success=f"{outcomes.count('1')}/{ep + 1}")
                env.close()
                wins = outcomes.count("1")
                row = dict(name=args.name, policy=args.policy, trained_as=policy.config.get("description", ""),
                           sampler=sampler, task=task, level=level,
                           variant=variant, episodes=args.episodes, successes=wins,
                           success_rate=wins / args.episodes, outcomes=outcomes, closest_approach_m=closest,
                           object_start_m=starts,
                           mean_steps=float(np.mean(lengths)),
                           action_head_ms_median=float(np.median(head)), backend=policy.backend,
                           seconds=time.time() - t0)
                if args.grow_truth:
                    row.update(truth_grown_px=args.grow_truth)
                if segment:
                    row.update(masks="segmenter", segmented_cameras=list(segment), prompts=args.prompts,
                               redetect=args.redetect, tracked_share=tracked)
                with open(args.results, "a") as f:
                    f.write(json.dumps(row) + "\n")
                print(json.dumps(row))


if __name__ == "__main__":
    main()
