#!/usr/bin/env python3
"""Scripted-expert demonstrations in Meta-World v3 through ImitDiffEnv (tools/sim/metaworld_env.py), kept only when the
episode succeeds. One compressed file per task and level, <out>/<task>/<level>[_<variant>].npz:
  front, wrist               uint8 [N, S, S, 3]
  masks_front, masks_wrist   uint8 [N, K, S, S], 0/255, K task objects in the order of the sidecar's mask_objects
  state                      float32 [N, 4]   hand xyz + gripper opening
  action                     float32 [N, 4]   the expert's action at that step, clipped to [-1, 1] as the env does
  episode_ends               int64 [E]        cumulative end index of each episode (Diffusion Policy's replay buffer)
  seeds                      int64 [E]        reset seed of each episode: ImitDiffEnv(...).reset(seed) replays it
  distractors                int64 [E]        distractor objects placed in each episode (0 when clean)
  projection_front           float32 [3, 4]   the fixed front camera's projection (the wrist's moves: not stored)
and a JSON sidecar <level>.json with what made it. Also writes <out>/preview_<task>_<level>.png: frames of both
cameras with the masks outlined. Files that exist are skipped unless --force.
Usage: python tools/sim/collect_demos.py --tasks pick-place,drawer-open,button-press --levels clean --episodes 100
       [--size 128] [--out data/metaworld] [--variant shape|size|color] [--seed 0] [--force]
"""
import argparse
import datetime
import importlib.metadata
import json
import os
import sys
import time
import zipfile

import numpy as np
from PIL import Image
from tqdm import tqdm

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # the repository root
sys.path.insert(0, ROOT)  # for the tools.<folder>.<module> imports
from tools.sim.metaworld_env import CAMERAS, LEVELS, TASKS, VARIANTS, ImitDiffEnv  # noqa: E402

OUTLINE = [(255, 255, 0), (0, 255, 255), (255, 0, 255)]  # mask k's outline colour in the previews
STEP_KEYS = ["front", "wrist", "masks_front", "masks_wrist", "state", "action"]  # the per-step arrays of a file


def record_step(episode, obs, action):
    """Appends one step (its cameras, masks and state, and the action taken on it) to an episode's STEP_KEYS lists."""
    for cam in CAMERAS:
        episode[cam].append(obs[cam])
        episode[f"masks_{cam}"].append(np.stack(obs["masks"][cam]))
    episode["state"].append(obs["state"])
    episode["action"].append(action)


def save_npz(path, arrays):
    """np.savez_compressed, but concatenating one array at a time: peak memory is the episodes plus one array."""
    tmp = path + ".tmp"
    with zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as zf:
        for key in list(arrays):
            value = arrays.pop(key)
            arr = np.concatenate(value) if isinstance(value, list) else np.asarray(value)
            with zf.open(key + ".npy", "w", force_zip64=True) as f:
                np.lib.format.write_array(f, np.ascontiguousarray(arr), allow_pickle=False)
            del arr, value
    os.replace(tmp, path)  # never leaves a half-written file where a resumed run would skip it


def collect(task, level, variant, episodes, size, seed, pbar):
    """Runs the expert from seed upwards until `episodes` successes; returns the arrays and the attempt count."""
    env = ImitDiffEnv(task, level, variant, seed=seed, size=size)
    data = {k: [] for k in STEP_KEYS}
    ends, seeds, lengths, distractors, attempts, sim_time = [], [], [], [], 0, 0.0
    projection_front = None
    while len(ends) < episodes:
        if attempts >= 2 * episodes + 10:  # the expert should not fail this often: stop instead of looping on
            raise RuntimeError(f"{task} {level} {variant}: {len(ends)} successes in {attempts} attempts")
        attempts += 1
        ep = {k: [] for k in STEP_KEYS}
        obs, done, success = env.reset(), False, False
        t0 = time.perf_counter()
        while not done:
            action = env.expert_action(obs)
            record_step(ep, obs, action)
            projection_front = obs["projection"]["front"]
            obs, success, done = env.step(action)
        sim_time += time.perf_counter() - t0
        pbar.set_postfix(task=task, level=level, attempts=attempts, last=env.steps)
        if not success:
            continue
        for k in STEP_KEYS:
            data[k].append(np.stack(ep[k]))
        lengths.append(env.steps)
        ends.append((ends[-1] if ends else 0) + env.steps)
        seeds.append(env.episode_seed)
        distractors.append(env.distractors)
        pbar.update(1)
    names = env.mask_names
    env.close()
    data["episode_ends"] = np.array(ends, np.int64)
    data["seeds"] = np.array(seeds, np.int64)
    data["distractors"] = np.array(distractors, np.int64)
    data["projection_front"] = projection_front.astype(np.float32)
    return data, {"attempts": attempts, "lengths": lengths, "mask_objects": names,
                  "steps_per_second": round(sum(lengths) / sim_time, 1)}


