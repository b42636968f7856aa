"""Replays chosen evaluation episodes and says how each ended: the failures of a results row, told apart.

For each seed, through the Rust runtime as tools/eval/evaluate.py runs it (same seeds, same noise, so the outcome is the
row's): the success, the steps, the first step at which the hand came within 3 cm of the task object, how far the
object moved from its start (a drawer opened, a button pressed, a puck carried), and the hand's distance from the
object at the end. A failure with the object unmoved and the hand beside it stalled in the last approach; one with
the object moved lost it on the way.

`--probe N` then asks, at each failure's last observation, what the policy and (for a student) its teacher would
command there: N chunks each, on noise seeds 0..N-1, and the hand motion their executed rows add up to, along the
hand-to-object direction and across it. A stalled student whose teacher would move on tells a distillation error
from a scene neither can read; a mean move much shorter than the moves themselves tells samples that disagree.
`--takeover STEP` replays each seed with the policy until environment step STEP and its teacher from there: where
the teacher still succeeds, the student had not yet spoilt the episode by then.
`--masks segmenter` gives the policy its segmenter's masks, as tools/eval/evaluate.py's `--masks segmenter` does
(first-step detector boxes, then tracking), and prints at every control step, per camera, what the policy sees of
them beside the ground truth: the IoU of the union of the camera's masks (the masked frame is the frame under that
union) with the ground truth's union, both unions' pixels, and per object its tracking status and its mask's IoU
with each object's ground truth (so a track that follows the wrong object shows).

Usage: python tools/eval/trace_episodes.py --policy runs/do-masks-ctm-3k/policy --task drawer-open --level severe
       --seeds 10010,10024 [--sampler ctm|edm_heun] [--steps N] [--variant none|shape|size|color] [--probe 16]
       [--takeover 60] [--masks segmenter]
"""

import argparse
import os
import sys

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # the repository root
sys.path.insert(0, ROOT)  # for the tools.<folder>.<module> imports
from tools.eval.evaluate import HAND, OBJECT, SEED_BASE, act, episode, load_policy  # noqa: E402
from tools.eval.eval_segmenter import iou  # noqa: E402
from tools.sim.metaworld_env import ImitDiffEnv  # noqa: E402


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
    ap.add_argument("--probe", type=int, default=0, metavar="N",
                    help="at each failure's last observation, N chunks from the policy and its teacher")
    ap.add_argument("--takeover", type=int, metavar="STEP", help="the teacher acts from environment step STEP on")
    ap.add_argument("--masks", choices=["truth", "segmenter"], default="truth")
    args = ap.parse_args()

    policy, label = load_policy(args.policy, args.backend, args.sampler, args.steps)
    probed = {label: policy}
    if (args.probe or args.takeover is not None) and policy.sampler == "ctm":
        probed["teacher (edm_heun)"] = load_policy(args.policy, args.backend, "edm_heun")[0]
    elif args.takeover is not None:
        sys.exit("--takeover hands a student's episode to its teacher: give a student and --sampler ctm")
    if args.takeover is not None:
        policy = Takeover(policy, probed["teacher (edm_heun)"], args.takeover)
    segment = policy.cameras if args.masks == "segmenter" else ()
    if segment:
        policy = MaskRecorder(policy)
    env = ImitDiffEnv(args.task, level=args.level, variant=None if args.variant == "none" else args.variant,
                      seed=SEED_BASE, size=args.size)
    for seed in (int(s) for s in args.seeds.split(",")):
        trace = {"steps": 0, "near_at": None, "last": None}

        def on_step(seen, _row, obs):
            if segment and policy.objects is not None:
                print(f"  step {trace['steps']:3d}: " + " | ".join(union_vs_truth(seen, policy.objects, c)
                                                                  for c in segment), flush=True)
                policy.objects = None
            trace["steps"] += 1
            trace["last"] = obs
            if trace["near_at"] is None and np.linalg.norm(obs["sim"][HAND] - obs["sim"][OBJECT]) < 0.03:
                trace["near_at"] = trace["steps"]

        success, steps, _, _, start_xyz, _ = episode(env, policy, seed, on_step, segment)
        last = trace["last"]["sim"]
        moved = np.linalg.norm(last[OBJECT] - np.array(start_xyz))
        gap = np.linalg.norm(last[HAND] - last[OBJECT])
        near_at = trace["near_at"]
        print(f"seed {seed}: {'success' if success else 'failure'} after {steps} steps; hand within 3 cm from step "
              f"{near_at if near_at else '(never)'}; object moved {100 * moved:.1f} cm; hand {100 * gap:.1f} cm "
              f"from it at the end", flush=True)
        if args.probe and not success:
            probe(probed, trace["last"], args.probe)
    env.close()


