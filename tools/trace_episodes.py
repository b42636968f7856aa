"""Replays chosen evaluation episodes and says how each ended: the failures of a results row, told apart.

For each seed, through the Rust runtime as tools/evaluate.py runs it (same seeds, same noise, so the outcome is the
row's): the success, the steps, the first step at which the hand came within 3 cm of the task object, how far the
object moved from its start (a drawer opened, a button pressed, a puck carried), and the hand's distance from the
object at the end. A failure with the object unmoved and the hand beside it stalled in the last approach; one with
the object moved lost it on the way.

Usage: python tools/trace_episodes.py --policy runs/do-masks-ctm-3k/policy --task drawer-open --level severe
       --seeds 10010,10024 [--sampler ctm|edm_heun] [--steps N] [--variant none|shape|size|color]
"""

import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from evaluate import HAND, OBJECT, SEED_BASE, episode, load_policy  # noqa: E402
from metaworld_env import ImitDiffEnv  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--policy", required=True)
    ap.add_argument("--task", required=True)
    ap.add_argument("--level", default="clean")
    ap.add_argument("--variant", default="none")
    ap.add_argument("--seeds", required=True, help="comma-separated; episode i of a results row is seed 10000 + i")
    ap.add_argument("--sampler", default="ctm")
    ap.add_argument("--steps", type=int)
    ap.add_argument("--backend", default="cpu")
    ap.add_argument("--size", type=int, default=128)
    args = ap.parse_args()

    policy, _ = load_policy(args.policy, args.backend, args.sampler, args.steps)
    env = ImitDiffEnv(args.task, level=args.level, variant=None if args.variant == "none" else args.variant,
                      seed=SEED_BASE, size=args.size)
    for seed in (int(s) for s in args.seeds.split(",")):
        trace = {"steps": 0, "near_at": None, "last": None}

        def on_step(obs):
            trace["steps"] += 1
            trace["last"] = obs["sim"]
            if trace["near_at"] is None and np.linalg.norm(obs["sim"][HAND] - obs["sim"][OBJECT]) < 0.03:
                trace["near_at"] = trace["steps"]

        success, steps, _, _, start_xyz = episode(env, policy, seed, on_step)
        last = trace["last"]
        moved = np.linalg.norm(last[OBJECT] - np.array(start_xyz))
        gap = np.linalg.norm(last[HAND] - last[OBJECT])
        near_at = trace["near_at"]
        print(f"seed {seed}: {'success' if success else 'failure'} after {steps} steps; hand within 3 cm from step "
              f"{near_at if near_at else '(never)'}; object moved {100 * moved:.1f} cm; hand {100 * gap:.1f} cm "
              f"from it at the end", flush=True)
    env.close()


if __name__ == "__main__":
    main()
