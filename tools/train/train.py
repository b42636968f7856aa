#!/usr/bin/env python3
"""Trains an ImitDiff policy on Meta-World demonstrations (tools/sim/collect_demos.py) and exports a policy directory
the runtime loads. Two stages, each resumable from its checkpoint:

1. teacher: perception (tools/reference/perception_ref.py) and the EDM teacher decoder
   (tools/reference/action_head_ref.py) end to end with denoising score matching. The loss is the paper's d(x, y) =
   sqrt(||x - y||^2 + c^2) - c over a whole chunk, taken in the network's output space (F against its EDM target (y -
   c_skip x) / c_out): for small errors that is EDM's lambda-weighted MSE, lambda = 1 / c_out^2.
2. student: the CTM student decoder distilled from the frozen teacher (perception frozen too), initialised from the
   teacher's decoder (its s-embedder from the t-embedder), with L = alpha * L_CTM + beta * L_DSM as sony/ctm:
   estimate = G_ema(G_theta(x_t, t, s), s, sigma_min), gradient flowing through the student's G (not detached);
   target = G_ema(G_ema(x_u, u, s), s, sigma_min) with x_u from the teacher's Heun steps t -> u; DSM on
   g_theta(x, s=t). u is drawn between t and s (CTM's soft consistency matching): at u = s the target is the
   teacher's own solve, so every jump gets an exact target from the first step instead of waiting for the EMA to
   carry one back along the grid. The grid is the teacher's sampler's (Karras, 18 points) and the solver may walk
   all of it (a whole solve is 34 evaluations of the action head, which is small beside perception). Every
   `--gap-every` steps the stage logs the one-step gap: the relative L2 between the student's G(x_T, sigma_max,
   sigma_min) and the teacher's solve from the same noise, on a fixed batch (the jump the runtime's CTM takes).

Preprocessing, normalisation and the network conventions are exactly the runtime's (tools/reference/make_policy.py's
functions): frames stretched to the low / high resolution with antialiased bilinear, CLIP-normalised; mask images
composed by the config's mask_style ("none" trains the no-mask ablation); state and actions mapped to [-1, 1] with the
data set's limits. Configurations: `small` (trains on a 2-core CPU in under an hour) and `paper` (for a GPU).

Usage: python tools/train/train.py --data data/metaworld --tasks pick-place --out runs/pick-place [--masks none]
       [--teacher-steps N] [--student-steps N]   (re-run the same command to resume)
       python tools/train/train.py ... --teacher-from weights/demo --out runs/new-student   (distil only: the policy's
       perception, teacher, config and normalisation are kept; --teacher-steps N trains its teacher N steps further
       first, on a new warm-up and cosine schedule)
       python tools/train/train.py ... --teacher-from runs/s/policy --student-from-policy --rollouts a.npz,b.npz
       --lr 1e-4 --out runs/s-tuned   (fine-tunes that policy's student on the demonstrations and
       tools/sim/collect_rollouts.py's on-policy states, their labels its teacher's chunks)
       python tools/train/train.py ... --train-masks mixed   (half the samples take the segmenter's masks of
       tools/sim/segment_demos.py instead of the ground truth, so the policy learns the masks it will be given)
"""
import argparse
import copy
import json
import math
import os
import sys
import time

import numpy as np
import torch
import torch.nn.functional as F
from safetensors.torch import save_file
from tqdm import tqdm

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # the repository root
sys.path.insert(0, ROOT)  # for the tools.<folder>.<module> imports
from tools.reference import action_head_ref as ref  # noqa: E402
from tools.reference import make_policy as mp  # noqa: E402
from tools.reference import perception_ref  # noqa: E402