class Takeover:
    """A policy for evaluate.episode: `first` until environment step `step`, then `then`, each on the episode's
    seed (so up to the switch the episode is `first`'s own)."""

    def __init__(self, first, then, step):
        self.first, self.then, self.step, self.taken = first, then, step, 0
        self.cameras, self.execute = first.cameras, first.execute

    def reset(self):
        self.taken = 0
        self.first.reset()
        self.then.reset()

    def set_seed(self, seed):
        self.first.set_seed(seed)
        self.then.set_seed(seed)

    def act(self, **obs):
        acting = self.first if self.taken < self.step else self.then
        self.taken += self.execute[1] - self.execute[0]
        chunk = acting.act(**obs)
        self.timings = acting.timings
        return chunk


class MaskRecorder:
    """A policy for evaluate.episode that keeps the objects (masks, status) of its last segmented step."""

    def __init__(self, policy):
        self.policy, self.objects = policy, None
        self.cameras, self.execute = policy.cameras, policy.execute

    def reset(self):
        self.policy.reset()

    def set_seed(self, seed):
        self.policy.set_seed(seed)

    def act(self, **obs):
        chunk, self.objects = self.policy.act(**obs)
        self.timings = self.policy.timings
        return chunk, self.objects


def union_vs_truth(obs, objects, camera):
    """One camera's line: IoU of the union of its masks with the ground truth's, both unions' pixels, and per
    object its mask's IoU with each object's truth (which object a track follows) and its status."""
    side = obs[camera].shape[:2]
    truths = np.asarray(obs["masks"][camera], dtype=bool).reshape((-1,) + side)
    found = objects.get(camera, [])
    masks = [o["mask"] > 0 for o in found]
    truth, mine = truths.any(0), np.any(masks, 0) if masks else np.zeros(side, bool)
    each = " ".join(f"{o['status']} [" + ",".join(f"{iou(m, t):.2f}" for t in truths) + "]"
                    for o, m in zip(found, masks)) or "none"
    return f"{camera} IoU {iou(truth, mine):.2f} ({mine.sum()} px, truth {truth.sum()}) {each}"


def probe(policies, obs, n):
    """What each policy commands at `obs`: the hand motion (cm) of the executed rows of n chunks on noise seeds 0..n-1,
    along the hand-to-object direction and across it."""
    to_object = obs["sim"][OBJECT] - obs["sim"][HAND]
    unit = to_object / np.linalg.norm(to_object)
    for name, policy in policies.items():
        start, end = policy.execute
        scale = 100 * policy.config["end_effector"]["delta_scale"]
        moves = []
        for k in range(n):
            policy.reset()
            policy.set_seed(k)
            moves.append(scale * np.asarray(act(policy, obs))[start:end, :3].sum(0))
        moves = np.array(moves)
        along = moves @ unit
        across = np.linalg.norm(moves - np.outer(along, unit), axis=1)
        print(f"  {name}: toward the object {along.mean():+.2f} cm (sd {along.std():.2f}, least {along.min():+.2f}), "
              f"across {across.mean():.2f} cm; mean move {np.linalg.norm(moves.mean(0)):.2f} cm, moves "
              f"{np.linalg.norm(moves, axis=1).mean():.2f} cm", flush=True)


if __name__ == "__main__":
    main()
