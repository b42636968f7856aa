#!/usr/bin/env python3
"""Open-loop probe of a policy's action chunks on recorded demonstrations, for the CTM student against its EDM
teacher: many noises per observation, and per sampler

  error    RMS distance of a sampled chunk to the expert's chunk (normalised action space, executed steps only)
  mean     RMS distance of the noise-averaged chunk to the expert's: what is left when the noise is averaged out
  spread   RMS standard deviation across the noises: how much a chunk depends on the noise it started from
  jerk     RMS second difference along the chunk's steps: how rough one chunk is (the expert's beside it)
  x corr   correlation of the chunk's mean x-motion with the expert's (where the button is, for button-press), over
           all probed steps and over the first step of each episode (where the policy must find the object)
  x bias   mean of the noise-averaged chunk's x-motion less the expert's: a steady sideways drift, small per step,
           that adds up over a closed-loop episode (positive: towards +x)

It runs the PyTorch model (make_policy.load_policy), not the runtime: check_agreement.py shows the two agree.
Usage: python tools/eval/probe_chunks.py --policy weights/demo --data data/heldout/button-press/clean.npz
       [--noises 16] [--every 10] [--out results/probe.json]
"""
import argparse
import json
import os
import sys

import numpy as np
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # the repository root
sys.path.insert(0, ROOT)  # for the tools.<folder>.<module> imports
from tools.reference import action_head_ref as ref  # noqa: E402
from tools.reference import make_policy as mp  # noqa: E402
from tools.train import train  # noqa: E402

SAMPLERS = {"ctm": lambda nets, f, p, noise: ref.sample_ctm(nets["action_head"], f, p, noise[None], 1),
            "edm_heun": lambda nets, f, p, noise: ref.sample_edm(nets["teacher"], f, p, noise[None],
                                                                  mp.EDM_HEUN_18["steps"])}


def rms(x):
    return float(np.sqrt(np.mean(np.square(x))))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--policy", required=True)
    ap.add_argument("--data", required=True, help="one .npz of collect_demos.py; held-out seeds are the honest test")
    ap.add_argument("--noises", type=int, default=16, help="noises per observation")
    ap.add_argument("--every", type=int, default=10, help="probe every n-th step of each episode, from its first")
    ap.add_argument("--samplers", default="ctm,edm_heun")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", help="append the figures as one JSON line to this file")
    args = ap.parse_args()
    cfg, nets = mp.load_policy(args.policy)
    head = cfg["action_head"]
    if "ctm" in args.samplers.split(",") and not head["student"]:
        ap.error(f"{args.policy} is a teacher-only policy: it has no CTM student (use --samplers edm_heun)")
    root, name = os.path.split(args.data)
    data = train.Demos(os.path.dirname(root), [os.path.basename(root)], [name[:-len(".npz")]], head["chunk_len"])
    offset = np.arange(len(data)) - data.first  # step within its episode
    idx = np.flatnonzero(offset % args.every == 0)
    first = offset[idx] == 0
    frames, masks, state, expert = data.batch(idx)
    s_scale, s_off = mp.limits(cfg["normalization"]["state"])
    a_scale, a_off = mp.limits(cfg["normalization"]["action"])
    executed = cfg["action_horizon"]
    expert = (torch.from_numpy(expert) * a_scale + a_off).numpy()[:, :executed]  # [N, H, A]
    gen = torch.Generator().manual_seed(args.seed)
    # The same noises for every sampler, so the two differ only in what they make of them.
    noise = torch.randn((len(idx), args.noises, head["chunk_len"], head["action_dim"]), generator=gen)
    chunks = {s: [] for s in args.samplers.split(",")}
    with torch.no_grad():
        for i in range(len(idx)):
            one = lambda d: {c: v[i:i + 1] for c, v in d.items()}
            f_sem = nets["perception"](*train.preprocess(cfg, one(frames), one(masks)))
            f_sem = f_sem.reshape(1, -1, f_sem.shape[-1]).expand(args.noises, -1, -1)
            proprio = (torch.from_numpy(state[i:i + 1]) * s_scale + s_off).expand(args.noises, -1)
            for s in chunks:
                chunks[s].append(SAMPLERS[s](nets, f_sem, proprio, noise[i]).numpy()[:, :executed])
            print(f"\r{i + 1}/{len(idx)} observations", end="", file=sys.stderr)
    print(file=sys.stderr)
    jerk = lambda c: rms(np.diff(c, 2, axis=-2))
    x_move = lambda c: c[..., 0].mean(-1)  # mean x-action over the executed steps
    row = dict(policy=args.policy, data=args.data, observations=len(idx), episodes=int(first.sum()),
               noises=args.noises, expert=dict(jerk=jerk(expert)))
    print(f"{len(idx)} observations ({first.sum()} episodes) x {args.noises} noises, {executed} executed steps; "
          f"expert jerk {jerk(expert):.3f}")
    print(f"{'sampler':<10} {'error':>7} {'mean':>7} {'spread':>7} {'jerk':>7} {'x corr':>7} {'first':>7}"
          f" {'x bias':>7}")
    for s, c in chunks.items():
        c = np.stack(c)  # [N, noises, H, A]
        mean = c.mean(1)
        corr = lambda rows: float(np.corrcoef(x_move(mean[rows]), x_move(expert[rows]))[0, 1])
        fig = dict(error=rms(c - expert[:, None]), mean=rms(mean - expert), spread=rms(c.std(1)), jerk=jerk(c),
                   x_corr=corr(slice(None)), x_corr_first=corr(first),
                   x_bias=float(np.mean(x_move(mean) - x_move(expert))))
        row[s] = fig
        print(f"{s:<10} {fig['error']:7.3f} {fig['mean']:7.3f} {fig['spread']:7.3f} {fig['jerk']:7.3f}"
              f" {fig['x_corr']:7.3f} {fig['x_corr_first']:7.3f} {fig['x_bias']:+7.3f}")
    if args.out:
        with open(args.out, "a") as f:
            f.write(json.dumps(row) + "\n")


if __name__ == "__main__":
    main()