def outline(mask):
    m = mask > 0
    inner = m.copy()
    inner[1:-1, 1:-1] = m[1:-1, 1:-1] & m[:-2, 1:-1] & m[2:, 1:-1] & m[1:-1, :-2] & m[1:-1, 2:]
    return m & ~inner


def preview(npz_path, png_path, n_episodes=3, n_frames=4, scale=2):
    """Rows: episodes; columns: n_frames evenly through the episode, front then wrist, masks outlined."""
    z = np.load(npz_path)
    ends = z["episode_ends"]
    arrays = {key: z[key] for key in [*CAMERAS, *(f"masks_{c}" for c in CAMERAS)]}  # each z[key] decompresses
    rows = []
    for e in range(min(n_episodes, len(ends))):
        start = ends[e - 1] if e else 0
        tiles = []
        for cam in CAMERAS:
            for i in np.linspace(start, ends[e] - 1, n_frames).astype(int):
                img = arrays[cam][i].copy()
                for k, mask in enumerate(arrays[f"masks_{cam}"][i]):
                    img[outline(mask)] = OUTLINE[k % len(OUTLINE)]
                tiles.append(np.kron(img, np.ones((scale, scale, 1), np.uint8)))
            tiles.append(np.full((tiles[-1].shape[0], 6, 3), 255, np.uint8))  # gap between the cameras
        rows.append(np.concatenate(tiles[:-1], 1))
    Image.fromarray(np.concatenate(rows, 0)).save(png_path)


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--tasks", default="pick-place,drawer-open,button-press")
    parser.add_argument("--levels", default="clean")
    parser.add_argument("--variant", choices=["shape", "size", "color"])
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--size", type=int, default=128)
    parser.add_argument("--seed", type=int, default=0, help="first reset seed; failed seeds are skipped")
    parser.add_argument("--out", default="data/metaworld")
    parser.add_argument("--force", action="store_true", help="recollect files that exist")
    args = parser.parse_args()
    tasks, levels = args.tasks.split(","), args.levels.split(",")
    for t in tasks:
        assert t in TASKS, f"unknown task {t}; known: {list(TASKS)}"
        assert args.variant is None or (t, args.variant) in VARIANTS, f"no variant {args.variant} for {t}"
    for lv in levels:
        assert lv in LEVELS, f"unknown level {lv}; known: {LEVELS}"
    jobs = []
    for t in tasks:
        for lv in levels:
            name = lv + (f"_{args.variant}" if args.variant else "")
            path = os.path.join(args.out, t, name + ".npz")
            if os.path.exists(path) and not args.force:
                print(f"{path} exists, skipped (--force to recollect)")
            else:
                jobs.append((t, lv, name, path))
    pbar = tqdm(total=len(jobs) * args.episodes, unit="episode")
    for t, lv, name, path in jobs:
        os.makedirs(os.path.dirname(path), exist_ok=True)
        t0 = time.perf_counter()
        data, info = collect(t, lv, args.variant, args.episodes, args.size, args.seed, pbar)
        n = int(data["episode_ends"][-1])
        save_npz(path, data)
        seconds = time.perf_counter() - t0
        meta = {"task": t, "metaworld_env": TASKS[t].env, "level": lv, "variant": args.variant,
                "variant_does": VARIANTS.get((t, args.variant)), "size": args.size,
                "cameras": CAMERAS, "front_camera_eye": TASKS[t].eye, "front_camera_target": TASKS[t].target,
                "mask_objects": info["mask_objects"], "episodes": args.episodes, "attempts": info["attempts"],
                "frames": n, "episode_length": {"min": min(info["lengths"]), "mean": round(n / args.episodes, 1),
                                                "max": max(info["lengths"])},
                "max_steps": TASKS[t].max_steps, "expert": TASKS[t].expert.__name__,
                "steps_per_second": info["steps_per_second"], "collection_seconds": round(seconds, 1),
                "bytes": os.path.getsize(path), "metaworld": importlib.metadata.version("metaworld"),
                "mujoco": importlib.metadata.version("mujoco"),
                "collected": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")}
        with open(path[:-4] + ".json", "w") as f:
            json.dump(meta, f, indent=2)
            f.write("\n")
        preview(path, os.path.join(args.out, f"preview_{t}_{name}.png"))
        tqdm.write(f"{path}: {args.episodes} episodes from {info['attempts']} attempts, {n} frames, "
                   f"{meta['bytes'] / 2**20:.1f} MiB, {seconds:.0f} s ({info['steps_per_second']} steps/s)")
    pbar.close()


if __name__ == "__main__":
    main()
