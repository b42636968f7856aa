#!/usr/bin/env python3
"""ImitDiffEnv: Meta-World v3 tasks as the ImitDiff policy sees them, for collecting demonstrations
(tools/sim/collect_demos.py) and for closed-loop evaluation.

obs = {"front", "wrist": uint8 [S, S, 3] (square renders), "masks": {"front", "wrist": [uint8 [S, S] 0/255, one per
task object, fixed order: TASKS[task].masks]}, "state": float32 [4] (hand xyz + gripper opening, Meta-World's
obs[:4]), "projection": {"front", "wrist": float64 [3, 4]} ([u w, v w, w] = P [x, y, z, 1] in pixels),
"sim": Meta-World's own float64 [39] observation (the scripted expert reads it; a policy must not)}.

Levels (applied at reset, from the episode seed): `clean`; `mild`: 2-3 movable distractor objects on the table away
from the task objects' path, table and floor tinted a little; `severe`: 4-8 distractors of which 1-3 are static,
visual-only occluders on the table between the front camera and the task objects, the rest movable; table, floor,
walls and sky re-textured with random strong patterns and the lights recoloured. Distractors are never in the
masks. Variants (held-out objects for zero-shot tests, built into the model): see VARIANTS.
Usage: python tools/sim/metaworld_env.py [--task pick-place] [--level severe] [--variant shape] [--seed 0]
       (one expert episode; prints success, steps and fps)
"""
import argparse
import os
import time
from dataclasses import dataclass

os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is imported; Mesa's software EGL is enough

import metaworld  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from metaworld import policies  # noqa: E402
from metaworld.env_dict import ALL_V3_ENVIRONMENTS  # noqa: E402

GEOM, SITE = int(mujoco.mjtObj.mjOBJ_GEOM), int(mujoco.mjtObj.mjOBJ_SITE)  # ints: comparing to the enum is slow
HIDDEN = 5  # geom/site group not rendered (mjvOption shows groups 0-2)
CAMERAS = {"front": "corner", "wrist": "gripperPOV"}  # policy camera -> MuJoCo camera


@dataclass(frozen=True)
class Task:
    env: str  # Meta-World v3 name
    expert: type
    max_steps: int  # the expert succeeds within ~50-95 steps (measured): this leaves it more than 1.5x
    masks: tuple  # ((name, "body" | "site"), ...): mask k = geoms of that body (not its children), or the site
    eye: tuple  # front camera, re-aimed (the stock corner cameras render upside down in v3)
    target: tuple


# pick-place keeps the view of tools/sim/make_sample_observation.py (from the far front right of the table); the drawer
# handle and the button face the robot, so for those the camera looks from the robot's right instead.
TASKS = {
    "pick-place": Task("pick-place-v3", policies.SawyerPickPlaceV3Policy, 150, (("obj", "body"), ("goal", "site")),
                       (0.6, 1.1, 0.55), (0.0, 0.7, 0.12)),
    "drawer-open": Task("drawer-open-v3", policies.SawyerDrawerOpenV3Policy, 200,
                        (("drawer_link", "body"), ("drawercase_link", "body")), (0.5, 0.2, 0.7), (0.0, 0.7, 0.1)),
    "button-press": Task("button-press-v3", policies.SawyerButtonPressV3Policy, 150,
                         (("button", "body"), ("buttonbox", "body")), (0.5, 0.2, 0.7), (0.0, 0.7, 0.1)),
}
LEVELS = ("clean", "mild", "severe")

# What each held-out variant changes; a (task, variant) pair missing here is refused.
VARIANTS = {
    ("pick-place", "shape"): "the cylinder block becomes a cube of the same width (half-size 0.02)",
    ("pick-place", "size"): "the block is 1.25x larger (radius and half-height 0.025)",
    ("pick-place", "color"): "the red block becomes yellow",
    ("button-press", "shape"): "the round red button cap becomes a square one",
    ("button-press", "size"): "the button cap is 1.5x wider",
    ("button-press", "color"): "the red button becomes blue",
    ("drawer-open", "shape"): "the round U-shaped handle becomes a square-section one",
    ("drawer-open", "size"): "the handle is 1.4x larger (wider, thicker, sticking out further)",
    ("drawer-open", "color"): "the green drawer becomes purple and its white handle orange",
}


