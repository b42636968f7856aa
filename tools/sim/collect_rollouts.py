#!/usr/bin/env python3
"""On-policy data for distillation: a CTM student drives the robot (through the Rust runtime, as
tools/eval/evaluate.py runs it) and its EDM teacher labels every state the student visits with a chunk of its own.

Distilled on the demonstrations alone, a student is taught the teacher only where the expert went; its small errors
carry it off those states during the approach, where nothing taught it, and errors compound
(tools/eval/trace_episodes.py --takeover measured it). Pooled with the demonstrations (tools/train/train.py --rollouts),
these files teach it the teacher on the states it reaches itself, as DAgger does with an expert. The labels are the
teacher's samples, not the scripted expert's actions: the student learns nothing its teacher does not know, so it stays
a distillation.

With --masks segmenter the student drives on its own segmenter's masks (first-step boxes, then tracking, as
tools/eval/evaluate.py --masks segmenter runs it): the states it reaches when its masks are imperfect, which is where a
policy trained on exact masks fails. The teacher still labels each state from its ground-truth masks, and the file
records those; tools/sim/segment_demos.py --files then gives it the segmenter's masks for train.py --train-masks.

Writes tools/sim/collect_demos.py's format (every episode kept, failures too), with two changes:
  action    float32 [N, 4]      what the student executed at that step
  chunk     float32 [N, L, 4]   the teacher's chunk at that step's observation (its EDM Heun sampler, noise seeded
                                by the episode, clipped to [-1, 1] as the env clips): the label train.py uses
                                instead of the chunk of following actions
  successes int64 [E]           1 where the student's episode succeeded
and a JSON sidecar beside it.

Usage: python tools/sim/collect_rollouts.py --policy runs/do-masks-ctm-6k/policy --task drawer-open --level severe
       --episodes 50 [--seed 0] [--masks truth|segmenter] --out data/rollouts/drawer-open/severe_0.npz
       (seeds seed .. seed + episodes - 1; the evaluation's are 10000 + episode: keep them apart)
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
from tools.sim.collect_demos import STEP_KEYS, record_step, save_npz  # noqa: E402
from tools.eval.evaluate import SEED_BASE, act, episode, load_policy  # noqa: E402
from tools.sim.metaworld_env import CAMERAS, ImitDiffEnv  # noqa: E402


KEYS = STEP_KEYS + ["chunk"]


def rollout(env, student, teacher, seed, segment=()):
    """One student episode on `seed` (evaluate.py's loop; with `segment`, those cameras' masks from the student's
    segmenter), every observation recorded with the teacher's chunk: (success, arrays)."""
    data = {k: [] for k in KEYS}
    teacher.reset()
    teacher.set_seed(seed)

    def on_step(obs, row, _next_obs):
        record_step(data, obs, np.clip(row, -1.0, 1.0).astype(np.float32))
        data["chunk"].append(np.clip(np.asarray(act(teacher, obs)), -1.0, 1.0).astype(np.float32))

    success = episode(env, student, seed, on_step, segment=segment)[0]
    return success, {k: np.stack(v) for k, v in data.items()}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--policy", required=True, help="a policy directory with a CTM student and its teacher")
    ap.add_argument("--task", required=True)
    ap.add_argument("--level", default="severe")
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--seed", type=int, default=0, help="first reset seed")
    ap.add_argument("--backend", default="cpu")
    ap.add_argument("--size", type=int, default=128, help="render size (the training data's)")
    ap.add_argument("--masks", choices=["truth", "segmenter"], default="truth",
                    help="the student's masks: ground truth, or its segmenter's from first-step boxes")
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    if args.seed < SEED_BASE <= args.seed + args.episodes - 1 or SEED_BASE <= args.seed < SEED_BASE + 10_000:
        sys.exit(f"seeds {args.seed}..{args.seed + args.episodes - 1} overlap the evaluation's ({SEED_BASE}+)")
    student, _ = load_policy(args.policy, args.backend, "ctm")
    teacher, _ = load_policy(args.policy, args.backend, "edm_heun")
    if args.masks == "segmenter" and not student.has_segmenter:
        sys.exit(f"{args.policy}: --masks segmenter needs a segmenter (segmenter.json and segmenter.safetensors)")
    segment = tuple(CAMERAS) if args.masks == "segmenter" else ()
    env = ImitDiffEnv(args.task, level=args.level, seed=args.seed, size=args.size)
    data = {k: [] for k in KEYS}
    ends, seeds, successes, distractors = [], [], [], []
    t0 = time.perf_counter()
    bar = tqdm(range(args.seed, args.seed + args.episodes), unit="episode", desc=f"{args.task} {args.level}")
    for seed in bar:
        success, arrays = rollout(env, student, teacher, seed, segment)
        for k in KEYS:
            data[k].append(arrays[k])
        ends.append((ends[-1] if ends else 0) + env.steps)
        seeds.append(seed)
        successes.append(int(success))
        distractors.append(env.distractors)
        bar.set_postfix(success=f"{sum(successes)}/{len(successes)}", steps=ends[-1])
    mask_names = env.mask_names
    env.close()
    data.update(episode_ends=np.array(ends, np.int64), seeds=np.array(seeds, np.int64),
                successes=np.array(successes, np.int64), distractors=np.array(distractors, np.int64))
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    save_npz(args.out, data)
    meta = {"task": args.task, "level": args.level, "policy": args.policy,
            "student": student.config.get("description", ""), "labels": "teacher edm_heun chunk at every step",
            "student_masks": args.masks,
            "seeds": [args.seed, args.seed + args.episodes - 1], "size": args.size, "cameras": CAMERAS,
            "mask_objects": mask_names, "episodes": args.episodes, "successes": sum(successes), "frames": ends[-1],
            "collection_seconds": round(time.perf_counter() - t0, 1), "bytes": os.path.getsize(args.out),
            "collected": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")}
    with open(args.out[:-4] + ".json", "w") as f:
        json.dump(meta, f, indent=2)
        f.write("\n")
    print(f"{args.out}: {args.episodes} episodes ({sum(successes)} successes), {ends[-1]} frames, "
          f"{meta['bytes'] / 2**20:.1f} MiB, {meta['collection_seconds']:.0f} s")


if __name__ == "__main__":
    main()
