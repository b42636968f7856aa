#!/usr/bin/env python3
"""Renders one real observation for the demo policy (weights/demo/sample/): a step of a scripted-expert episode in
tools/sim/metaworld_env.py's ImitDiffEnv, the scene the shipped policy was trained and evaluated on. Writes each
camera's frame, the ground-truth masks of the task objects (one per object, in the task's mask order, empty where it is
out of view), each camera's 3x4 projection matrix and the proprio state (hand xyz + gripper opening) as
observation.json, the format `imitdiff run --obs` reads. It checks the projection against the segmentation: the hand's
projection must land inside the front frame, and each visible body's geoms on or near its own mask.
Needs `pip install metaworld==3.1.1` (see tools/requirements.txt); renders offscreen through EGL.
Usage: python tools/sim/make_sample_observation.py [--task button-press] [--level clean] [--seed 10000] [--step 20]
       [--size 128] [--out weights/demo/sample]
"""
import argparse
import importlib.metadata
import json
import os
import sys

os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is imported; Mesa's software EGL is enough

import numpy as np  # noqa: E402
from PIL import Image  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # the repository root
sys.path.insert(0, ROOT)  # for the tools.<folder>.<module> imports
from tools.sim.metaworld_env import CAMERAS, LEVELS, TASKS, ImitDiffEnv, project  # noqa: E402


def check_projection(env, obs, camera):
    """The projection matrix against the segmentation: for each visible body, the centre of one of its geoms lands
    within 4 px of the mask's bounding box (a body's own origin need not lie on any of its geoms)."""
    p, size, m, d = obs["projection"][camera], env.size, env.model, env.env.data
    for (name, kind), mask in zip(env.spec.masks, obs["masks"][camera]):
        if kind != "body" or not mask.any():
            continue
        ys, xs = np.nonzero(mask)
        uvs = [project(p, d.geom_xpos[g]) for g in np.nonzero(m.geom_bodyid == m.body(name).id)[0]]
        near = [(u, v) for u, v in uvs if xs.min() - 4 <= u <= xs.max() + 4 and ys.min() - 4 <= v <= ys.max() + 4]
        print(f"{camera}: {name} mask x {xs.min()}-{xs.max()}, y {ys.min()}-{ys.max()} ({mask.astype(bool).sum()} "
              f"px); {len(near)} of its {len(uvs)} geom centres project onto it")
        if not near:
            raise SystemExit(f"{camera}: no geom centre of {name} projects onto its mask: the projection is wrong")
    u, v = project(p, obs["state"][:3])
    print(f"{camera}: hand projects to ({u:.1f}, {v:.1f})")
    if camera == "front" and not (0 <= u < size and 0 <= v < size):
        raise SystemExit("front: the hand projects outside the frame: the projection is wrong")


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="button-press", choices=list(TASKS))
    parser.add_argument("--level", default="clean", choices=LEVELS)
    parser.add_argument("--seed", type=int, default=10_000, help="episode seed (10,000+: not a training seed)")
    parser.add_argument("--step", type=int, default=20, help="expert steps before the observation")
    parser.add_argument("--size", type=int, default=128, help="square frames, as the training data's")
    parser.add_argument("--out", default="weights/demo/sample")
    args = parser.parse_args()

    env = ImitDiffEnv(args.task, args.level, seed=args.seed, size=args.size)
    obs = env.reset(args.seed)
    for _ in range(args.step):
        obs, _, done = env.step(env.expert_action(obs))
        if done:
            raise SystemExit(f"the episode ended before step {args.step}; take an earlier --step")
    os.makedirs(args.out, exist_ok=True)
    cameras = {}
    for camera, mujoco_camera in CAMERAS.items():
        check_projection(env, obs, camera)
        Image.fromarray(obs[camera]).save(os.path.join(args.out, f"{camera}.png"))
        files = []
        for name, mask in zip(env.mask_names, obs["masks"][camera]):
            files.append(f"{camera}_{name}.png")
            Image.fromarray(mask).save(os.path.join(args.out, files[-1]))
        cameras[camera] = {"frame": f"{camera}.png", "masks": files, "objects": env.mask_names,
                           "mujoco_camera": mujoco_camera,
                           "projection": [[round(float(v), 6) for v in row] for row in obs["projection"][camera]]}
    env.close()
    meta = {"source": f"metaworld {importlib.metadata.version('metaworld')} {env.spec.env} ({args.level}) through "
                      f"tools/sim/metaworld_env.py, seed {args.seed}, step {args.step} of the scripted expert "
                      f"({env.spec.expert.__name__})",
            "state": [round(float(v), 6) for v in obs["state"]],
            "cameras": cameras}
    with open(os.path.join(args.out, "observation.json"), "w") as f:
        json.dump(meta, f, indent=2)
        f.write("\n")
    print(f"wrote {args.out}: state {meta['state']}, cameras {list(cameras)}")


if __name__ == "__main__":
    main()