def look_at(model, cam, eye, target):
    """Points a fixed camera (MuJoCo cameras look along their -z, y up) from eye at target, z up."""
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    z = eye - target
    z /= np.linalg.norm(z)
    x = np.cross([0.0, 0.0, 1.0], z)
    x /= np.linalg.norm(x)
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.stack([x, np.cross(z, x), z], 1).flatten())
    i = model.camera(cam).id
    model.cam_pos[i], model.cam_quat[i] = eye, quat


def projection(model, data, cam, width, height):
    """P (3x4) with [u w, v w, w] = P [x, y, z, 1]: pixels of the rendered image, u right, v down, origin at the
    top-left corner. MuJoCo's fovy is vertical; pixels are square."""
    i = model.camera(cam).id
    rot, pos = data.cam_xmat[i].reshape(3, 3), data.cam_xpos[i]  # columns: the camera's x, y, z in the world
    f = height / 2 / np.tan(np.radians(model.cam_fovy[i]) / 2)
    # camera coordinates c = R^T (p - pos); depth w = -c_z; u = W/2 + f c_x / w, v = H/2 - f c_y / w.
    k = np.array([[f, 0, -width / 2], [0, -f, -height / 2], [0, 0, -1.0]])
    return k @ np.hstack([rot.T, -rot.T @ pos[:, None]])


def project(p, x):
    u, v, w = p @ np.append(x, 1.0)
    return np.array([u / w, v / w])


def fast_renderer(model, height, width):
    """No multisampling (masks must be exact), no shadows or reflections: ~10x faster in software GL."""
    model.vis.quality.offsamples = 0
    renderer = mujoco.Renderer(model, height, width)
    for flag in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION):
        renderer.scene.flags[flag] = 0
    return renderer


# ---- model edits (MjSpec, before compiling) ----
N_MOVABLE, N_OCCLUDER = 6, 3  # distractor pool; the level decides at each reset how many are shown
PARK = np.array([2.0, -1.0, -0.9])  # unused movable distractors rest on the floor here, out of every view


def add_distractor_pool(spec):
    """Movable distractors (free joint, explicit mass and inertia: their shape changes per episode) and static
    visual-only occluders. Shapes, sizes, colours and poses are set at reset; all start hidden and parked."""
    for i in range(N_MOVABLE):
        body = spec.worldbody.add_body(name=f"distractor{i}", pos=PARK + [0.3 * i, 0, 0.05])
        body.add_freejoint()
        body.explicitinertial, body.mass, body.inertia, body.ipos = True, 0.1, [5e-5] * 3, [0, 0, 0]
        body.add_geom(name=f"distractor{i}", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.03, 0.03, 0.03],
                      group=HIDDEN, condim=3, friction=[1, 0.005, 0.0001], rgba=[1, 1, 1, 1])
    for i in range(N_OCCLUDER):
        body = spec.worldbody.add_body(name=f"occluder{i}", pos=[0, 0, -2.0])
        body.add_geom(name=f"occluder{i}", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.03, 0.03, 0.03],
                      group=HIDDEN, contype=0, conaffinity=0, rgba=[1, 1, 1, 1])