CONFIGS = {
    # 2 cameras at 64 / 128 px, F_HR from FPN level 1 (M = 2; level 0 made a step 3x slower): 1.6-1.9 teacher
    # steps of batch 32 a second at --threads 1 on this 2-core CPU, with a second run beside it (5,000 took 51 min).
    "small": dict(
        perception=dict(vit=dict(image_size=64, patch_size=8, width=64, layers=2, heads=4, mlp_ratio=2.0,
                                 output_dim=64, act="quick_gelu"),
                        convnext=dict(depths=[1, 1, 1, 1], dims=[16, 24, 32, 48]), hr_image_size=128,
                        fpn_channels=16, hr_level=1, fusion_heads=4, injection_blocks=4, injection_heads=4,
                        block_mlp_ratio=2),
        dit=dict(width=64, depth=3, heads=4, mlp_ratio=2, chunk_len=16, action_dim=4, time_embed_dim=64),
        batch=32, lr=3e-4),
    # The paper's real-world sizes (ViT-B/16 224, ConvNeXt-Base 448, DiT 512 x 8): for users with a GPU.
    "paper": dict(
        perception=dict(vit=dict(image_size=224, patch_size=16, width=768, layers=12, heads=12, mlp_ratio=4.0,
                                 output_dim=512, act="quick_gelu"),
                        convnext=dict(depths=[3, 3, 27, 3], dims=[128, 256, 512, 1024]), hr_image_size=448,
                        fpn_channels=256, hr_level=1, fusion_heads=12, injection_blocks=4, injection_heads=12,
                        block_mlp_ratio=4),
        dit=dict(width=512, depth=8, heads=8, mlp_ratio=4, chunk_len=16, action_dim=4, time_embed_dim=256),
        batch=64, lr=1e-4),
}
CAMERAS = ["front", "wrist"]
SIGMA_DATA, SIGMA_MIN, SIGMA_MAX, RHO = 0.5, 0.002, 80.0, 7.0


# ---- data --------------------------------------------------------------------------------------------------------

class Demos:
    """Every (task, level) file of the data set in memory, all in one pool, with any on-policy files
    (tools/sim/collect_rollouts.py); a sample is one step with its action chunk: a demonstration's following actions
    (padded with the episode's last action, as Diffusion Policy pads), a rollout's teacher chunk."""

    def __init__(self, root, tasks, levels, chunk, rollouts=(), segmented=False):
        paths = [os.path.join(root, t, f"{lv}.npz") for t in tasks for lv in levels] + list(rollouts)
        parts = [dict(np.load(path)) for path in paths]
        for path, part in zip(paths, parts):
            if "chunk" in part and part["chunk"].shape[1] != chunk:
                raise ValueError(f"{path}: chunks of {part['chunk'].shape[1]} steps, the model's are {chunk}")
        self.k = max(p["masks_front"].shape[1] for p in parts)
        cat = lambda key: np.concatenate([p[key] for p in parts])
        self.front, self.wrist = cat("front"), cat("wrist")
        self.masks = {c: np.concatenate([self._pad(p[f"masks_{c}"]) for p in parts]) for c in CAMERAS}
        # The segmenter's masks of the same steps (tools/sim/segment_demos.py), when asked for.
        self.segmented = None
        if segmented:
            seg = []
            for path, part in zip(paths, parts):
                side = path[:-4] + "_segmented.npz"
                if not os.path.exists(side):
                    raise FileNotFoundError(f"{side}: not there (python tools/sim/segment_demos.py makes it)")
                seg.append(dict(np.load(side)))
                if seg[-1]["masks_front"].shape != part["masks_front"].shape:
                    raise ValueError(f"{side}: masks {seg[-1]['masks_front'].shape}, {path} has "
                                     f"{part['masks_front'].shape}")
            self.segmented = {c: np.concatenate([self._pad(p[f"masks_{c}"]) for p in seg]) for c in CAMERAS}
        self.state, self.action = cat("state").astype(np.float32), cat("action").astype(np.float32)
        self.chunks = np.concatenate([p["chunk"] if "chunk" in p else self._following(p, chunk) for p in parts])
        ends, offset = [], 0
        for p in parts:
            ends.extend(p["episode_ends"] + offset)
            offset += len(p["state"])
        starts = [0] + ends[:-1]
        # Index of the first step of each step's episode (to probe by offset).
        self.first = np.concatenate([np.full(e - s, s) for s, e in zip(starts, ends)])
        self.episodes = len(ends)
        self.rollout_episodes = sum(len(p["episode_ends"]) for p in parts if "chunk" in p)

    @staticmethod
    def _following(part, chunk):
        """[N, chunk, A]: each step's action and the next, the episode's last action repeated past its end."""
        ends = part["episode_ends"]
        last = np.repeat(ends - 1, np.diff(ends, prepend=0))
        steps = np.minimum(np.arange(len(last))[:, None] + np.arange(chunk)[None], last[:, None])
        return part["action"][steps].astype(np.float32)

    def _pad(self, m):
        return np.concatenate([m, np.zeros((m.shape[0], self.k - m.shape[1]) + m.shape[2:], m.dtype)], 1)

    def __len__(self):
        return len(self.state)

    def batch(self, idx, segmented=None):
        """Frames, masks, state and chunks of steps `idx`; a sample whose `segmented` flag is set takes the
        segmenter's masks instead of the ground truth."""
        masks = {c: self.masks[c][idx] for c in CAMERAS}
        if segmented is not None and segmented.any():
            for c in CAMERAS:
                masks[c][segmented] = self.segmented[c][idx[segmented]]
        return ({c: getattr(self, c)[idx] for c in CAMERAS}, masks, self.state[idx], self.chunks[idx])


