#!/usr/bin/env python3
"""Renders one real observation from Meta-World v3 pick-place for the demo policy (weights/demo/sample/): a front
(corner) frame and a wrist (gripperPOV) frame, ground-truth binary masks of the task objects from MuJoCo's
segmentation rendering, the proprio state the policy sees (hand xyz + gripper opening, Meta-World's obs[:4]) and
each camera's 3x4 projection matrix, taken a few steps into a scripted-expert episode so that the gripper is in
view. It checks the projection against the segmentation: the object's centre must land on its own mask.
Needs `pip install metaworld==3.1.1` (see tools/requirements.txt); renders offscreen through EGL.
Usage: python tools/make_sample_observation.py [--out weights/demo/sample] [--seed 0] [--step 25] [--check DIR]
"""
import argparse
import importlib.metadata
import json
import os
import sys

os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is imported; Mesa's software EGL is enough

import metaworld  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from metaworld.policies import SawyerPickPlaceV3Policy  # noqa: E402
from PIL import Image, ImageDraw  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from metaworld_env import CAMERAS, TASKS, fast_renderer, look_at, project, projection  # noqa: E402

TASK = "pick-place-v3"
# Meta-World's stock corner cameras render upside down in v3, so `corner` is re-aimed: from the front right of the
# table, down at the object's area (the pick-place view of tools/metaworld_env.py).
FRONT_EYE, FRONT_TARGET = np.array(TASKS["pick-place"].eye), np.array(TASKS["pick-place"].target)


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--out", default="weights/demo/sample")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--step", type=int, default=25, help="expert steps before the observation")
    parser.add_argument("--check", help="also write frames with the projected hand and object drawn in, here")
    # Square like the training renders (tools/metaworld_env.py): a camera of another aspect sees another field of
    # view, which the runtime would stretch to the square. Any size works; the runtime resizes each axis.
    parser.add_argument("--size", default="256x256", help="WIDTHxHEIGHT of the frames")
    args = parser.parse_args()
    W, H = (int(v) for v in args.size.split("x"))

    mt = metaworld.MT1(TASK, seed=args.seed)
    env = mt.train_classes[TASK]()
    env.set_task(mt.train_tasks[0])
    obs, _ = env.reset(seed=args.seed)
    expert = SawyerPickPlaceV3Policy()
    for _ in range(args.step):
        obs, *_ = env.step(expert.get_action(obs))
    model, data = env.model, env.data
    look_at(model, "corner", FRONT_EYE, FRONT_TARGET)
    mujoco.mj_forward(model, data)  # camera poses follow the new model values only after a forward pass

    renderer = fast_renderer(model, H, W)  # no multisampling (exact masks), shadows or reflections
    obj_body, goal_site = model.body("obj").id, model.site("goal").id
    points = {"hand": obs[:3], "obj": data.body("obj").xpos.copy(), "goal": data.site("goal").xpos.copy()}

    os.makedirs(args.out, exist_ok=True)
    cameras = {}
    for name, cam in CAMERAS.items():
        renderer.update_scene(data, camera=cam)
        frame = renderer.render()
        renderer.enable_segmentation_rendering()
        renderer.update_scene(data, camera=cam)
        seg = renderer.render()  # [H, W, 2]: (object id, object type), -1 on the background
        renderer.disable_segmentation_rendering()
        ids, types = seg[..., 0], seg[..., 1]
        geom = types == mujoco.mjtObj.mjOBJ_GEOM
        masks = {"obj": geom & (model.geom_bodyid[np.where(geom, ids, 0)] == obj_body),
                 "goal": (types == mujoco.mjtObj.mjOBJ_SITE) & (ids == goal_site)}
        p = projection(model, data, cam, W, H)
        # The check: each visible object's centre projects onto its own mask, near the mask's centroid.
        assert masks["obj"].any(), f"{name}: the object is not in view"
        for obj, mask in masks.items():
            if not mask.any():
                continue
            uv = project(p, points[obj])
            inside = 0 <= uv[0] < W and 0 <= uv[1] < H and mask[int(uv[1]), int(uv[0])]
            ys, xs = np.nonzero(mask)
            print(f"{name} ({cam}) {obj}: centre projects to ({uv[0]:.1f}, {uv[1]:.1f}), mask centroid "
                  f"({xs.mean() + 0.5:.1f}, {ys.mean() + 0.5:.1f}), {mask.sum()} px, on its mask: {bool(inside)}")
            assert inside, f"{name}: the projected {obj} centre misses its mask"
        u, v = project(p, points["hand"])
        print(f"{name} ({cam}) hand: projects to ({u:.1f}, {v:.1f})")

        Image.fromarray(frame).save(os.path.join(args.out, f"{name}.png"))
        files, objects = [], []
        for obj, m in masks.items():
            if m.any():  # the goal is a small sphere, not seen from every camera
                files.append(f"{name}_{obj}.png")
                objects.append(obj)
                Image.fromarray(m.astype(np.uint8) * 255).save(os.path.join(args.out, files[-1]))
        cameras[name] = {"frame": f"{name}.png", "masks": files, "objects": objects, "mujoco_camera": cam,
                         "projection": [[round(float(v), 6) for v in row] for row in p]}
        if args.check:
            os.makedirs(args.check, exist_ok=True)
            img = Image.fromarray(frame)
            draw = ImageDraw.Draw(img)
            for label, x in points.items():
                u, v = project(p, x)
                draw.ellipse([u - 3, v - 3, u + 3, v + 3], outline=(255, 255, 0))
                draw.text((u + 5, v - 5), label, fill=(255, 255, 0))
            img.save(os.path.join(args.check, f"{name}_check.png"))

    renderer.close()  # now: left to the garbage collector, it fails against a torn-down EGL display at exit
    meta = {"source": f"metaworld {importlib.metadata.version('metaworld')} {TASK}, seed {args.seed}, step {args.step} of the "
                      "scripted expert (SawyerPickPlaceV3Policy)",
            "state": [round(float(v), 6) for v in obs[:4]],
            "cameras": cameras}
    with open(os.path.join(args.out, "observation.json"), "w") as f:
        json.dump(meta, f, indent=2)
        f.write("\n")
    print(f"wrote {args.out}: state {meta['state']}, cameras {list(cameras)}")


if __name__ == "__main__":
    main()