def apply_variant(spec, task, variant, original):
    """Held-out task objects (VARIANTS). `original` is the unedited compiled model: bodies whose inertia comes
    from their geoms keep the original mass and centre of mass, because Meta-World and its experts read object
    positions from the body's centre of mass."""
    if (task, variant) not in VARIANTS:
        raise ValueError(f"no variant {variant!r} for {task}; there are {sorted(v for t, v in VARIANTS if t == task)}")
    box, cyl = mujoco.mjtGeom.mjGEOM_BOX, mujoco.mjtGeom.mjGEOM_CYLINDER
    if task == "pick-place":
        g = spec.geom("objGeom")
        if variant == "shape":
            g.type, g.size = box, [0.02, 0.02, 0.02]
        elif variant == "size":
            g.size = [0.025, 0.025, 0]
        else:
            g.rgba = [1.0, 0.85, 0.0, 1]
    elif task == "button-press":
        cap = spec.geom("btnGeom")  # visual mesh; the collision cap is the cylinder at the same y
        col = next(g for g in spec.body("button").geoms if g.type == cyl and abs(g.pos[1] + 0.183) < 1e-6)
        if variant == "shape":  # both keep their euler (x, 90 deg): local z is the button's axis
            cap.type, cap.meshname, cap.size, cap.pos = box, "", [0.04, 0.04, 0.011], [0, -0.183, 0]
            col.type, col.size = box, [0.04, 0.04, 0.011]
        elif variant == "size":
            scaled = spec.add_mesh(name="stopbutton_wide", file=spec.mesh("stopbutton").file,
                                   scale=np.array(spec.mesh("stopbutton").scale) * [1.5, 1.5, 1])
            cap.meshname = scaled.name
            col.size = [0.043 * 1.5, 0.011, 0]
        else:
            spec.material("btn_red").rgba = [0.1, 0.3, 0.9, 1]
    else:  # drawer-open
        link = spec.body("drawer_link")
        handle = spec.geom("objGeom")  # the handle's visual mesh, at y -0.114 in drawer_link
        caps = [g for g in link.geoms if g.type == mujoco.mjtGeom.mjGEOM_CAPSULE]  # its collision: 2 posts, 1 bar
        if variant in ("shape", "size"):
            # keep the link's original mass and centre of mass (geom masses and positions change below)
            b = original.body("drawer_link")
            link.explicitinertial, link.mass, link.ipos = True, float(b.mass[0]), b.ipos.copy()
            link.inertia, link.iquat = b.inertia.copy(), b.iquat.copy()
        if variant == "shape":
            handle.delete()
            parts = [([-0.05, -0.12, 0], [0.012, 0.03, 0.012]), ([0.05, -0.12, 0], [0.012, 0.03, 0.012]),
                     ([0, -0.15, 0], [0.062, 0.012, 0.012])]
            for g in caps:
                g.delete()
            for k, (pos, size) in enumerate(parts):
                link.add_geom(name="objGeom" if k == 0 else f"handle{k}", type=box, pos=pos, size=size,
                              material="drawer_white", contype=1, conaffinity=1, condim=3, mass=0.06)
        elif variant == "size":
            s = 1.4
            scaled = spec.add_mesh(name="drawerhandle_big", file=spec.mesh("drawerhandle").file,
                                   scale=np.array(spec.mesh("drawerhandle").scale) * s)
            handle.meshname = scaled.name
            for g in caps:  # scale about the handle's origin (0, -0.114, 0)
                g.pos = np.array([0, -0.114, 0]) + s * (np.array(g.pos) - [0, -0.114, 0])
                g.size = np.array(g.size) * s
        else:
            spec.material("drawer_beige").rgba = [0.55, 0.3, 0.7, 1]
            spec.material("drawer_white").rgba = [1.0, 0.55, 0.1, 1]


def make_env_class(task, variant):
    """The Meta-World env class with its model built through MjSpec: the distractor pool always (so that every
    level has the same model layout), and the variant's edits."""
    base = ALL_V3_ENVIRONMENTS[TASKS[task].env]

    def _initialize_simulation(self):
        spec = mujoco.MjSpec.from_file(self.fullpath)
        add_distractor_pool(spec)
        if variant is not None:
            apply_variant(spec, task, variant, mujoco.MjModel.from_xml_path(self.fullpath))
        model = spec.compile()
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, self.width)
        model.vis.global_.offheight = max(model.vis.global_.offheight, self.height)
        return model, mujoco.MjData(model)

    return type(f"ImitDiff{base.__name__}", (base,), {"_initialize_simulation": _initialize_simulation})


# ---- per-episode randomisation (levels) ----
# Movable distractors go where no task object or expert path can be: |x| >= 0.24 (task objects and goals lie in
# |x| <= 0.1 and the 0.12-wide box/drawer in |x| <= 0.22 only behind y 0.7), inside the table's retaining walls.
TABLE_X, TABLE_Y = (0.24, 0.55), (0.4, 0.93)


def random_colour(rng, vivid=True):
    h, s, v = rng.uniform(), rng.uniform(0.6, 1.0) if vivid else rng.uniform(0, 0.3), rng.uniform(0.35, 1.0)
    k = (np.array([5, 3, 1]) + h * 6) % 6
    return v - v * s * np.clip(np.minimum(k, 4 - k), 0, 1)