def preprocess(cfg, frames, masks):
    """The runtime's preprocessing, batched: u8 [B, S, S, 3] frames and [B, K, S, S] masks per camera ->
    low-res frames, mask images, high-res frames [B * cams, 3, side, side] (camera-major within a sample)."""
    per = cfg["perception"]
    lr, mk, hr = [], [], []
    for c in cfg["cameras"]:
        x = torch.from_numpy(frames[c]).float().div(255).permute(0, 3, 1, 2)
        m = torch.from_numpy(masks[c]) != 0
        if cfg["mask_style"] == "masked_frame":
            img = x * m.any(1, keepdim=True)
        elif cfg["mask_style"] == "none":
            img = torch.zeros_like(x)
        else:
            raise ValueError(f"train.py composes masked_frame or none masks, not {cfg['mask_style']}")
        rs = lambda t, s: t if t.shape[-1] == s else F.interpolate(t, size=(s, s), mode="bilinear",
                                                                   align_corners=False, antialias=True)
        norm = lambda t: (t - torch.tensor(mp.CLIP_MEAN)[:, None, None]) / torch.tensor(mp.CLIP_STD)[:, None, None]
        lr.append(norm(rs(x, per["vit"]["image_size"])))
        mk.append(norm(rs(img, per["vit"]["image_size"])))
        hr.append(norm(rs(x, per["hr_image_size"])))
    # [cams, B, ...] -> [B * cams, ...], so that F_sem reshapes to [B, cams * N, D] in the config's camera order.
    stack = lambda xs: torch.stack(xs, 1).flatten(0, 1)
    return stack(lr), stack(mk), stack(hr)


def limits_of(x):
    lo, hi = x.min(0), x.max(0)
    return {"min": [float(v) for v in lo], "max": [float(v) for v in hi]}


# ---- losses --------------------------------------------------------------------------------------------------------

def pseudo_huber(x, y):
    """The paper's d(x, y) = sqrt(||x - y||^2 + c^2) - c per sample over the whole chunk, c = 0.00054 sqrt(dim)
    (the constant Consistency Policy derives for its chunks)."""
    d = (x - y).flatten(1)
    c = 0.00054 * math.sqrt(d.shape[1])
    return (torch.sqrt(d.pow(2).sum(1) + c * c) - c).mean()


def scalings(sigma):
    s2 = sigma**2 + SIGMA_DATA**2
    return SIGMA_DATA**2 / s2, sigma * SIGMA_DATA / s2.sqrt(), 1 / s2.sqrt()


def bc(v):
    return v.view(-1, 1, 1)


def teacher_denoise(net, x, sigma, f_sem, proprio):
    c_skip, c_out, c_in = scalings(sigma)
    return bc(c_skip) * x + bc(c_out) * net(bc(c_in) * x, sigma.log() / 4, f_sem, proprio)


