#!/usr/bin/env python3
"""Agreement of the Rust runtime with the PyTorch model on recorded observations: the same policy directory, the
same observations from the demonstrations, the same injected noise -> the relative L2 between the two action chunks,
for the CTM student and the EDM teacher, on each backend. An evaluation through Rust is then an evaluation of the
trained policy.

Usage: python tools/eval/check_agreement.py --policy runs/pick-place-masked_frame/policy
       --data data/metaworld/pick-place/clean.npz [--samples 20] [--backends cpu,gpu] [--samplers ctm,edm_heun]
"""
import argparse
import os
import sys

import numpy as np
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # the repository root
sys.path.insert(0, ROOT)  # for the tools.<folder>.<module> imports
import imitdiff  # noqa: E402
from tools.reference import make_policy as mp  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--policy", required=True)
    ap.add_argument("--data", required=True)
    ap.add_argument("--samples", type=int, default=20)
    ap.add_argument("--backends", default="cpu,gpu")
    ap.add_argument("--samplers", default="ctm,edm_heun", help="edm_heun on lavapipe takes minutes per observation")
    args = ap.parse_args()
    cfg, nets = mp.load_policy(args.policy)
    data = dict(np.load(args.data))  # np.load is lazy: each data[key] would decompress the whole array again
    idx = np.linspace(0, len(data["state"]) - 1, args.samples).astype(int)
    gen = torch.Generator().manual_seed(0)
    head = cfg["action_head"]
    s_scale, s_off = mp.limits(cfg["normalization"]["state"])
    results = {}
    for backend in args.backends.split(","):
        policy = imitdiff.Policy.load(args.policy, backend=backend)
        for sampler in args.samplers.split(","):
            policy.set_sampler(sampler)
            errs = []
            for i in idx:
                obs = {c: (data[c][i], list(data[f"masks_{c}"][i])) for c in cfg["cameras"]}
                state = torch.from_numpy(data["state"][i].astype(np.float32))
                noise = torch.randn((1, 1, head["chunk_len"], head["action_dim"]), generator=gen)
                with torch.no_grad():
                    f_sem = nets["perception"](*mp.preprocess(cfg, obs))
                    spec = mp.CTM if sampler == "ctm" else mp.EDM_HEUN_18
                    want, _ = mp.act(cfg, nets, [(f_sem, state * s_scale + s_off)], spec, noise)
                policy.reset()
                got = policy.act(images={c: obs[c][0] for c in cfg["cameras"]},
                                 masks={c: obs[c][1] for c in cfg["cameras"]}, state=data["state"][i],
                                 noise=noise.numpy())
                errs.append(float(np.linalg.norm(got - want[0].numpy()) / np.linalg.norm(want[0].numpy())))
            results[f"{policy.backend} {sampler}"] = dict(max=max(errs), median=float(np.median(errs)))
            print(f"{policy.backend:<48} {sampler:<9} relative L2: median {np.median(errs):.2e}, max {max(errs):.2e}"
                  f" over {len(errs)} observations")
    worst = max(r["max"] for r in results.values())
    print(f"worst {worst:.2e} ({'within' if worst <= 1e-3 else 'ABOVE'} the 1e-3 the issue asks)")
    sys.exit(0 if worst <= 1e-3 else 1)


if __name__ == "__main__":
    main()