def random_pattern(rng, h, w):
    """A strong texture: checker, stripes, smooth blobs or a flat colour, in random vivid colours."""
    kind = rng.integers(4)
    y, x = np.mgrid[0:h, 0:w] / max(h, w)
    c = np.stack([random_colour(rng, vivid=rng.uniform() < 0.8) for _ in range(3)])
    if kind == 0:
        n = rng.integers(4, 24)
        idx = ((x * n).astype(int) + (y * n).astype(int)) % 2
    elif kind == 1:
        a, n = rng.uniform(0, np.pi), rng.integers(3, 20)
        idx = ((np.cos(a) * x + np.sin(a) * y) * n).astype(int) % 3
    elif kind == 2:
        f = rng.uniform(2, 8, size=(3, 2))
        ph = rng.uniform(0, 2 * np.pi, size=(3, 2))
        v = sum(np.sin(2 * np.pi * f[i, 0] * x + ph[i, 0]) * np.sin(2 * np.pi * f[i, 1] * y + ph[i, 1])
                for i in range(3))
        idx = np.digitize(v, [-0.5, 0.5])
    else:
        idx = np.zeros((h, w), int)
    return (c[idx] * 255).astype(np.uint8)


def primitive_bounds(gtype, size):
    """(rbound, aabb half-extents) the compiler would give a primitive: needed when its type or size changes."""
    r, h = size[0], size[1]
    if gtype == mujoco.mjtGeom.mjGEOM_BOX:
        return np.linalg.norm(size), np.array(size)
    if gtype == mujoco.mjtGeom.mjGEOM_CYLINDER:
        return np.hypot(r, h), np.array([r, r, h])
    if gtype == mujoco.mjtGeom.mjGEOM_CAPSULE:
        return r + h, np.array([r, r, r + h])
    if gtype == mujoco.mjtGeom.mjGEOM_ELLIPSOID:
        return max(size), np.array(size)
    return r, np.array([r, r, r])  # sphere