def student_g(net, x, t, s, f_sem, proprio):
    """G(x, t, s) = (s/t) x + (1 - s/t) g(x, t, s), g with the EDM inner scalings (the runtime's CTM)."""
    c_skip, c_out, c_in = scalings(t)
    g = bc(c_skip) * x + bc(c_out) * net(bc(c_in) * x, t.log() / 4, f_sem, proprio, s.log() / 4)
    r = bc(s / t)
    return r * x + (1 - r) * g


def edm_noised(y):
    """DSM's input: y noised at sigma with EDM's ln sigma ~ N(-1.2, 1.2^2) -> (x, sigma, c_in)."""
    sigma = (torch.randn(len(y), device=y.device) * 1.2 - 1.2).exp()
    return y + bc(sigma) * torch.randn_like(y), sigma, scalings(sigma)[2]


def dsm_loss(f_out, x, y, sigma):
    """d(F, F_target) with F_target = (y - c_skip x) / c_out, the EDM target of the raw network."""
    c_skip, c_out, _ = scalings(sigma)
    return pseudo_huber(f_out, (y - bc(c_skip) * x) / bc(c_out))


def karras_grid(n):
    ramp = torch.linspace(0, 1, n)
    return (SIGMA_MAX ** (1 / RHO) + ramp * (SIGMA_MIN ** (1 / RHO) - SIGMA_MAX ** (1 / RHO))) ** RHO


@torch.no_grad()
def teacher_solve(teacher, x, grid, start, stop, f_sem, proprio):
    """The teacher's Heun steps along the grid from grid[start] to grid[stop], per sample (start <= stop), as
    k-diffusion's sample_heun takes them; only the samples still on their way are evaluated."""
    cur = start.clone()
    while True:
        i = (cur < stop).nonzero().squeeze(1)
        if len(i) == 0:
            return x
        a, b = grid[cur[i]], grid[cur[i] + 1]
        xi, fi, pi = x[i], f_sem[i], proprio[i]
        d = (xi - teacher_denoise(teacher, xi, a, fi, pi)) / bc(a)
        x_e = xi + bc(b - a) * d
        d2 = (x_e - teacher_denoise(teacher, x_e, b, fi, pi)) / bc(b)
        x = x.index_copy(0, i, xi + bc(b - a) * (d + d2) / 2)
        cur = cur.index_add(0, i, torch.ones_like(i))


# ---- training ------------------------------------------------------------------------------------------------------

def save_ckpt(path, **state):
    tmp = path + ".tmp"
    torch.save(state, tmp)
    os.replace(tmp, path)  # a kill mid-save never leaves a broken checkpoint


def run_stage(name, args, steps, step_fn, params, out_dir, extra_state):
    """A resumable loop with a progress bar; checkpoints every `args.ckpt_every` steps and at the end."""
    path = os.path.join(out_dir, f"{name}.pt")
    opt = torch.optim.AdamW(params, lr=args.lr, weight_decay=1e-4)
    start, history = 0, []
    if os.path.exists(path):
        ck = torch.load(path, weights_only=False, map_location=args.device)
        for k, module in extra_state.items():
            module.load_state_dict(ck[k])
        opt.load_state_dict(ck["opt"])
        start, history = ck["step"], ck["history"]
        print(f"{name}: resumed at step {start}")
    bar = tqdm(range(start, steps), initial=start, total=steps, desc=name, dynamic_ncols=True)
    t0 = time.time()
    for step in bar:
        for g in opt.param_groups:  # cosine decay after a short warm-up
            g["lr"] = args.lr * min(1.0, (step + 1) / 200) * 0.5 * (1 + math.cos(math.pi * step / steps))
        loss, parts = step_fn(step)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        history.append([step, loss.item()] + [float(p) for p in parts])
        bar.set_postfix(loss=f"{np.mean([h[1] for h in history[-50:]]):.4f}")
        if (step + 1) % args.ckpt_every == 0 or step + 1 == steps:
            save_ckpt(path, step=step + 1, history=history, opt=opt.state_dict(),
                      **{k: m.state_dict() for k, m in extra_state.items()})
    print(f"{name}: {steps - start} steps in {time.time() - t0:.0f} s")
    return history