class ImitDiffEnv:
    """One Meta-World v3 task with two square cameras, ground-truth masks, a distraction level and an optional
    held-out variant. reset(seed) with the same seed gives the same episode; reset() uses seed, seed+1, ..."""

    def __init__(self, task, level="clean", variant=None, seed=0, size=128):
        if task not in TASKS:
            raise ValueError(f"unknown task {task!r}; known: {list(TASKS)}")
        if level not in LEVELS:
            raise ValueError(f"unknown level {level!r}; known: {LEVELS}")
        self.task, self.level, self.variant, self.size = task, level, variant, size
        self.spec = TASKS[task]
        self.max_steps = self.spec.max_steps
        self.next_seed = seed
        self.episode_seed = None
        self.env = make_env_class(task, variant)()
        # Meta-World's way to a task: set_task (which also makes the goal observable), then unfreeze the random
        # placement and draw it from the env's own seeded generator at each reset.
        self.env.set_task(metaworld.MT1(self.spec.env, seed=0).train_tasks[0])
        self.env._freeze_rand_vec, self.env.seeded_rand_vec = False, True
        self.env.max_path_length = max(self.env.max_path_length, self.max_steps)
        m = self.model = self.env.model
        look_at(m, CAMERAS["front"], self.spec.eye, self.spec.target)
        # Only the pick-place goal sphere is a visible marker; every other site (drawer goal, button markers, the
        # robot's own) is hidden, so images show nothing a real scene would not.
        for i in range(m.nsite):
            if not (task == "pick-place" and m.site(i).name == "goal"):
                m.site_group[i] = HIDDEN
        self.mask_names = [name for name, _ in self.spec.masks]
        # lookup tables: segmentation (id, type) -> mask index + 1 (0: none)
        self._geom_lut = np.zeros(m.ngeom + 1, np.int32)  # index id + 1 (background id is -1)
        self._site_lut = np.zeros(m.nsite + 1, np.int32)
        for k, (name, kind) in enumerate(self.spec.masks):
            if kind == "body":
                self._geom_lut[1:][m.geom_bodyid == m.body(name).id] = k + 1
            else:
                self._site_lut[m.site(name).id + 1] = k + 1
        self.renderer = fast_renderer(m, size, size)
        self._pool = [m.body(f"distractor{i}").id for i in range(N_MOVABLE)]
        self._occluders = [m.body(f"occluder{i}").id for i in range(N_OCCLUDER)]
        self._originals = {"mat_rgba": m.mat_rgba.copy(), "light_diffuse": m.light_diffuse.copy(),
                           "tex_data": m.tex_data.copy()}
        # the distractors as compiled: restored before each reset (see reset)
        self._pool_fields = {f: getattr(m, f).copy() for f in ("geom_type", "geom_size", "geom_rbound", "geom_aabb",
                                                               "geom_rgba", "geom_group", "body_mass",
                                                               "body_inertia", "body_pos", "body_quat")}
        self.expert = self.spec.expert()
        self._sim_obs = None
        self.steps = 0
        self.distractors = 0  # how many distractor objects the last reset placed
        self.timing = {"physics": 0.0, "render": 0.0, "segment": 0.0}  # seconds, summed over steps (profiling)

    # -- episode --
    def seed(self, seed):
        """The seed the next reset() without one uses (then seed+1, ...)."""
        self.next_seed = int(seed)

    def reset(self, seed=None):
        if seed is None:
            seed, self.next_seed = self.next_seed, self.next_seed + 1
        self.episode_seed = int(seed)
        # Meta-World's reset simulates 50 steps with the distractors parked on the floor; MuJoCo solves all contacts
        # together, so what the last episode left there (shapes, masses) would change the arm in the last bits.
        # Back to the compiled model first: the same seed then gives the same episode in any env.
        for f, v in self._pool_fields.items():
            getattr(self.model, f)[:] = v
        self.env.seed(self.episode_seed)  # Meta-World draws object and goal placement from env.np_random
        self._sim_obs, _ = self.env.reset()
        self._distract(np.random.default_rng([self.episode_seed, LEVELS.index(self.level)]))
        mujoco.mj_forward(self.model, self.env.data)
        # Meta-World's reset_model moves some objects after its last forward pass (drawer-open's drawer), so its
        # observation shows them where they stood before: read the scene again (current and stacked frame alike).
        u = self.env.unwrapped
        fresh = u._get_curr_obs_combined_no_goal()
        self._sim_obs[:18] = self._sim_obs[18:36] = fresh
        u._prev_obs = fresh.copy()
        self.expert = self.spec.expert()
        self.steps = 0
        return self._observe()

    def step(self, action):
        action = np.clip(np.asarray(action, np.float32), -1.0, 1.0)
        t0 = time.perf_counter()
        self._sim_obs, _, _, _, info = self.env.step(action)
        self.timing["physics"] += time.perf_counter() - t0
        self.steps += 1
        success = bool(info["success"])
        return self._observe(), success, success or self.steps >= self.max_steps

    def expert_action(self, obs):
        """The Meta-World scripted expert's action for this observation, clipped to [-1, 1] as step() does."""
        return np.clip(self.expert.get_action(obs["sim"]), -1.0, 1.0).astype(np.float32)

    def close(self):
        self.renderer.close()  # now: left to the garbage collector, it fails against a torn-down EGL display
        self.env.close()

    # -- rendering --
    def _observe(self):
        m, d, r = self.model, self.env.data, self.renderer
        obs = {"masks": {}, "projection": {}, "state": self._sim_obs[:4].astype(np.float32),
               "sim": self._sim_obs.copy()}
        for name, cam in CAMERAS.items():
            t0 = time.perf_counter()
            r.update_scene(d, camera=cam)
            obs[name] = r.render()
            t1 = time.perf_counter()
            r.enable_segmentation_rendering()  # same scene, flags only: no second update_scene
            seg = r.render()
            r.disable_segmentation_rendering()
            ids, types = seg[..., 0] + 1, seg[..., 1]
            label = np.where(types == GEOM, self._geom_lut[np.where(types == GEOM, ids, 0)], 0)
            label = np.where(types == SITE, self._site_lut[np.where(types == SITE, ids, 0)], label)
            obs["masks"][name] = [((label == k + 1) * 255).astype(np.uint8) for k in range(len(self.mask_names))]
            obs["projection"][name] = projection(m, d, cam, self.size, self.size)
            t2 = time.perf_counter()
            self.timing["render"] += t1 - t0
            self.timing["segment"] += t2 - t1
        return obs

    # -- distraction --
    def _distract(self, rng):
        m, d = self.model, self.env.data
        m.mat_rgba[:] = self._originals["mat_rgba"]
        m.light_diffuse[:] = self._originals["light_diffuse"]
        textured = not np.array_equal(m.tex_data, self._originals["tex_data"])
        if textured:
            m.tex_data[:] = self._originals["tex_data"]
        # how many: mild 2-3 movable; severe 4-8 in all, 1-3 of them occluders. A distractor that finds no free,
        # visible spot is skipped and the next one of the pool tried, so the count is met whenever the pool allows.
        n_occ, n_total = {"mild": (0, rng.integers(2, 4)), "severe": (rng.integers(1, N_OCCLUDER + 1),
                                                                      rng.integers(4, 9))}.get(self.level, (0, 0))
        placed = []  # xy and radius of what is on the table, to keep distractors apart
        front = projection(m, d, CAMERAS["front"], self.size, self.size)

        def free_spot(sample, radius):
            """A sampled spot clear of the others and seen by the front camera (centre inside the middle 84%)."""
            for _ in range(200):
                xy = sample()
                u, v = project(front, [xy[0], xy[1], 0.02])
                if (all(np.linalg.norm(xy - p) > radius + r + 0.02 for p, r in placed)
                        and 0.08 * self.size < u < 0.92 * self.size and 0.08 * self.size < v < 0.92 * self.size):
                    placed.append((xy, radius))
                    return xy
            return None

        # occluders: static, visual only, on the table part of the way from the front camera to what it looks at
        eye, target = np.array(self.spec.eye[:2]), np.array(self.spec.target[:2])
        across = np.array([-(target - eye)[1], (target - eye)[0]]) / np.linalg.norm(target - eye)
        shapes = [mujoco.mjtGeom.mjGEOM_BOX, mujoco.mjtGeom.mjGEOM_CYLINDER, mujoco.mjtGeom.mjGEOM_SPHERE,
                  mujoco.mjtGeom.mjGEOM_CAPSULE, mujoco.mjtGeom.mjGEOM_ELLIPSOID]
        shown = 0
        for b in self._occluders:
            g = m.body_geomadr[b]
            xy = None
            if shown < n_occ:
                gtype = shapes[rng.integers(len(shapes))]
                size = rng.uniform(0.03, 0.06, 3)
                size[2] = rng.uniform(0.05, 0.12)  # tall enough to hide part of the scene behind
                if gtype in (mujoco.mjtGeom.mjGEOM_CYLINDER, mujoco.mjtGeom.mjGEOM_CAPSULE):
                    size[1:] = [size[2], 0]
                elif gtype == mujoco.mjtGeom.mjGEOM_SPHERE:
                    size[1:] = 0
                rb, half = primitive_bounds(gtype, size)
                xy = free_spot(lambda: np.clip(eye + rng.uniform(0.4, 0.7) * (target - eye)
                                               + rng.uniform(-0.1, 0.1) * across, [-0.62, 0.25], [0.62, 0.95]),
                               np.hypot(half[0], half[1]))
            if xy is None:  # unused: hidden, out of every view
                m.geom_group[g], m.body_pos[b] = HIDDEN, [0, 0, -2.0]
                continue
            m.geom_type[g], m.geom_size[g], m.geom_group[g] = gtype, size, 0
            m.geom_rbound[g], m.geom_aabb[g, 3:] = rb, half
            m.geom_rgba[g, :3] = random_colour(rng)
            yaw = rng.uniform(0, np.pi)
            m.body_pos[b], m.body_quat[b] = [xy[0], xy[1], half[2]], [np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]
            shown += 1
        # movable: free boxes standing on the table, colliding with the robot and each other
        for i, b in enumerate(self._pool):
            g, jnt = m.body_geomadr[b], m.body_jntadr[b]
            qadr, vadr = m.jnt_qposadr[jnt], m.jnt_dofadr[jnt]
            d.qvel[vadr:vadr + 6] = 0
            xy = None
            for _ in range(3):
                if shown >= n_total:
                    break
                # Boxes only: a cylinder gets a single contact with the table's box from MuJoCo's convex collider
                # and sinks into it (measured); box-box contacts are exact. Cubes, blocks, posts and tiles.
                gtype = mujoco.mjtGeom.mjGEOM_BOX
                size = np.array([rng.uniform(0.015, 0.04), rng.uniform(0.015, 0.04), rng.uniform(0.01, 0.05)])
                radius = np.hypot(size[0], size[1])  # of the footprint
                xy = free_spot(lambda: np.array([rng.choice([-1, 1]) * rng.uniform(*TABLE_X),
                                                 rng.uniform(*TABLE_Y)]), radius)
                if xy is not None:
                    break
            if xy is None:  # unused: hidden and parked on the floor far away
                m.geom_group[g] = HIDDEN
                d.qpos[qadr:qadr + 7] = [*(PARK + [0.3 * i, 0, 0.05]), 1, 0, 0, 0]
                continue
            m.geom_type[g], m.geom_size[g], m.geom_group[g] = gtype, size, 0
            m.geom_rbound[g], m.geom_aabb[g, 3:] = primitive_bounds(gtype, size)
            m.geom_rgba[g, :3] = random_colour(rng)
            ext = m.geom_aabb[g, 3:] * 2  # solid box of the same extents: inertia close enough for a distractor
            m.body_mass[b] = rng.uniform(0.05, 0.3)
            m.body_inertia[b] = m.body_mass[b] / 12 * (ext[[1, 0, 0]] ** 2 + ext[[2, 2, 1]] ** 2)
            yaw = rng.uniform(0, np.pi)
            d.qpos[qadr:qadr + 7] = [xy[0], xy[1], m.geom_aabb[g, 5] + 0.001, np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]
            shown += 1
        if self.level == "mild":  # small colour changes of table and floor
            for mat in ("table_wood", "basic_floor"):
                m.mat_rgba[m.material(mat).id, :3] *= rng.uniform(0.75, 1.0, 3)
        elif self.level == "severe":  # strong new textures for table, floor, walls and sky; recoloured lights
            sky = int(np.flatnonzero(m.tex_type == mujoco.mjtTexture.mjTEXTURE_SKYBOX)[0])  # it has no name
            for t in (m.texture("T_table").id, m.texture("T_floor").id, m.texture("T_wallmetal").id, sky):
                h, w, c = m.tex_height[t], m.tex_width[t], m.tex_nchannel[t]
                img = random_pattern(rng, h, w)
                if c == 4:
                    img = np.concatenate([img, np.full((h, w, 1), 255, np.uint8)], -1)
                m.tex_data[m.tex_adr[t]:m.tex_adr[t] + h * w * c] = img.reshape(-1)
            for mat in ("table_wood", "basic_floor", "wall_metal"):
                m.mat_rgba[m.material(mat).id, :3] = 1.0
            m.light_diffuse[:] = self._originals["light_diffuse"] * rng.uniform(0.6, 1.6, (m.nlight, 3))
            textured = True
        self.distractors = shown
        if textured:  # the GPU copy of the textures follows the model only when uploaded
            self.renderer._gl_context.make_current()
            for t in range(m.ntex):
                mujoco.mjr_uploadTexture(m, self.renderer._mjr_context, t)


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--task", default="pick-place", choices=list(TASKS))
    parser.add_argument("--level", default="clean", choices=LEVELS)
    parser.add_argument("--variant", choices=["shape", "size", "color"])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--size", type=int, default=128)
    parser.add_argument("--episodes", type=int, default=1)
    args = parser.parse_args()
    env = ImitDiffEnv(args.task, args.level, args.variant, args.seed, args.size)
    total = 0
    for _ in range(args.episodes):
        t0 = time.perf_counter()
        obs, done = env.reset(), False
        while not done:
            obs, success, done = env.step(env.expert_action(obs))
        dt = time.perf_counter() - t0
        total += env.steps
        print(f"{args.task} {args.level} {args.variant or ''} seed {env.episode_seed}: success {success} in "
              f"{env.steps} steps, {env.distractors} distractors, {env.steps / dt:.1f} steps/s "
              "(step + 2 renders + 2 segmentations)")
    print("per step: " + ", ".join(f"{k} {1000 * v / total:.2f} ms" for k, v in env.timing.items())
          + " (render and segment: both cameras)")
    env.close()


if __name__ == "__main__":
    main()