def plot(histories, gap, path):
    """One log-scale loss panel per stage that ran here, and the student's one-step gap ([step, gap] rows)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    histories = {k: np.array(h) for k, h in histories.items() if len(h)}
    fig, axes = plt.subplots(1, len(histories) + bool(gap), figsize=(5 * (len(histories) + bool(gap)), 3.5))
    axes = np.atleast_1d(axes)
    if gap:
        g = np.array(gap)
        axes[-1].plot(g[:, 0], g[:, 1], marker=".")
        axes[-1].set_yscale("log")
        axes[-1].set_title("one-step gap to the teacher's solve")
        axes[-1].set_xlabel("student step")
    for ax, (name, h) in zip(axes, histories.items()):
        k = max(1, len(h) // 100)
        smooth = np.convolve(h[:, 1], np.ones(k) / k, mode="valid")
        ax.plot(h[:, 0], h[:, 1], alpha=0.25, lw=0.5)
        ax.plot(h[k - 1:, 0], smooth, lw=1.5)
        ax.set_yscale("log")
        ax.set_title(f"{name} loss")
        ax.set_xlabel("step")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default="data/metaworld")
    ap.add_argument("--tasks", default="pick-place")
    ap.add_argument("--levels", default="clean", help="distraction levels to train on, mixed: clean,severe")
    ap.add_argument("--config", choices=CONFIGS, default="small")
    ap.add_argument("--masks", choices=["masked_frame", "none"],
                    help="mask style: masked_frame (default), or none for the no-mask ablation")
    ap.add_argument("--train-masks", choices=["truth", "segmenter", "mixed"], default="truth",
                    help="the masks to train on: the ground truth, the segmenter's (tools/sim/segment_demos.py), or "
                         "the segmenter's for a share --segmented-share of the samples, drawn per sample")
    ap.add_argument("--segmented-share", type=float, default=0.5, help="with --train-masks mixed")
    ap.add_argument("--out", required=True)
    ap.add_argument("--teacher-from", metavar="POLICY_DIR",
                    help="start from this policy's perception and teacher, keeping its config, normalisation and "
                         "mask style: distil only, or train the teacher further with --teacher-steps")
    ap.add_argument("--teacher-steps", type=int,
                    help="teacher DSM steps (default 3000; with --teacher-from, further steps, default 0)")
    ap.add_argument("--student-steps", type=int, default=1000)
    ap.add_argument("--rollouts", metavar="NPZ,...",
                    help="on-policy files (tools/sim/collect_rollouts.py: states a student reached, labelled by its "
                         "teacher) pooled with the demonstrations in the student stage's batches")
    ap.add_argument("--student-from-policy", action="store_true",
                    help="start the student from --teacher-from's own CTM student instead of a copy of its teacher "
                         "(to fine-tune it, on --rollouts for instance; a lower --lr suits)")
    ap.add_argument("--batch", type=int)
    ap.add_argument("--lr", type=float)
    ap.add_argument("--grid", type=int, default=18,
                    help="Karras grid points of the CTM loss (18: the teacher's EDM Heun 18 sampler's)")
    ap.add_argument("--heun-steps", type=int, default=17,
                    help="max teacher Heun steps t -> u in the CTM loss (grid - 1: a whole solve)")
    ap.add_argument("--s-min-share", type=float, default=0.5,
                    help="share of CTM samples whose jump ends at sigma_min (0: s uniform on the grid after t)")
    # 0.9: on button-press from the shipped teacher, 0.999 left the one-step gap at 0.34 after 250 steps, 0.9 and 0
    # (the student itself, as Consistency Policy) at 0.22 and 0.21.
    ap.add_argument("--ema", type=float, default=0.9, help="decay of the EMA, the CTM target network")
    ap.add_argument("--gap-every", type=int, default=100, help="student steps between one-step gap checks")
    ap.add_argument("--export", choices=["student", "ema"], default="student",
                    help="the student's weights to export: its own, or the EMA that serves as the CTM target")
    ap.add_argument("--ckpt-every", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=os.cpu_count())
    ap.add_argument("--device", default="cpu", help="torch device: cpu, cuda, ...")
    args = ap.parse_args()
    if args.teacher_steps is None:
        args.teacher_steps = 0 if args.teacher_from else 3000
    if args.student_from_policy and not args.teacher_from:
        ap.error("--student-from-policy needs --teacher-from, the policy whose student it fine-tunes")
    if args.rollouts and args.teacher_steps:
        ap.error("--rollouts feed the student stage only: the teacher never sees them (it labelled them)")
    if not 1 <= args.heun_steps < args.grid:
        ap.error(f"--heun-steps must lie in 1..{args.grid - 1} (--grid {args.grid})")
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    preset = CONFIGS[args.config]
    args.batch = args.batch or preset["batch"]
    args.lr = args.lr or preset["lr"]
    os.makedirs(args.out, exist_ok=True)

    tasks = args.tasks.split(",")
    levels = args.levels.split(",")
    rollouts = args.rollouts.split(",") if args.rollouts else []
    share = {"truth": 0.0, "segmenter": 1.0, "mixed": args.segmented_share}[args.train_masks]
    if not 0.0 <= share <= 1.0:
        ap.error(f"--segmented-share {share}: a share lies in 0..1")
    data = Demos(args.data, tasks, levels, preset["dit"]["chunk_len"], rollouts, segmented=share > 0)
    print(f"{len(data)} steps in {data.episodes} episodes of {tasks} ({levels}; {data.rollout_episodes} of them "
          f"rollouts), {data.k} masks per camera")
    if args.teacher_from:
        cfg, nets = mp.load_policy(args.teacher_from)
        perception, teacher = nets["perception"], nets["teacher"]
        if args.student_from_policy and not cfg["action_head"]["student"]:
            sys.exit(f"--student-from-policy: {args.teacher_from} has no CTM student")
        if args.masks and args.masks != cfg["mask_style"]:
            sys.exit(f"--masks {args.masks}, but {args.teacher_from} was trained with {cfg['mask_style']}")
        if cfg["state_dim"] != data.state.shape[1] or cfg["obs_horizon"] != 1:
            sys.exit(f"{args.teacher_from}: state_dim {cfg['state_dim']} and obs_horizon {cfg['obs_horizon']}; "
                     f"the data has state_dim {data.state.shape[1]} and train.py trains obs_horizon 1")
        args.masks = cfg["mask_style"]
        teacher_desc, trained_as = f"teacher of {args.teacher_from}", cfg["description"]
        if args.teacher_steps:
            perception.train().requires_grad_(True)
            teacher.train().requires_grad_(True)
            teacher_desc += f" trained {args.teacher_steps} steps further"
    else:
        args.masks = args.masks or "masked_frame"
        p = dict(description="", cameras=CAMERAS, state_dim=data.state.shape[1], obs_horizon=1, action_horizon=8,
                 mask_style=args.masks, end_effector={"state_position": [0, 1, 2], "action_delta": [0, 1, 2],
                                                      "delta_scale": 0.01},
                 perception=preset["perception"], dit=preset["dit"],
                 normalization={"state": limits_of(data.state), "action": limits_of(data.action)})
        cfg = mp.make_config(p)
        perception = perception_ref.Perception(cfg["perception"])
        teacher = ref.ActionHead(dict(cfg["action_head"], student=False))
        teacher_desc, trained_as = f"teacher {args.teacher_steps} steps", None
    dev = torch.device(args.device)
    perception.to(dev)
    teacher.to(dev)
    s_scale, s_off = mp.limits(cfg["normalization"]["state"])
    a_scale, a_off = mp.limits(cfg["normalization"]["action"])
    gen = np.random.default_rng(args.seed)

    def sample(with_grad_perception, rng=gen, size=args.batch):
        idx = rng.integers(0, len(data), size)
        # No draw when nothing is segmented, so that ground-truth runs keep the random stream they always had.
        frames, masks, state, action = data.batch(idx, rng.random(size) < share if share > 0 else None)
        lr, mk, hr = (t.to(dev) for t in preprocess(cfg, frames, masks))
        with torch.set_grad_enabled(with_grad_perception):
            f_sem = perception(lr, mk, hr)
        f_sem = f_sem.reshape(size, -1, f_sem.shape[-1])
        proprio = torch.from_numpy(state) * s_scale + s_off
        y = torch.from_numpy(action) * a_scale + a_off
        return f_sem, proprio.to(dev), y.to(dev)

    def teacher_step(_):
        f_sem, proprio, y = sample(True)
        x, sigma, c_in = edm_noised(y)
        f_out = teacher(bc(c_in) * x, sigma.log() / 4, f_sem, proprio)
        return dsm_loss(f_out, x, y, sigma), []

    h_teacher = []
    if args.teacher_steps:
        modules = {"perception": perception, "teacher": teacher}
        h_teacher = run_stage("teacher", args, args.teacher_steps, teacher_step,
                              list(perception.parameters()) + list(teacher.parameters()), args.out, modules)

    # ---- CTM distillation ----
    perception.eval().requires_grad_(False)
    teacher.eval().requires_grad_(False)
    student = ref.ActionHead(dict(cfg["action_head"], student=True)).to(dev)
    if args.student_from_policy:
        student.load_state_dict(nets["action_head"].state_dict())
    else:
        missing = student.load_state_dict(teacher.state_dict(), strict=False).missing_keys
        student.s_embedder.load_state_dict(teacher.t_embedder.state_dict())
        assert all(k.startswith("s_embedder.") for k in missing), missing
    ema = copy.deepcopy(student).requires_grad_(False)
    grid = karras_grid(args.grid).to(dev)
    G = args.grid

    # The one-step gap on a fixed batch: the student's G(x_T, sigma_max, sigma_min) against the teacher's whole solve
    # from the same x_T (the teacher's EDM Heun sampler when the grid is its 18 points).
    with torch.no_grad():
        gap_f, gap_p, _ = sample(False, np.random.default_rng(args.seed + 1), 64)
        chunk = (cfg["action_head"]["chunk_len"], cfg["action_head"]["action_dim"])
        gap_x = grid[0] * torch.randn(64, *chunk, generator=torch.Generator().manual_seed(args.seed)).to(dev)
        zeros = torch.zeros(64, dtype=torch.long, device=dev)
        gap_target = teacher_solve(teacher, gap_x, grid, zeros, zeros + G - 1, gap_f, gap_p)
    gap_path = os.path.join(args.out, "gap.json")
    gaps = json.load(open(gap_path)) if os.path.exists(gap_path) else []

    def one_step_gap(step):
        with torch.no_grad():
            est = student_g(student, gap_x, grid[zeros], grid[zeros + G - 1], gap_f, gap_p)
            gap = float((est - gap_target).norm() / gap_target.norm())
        # A resumed run redoes the steps after its last checkpoint: their old entries go.
        gaps[:] = [g for g in gaps if g[0] < step] + [[step, gap]]
        with open(gap_path, "w") as f:
            json.dump(gaps, f)
        tqdm.write(f"student step {step}: one-step gap {gap:.4f}")

    def student_step(step):
        if step % args.gap_every == 0:
            one_step_gap(step)
        with torch.no_grad():
            # EMA of the student, sony/ctm's target network, updated here because the last step's backward needed
            # the EMA weights as they were.
            for pe, ps in zip(ema.parameters(), student.parameters()):
                pe.mul_(args.ema).add_(ps, alpha=1 - args.ema)
            f_sem, proprio, y = sample(False)
        b = args.batch
        # Grid indices n < u <= s: t = grid[n] is any point but the last; s lies after it, at sigma_min for a share
        # of the batch (the jump one-step sampling takes: drawn uniformly, s is sigma_min for 1 in G - 1 - n); u is
        # uniform between them, at most --heun-steps teacher steps from t.
        n = gen.integers(0, G - 1, b)
        s_idx = np.where(gen.random(b) < args.s_min_share, G - 1, gen.integers(n + 1, G))
        u_idx = np.minimum(gen.integers(n + 1, s_idx + 1), n + args.heun_steps)
        n, u_idx, s_idx = (torch.from_numpy(v).to(dev) for v in (n, u_idx, s_idx))
        t, u, s = grid[n], grid[u_idx], grid[s_idx]
        x_t = y + bc(t) * torch.randn_like(y)
        with torch.no_grad():
            x_u = teacher_solve(teacher, x_t, grid, n, u_idx, f_sem, proprio)
            to_min = torch.full_like(s, SIGMA_MIN)
            target = student_g(ema, student_g(ema, x_u, u, s, f_sem, proprio), s, to_min, f_sem, proprio)
        est = student_g(ema, student_g(student, x_t, t, s, f_sem, proprio), s, to_min, f_sem, proprio)
        l_ctm = pseudo_huber(est, target)
        x, sigma, c_in = edm_noised(y)
        l_dsm = dsm_loss(student(bc(c_in) * x, sigma.log() / 4, f_sem, proprio, sigma.log() / 4), x, y, sigma)
        return l_ctm + l_dsm, [l_ctm.detach(), l_dsm.detach()]

    h_student = run_stage("student", args, args.student_steps, student_step, list(student.parameters()), args.out,
                          {"student": student, "ema": ema})
    if not gaps or gaps[-1][0] != args.student_steps:
        one_step_gap(args.student_steps)
    plot({"teacher (DSM)": h_teacher, "student (CTM + DSM)": h_student}, gaps, os.path.join(args.out, "loss.png"))

    # ---- export ----
    cfg["trained"] = True
    if args.student_steps:
        # The EMA is the CTM target network, as in sony/ctm; at decay 0.999 after a short run it still holds much of
        # the teacher copy it started from (0.999^1500 = 22%), whose one-step jump is the blurry conditional mean, so
        # the student's own weights are exported unless asked otherwise.
        nets = {"perception": perception, "action_head": student if args.export == "student" else ema,
                "teacher": teacher}
        student_desc = f"CTM student {args.student_steps} steps ({args.export} weights)"
        if args.student_from_policy:
            student_desc = f"its CTM student fine-tuned {args.student_steps} steps ({args.export} weights)"
        if rollouts:
            student_desc += f" with {data.rollout_episodes} rollouts pooled in"
        cfg["action_head"]["student"] = True
        if cfg["sampler"]["kind"] != "ctm":  # distilled from a teacher-only policy
            cfg["sampler"] = mp.CTM
    else:  # nothing distilled: a teacher-only policy that runs EDM Heun 18, not an untrained student
        cfg["action_head"]["student"] = False
        cfg["sampler"] = mp.EDM_HEUN_18
        nets = {"perception": perception, "action_head": teacher}
        student_desc = "no CTM student"
    size = "" if args.teacher_from else f" {args.config}"
    mask_source = {"truth": "", "segmenter": " (the segmenter's)",
                   "mixed": f" (the segmenter's for {share:.0%} of samples)"}[args.train_masks]
    cfg["description"] = (f"ImitDiff{size} trained on Meta-World {','.join(tasks)} ({args.levels}, "
                          f"{data.episodes - data.rollout_episodes} demos), masks {args.masks}{mask_source}; "
                          f"{teacher_desc}, {student_desc}")
    policy_dir = os.path.join(args.out, "policy")
    os.makedirs(policy_dir, exist_ok=True)
    with open(os.path.join(policy_dir, "config.json"), "w") as f:
        json.dump(cfg, f, indent=2)
        f.write("\n")
    save_file(mp.state_dict(nets), os.path.join(policy_dir, "model.safetensors"),
              metadata=mp.metadata(generator="tools/train/train.py", args=vars(args), teacher_policy=trained_as))
    print(f"exported {policy_dir} ({os.path.getsize(os.path.join(policy_dir, 'model.safetensors')) / 1e6:.1f} MB)")


if __name__ == "__main__":
    main()
