#!/usr/bin/env python3
"""Builds a random-initialised (seeded) ImitDiff policy from the PyTorch references (tools/reference/perception_ref.py,
tools/reference/action_head_ref.py) and writes a policy directory the runtime loads:

  <dir>/config.json        format "imitdiff-policy/1": cameras, state / observation / action layout, the perception
                           and action-head configs (the dicts the references take), the sampler, normalisation limits
  <dir>/model.safetensors  float32: `perception.*`, the CTM student `action_head.*`, the EDM teacher `teacher.*`

Presets: `demo` (runs/random-demo/: a random policy at 128 / 256 px, the shipped policy's shape before
tools/train/train.py trained it; for benchmarks), `simulation` and `real_world` (runs/random-<preset>/: the paper's two
presets at full size, for the GPU benchmarks) and `tiny` (tests/fixtures/tiny_policy/, for fast tests). With the tiny
preset it also writes tests/fixtures/policy_e2e.safetensors: two observations and the actions Policy::act must return
for them, computed here step by step exactly as the runtime does (resize, CLIP normalise, mask image, perception, state
limits, observation stacking, sampler with injected noise, unnormalise), with the intermediate tensors so that a
mismatch can be localised.
Usage: python tools/reference/make_policy.py --preset demo|simulation|real_world|tiny [--out DIR]
       [--fixture tests/fixtures/policy_e2e.safetensors]
"""
import argparse
import json
import math
import os
import sys

import numpy as np
import torch
import torch.nn.functional as F
from safetensors.torch import load_file, save_file

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # the repository root
sys.path.insert(0, ROOT)  # for the tools.<folder>.<module> imports
from tools.reference import action_head_ref as ref  # noqa: E402
from tools.reference import perception_ref  # noqa: E402

CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)
PALETTE = [(255, 0, 0), (0, 255, 0), (0, 0, 255), (255, 255, 0), (255, 0, 255), (0, 255, 255), (255, 128, 0),
           (128, 0, 255)]
CTM = dict(kind="ctm", steps=1, gamma=0.0, sigma_min=0.002, sigma_max=80.0, rho=7.0, sigma_data=0.5,
           clip_denoised=False)
# The teacher's sampler in the fixture: Rust Sampler::edm_heun(4) (no churn, so one noise slice; its s_tmax is
# infinite, which JSON cannot hold, so the churn fields are left out here).
EDM_HEUN_4 = dict(kind="edm", steps=4, sigma_min=0.002, sigma_max=80.0, rho=7.0, sigma_data=0.5, solver="heun",
                  s_churn=0.0)
EDM_HEUN_18 = dict(EDM_HEUN_4, steps=18)  # the teacher's own sampler (Rust Sampler::edm_heun(18))

PRESETS = {
    # Sized to train on a 2-core CPU and to stay under 8 MB: the DiT is narrower and shallower (96 wide, 3 blocks,
    # MLP x2) and the ConvNeXt half as wide as first planned (128 / 4 x 4 at 256 px), or the file would be 15 MB.
    "demo": dict(
        out="runs/random-demo", seed=1,
        description="Untrained demo policy (random weights, seed 1) in the shape of the Meta-World configuration: "
                    "front + wrist cameras at 128 px (ViT) and 256 px (ConvNeXt), hand xyz + gripper state",
        cameras=["front", "wrist"], state_dim=4, obs_horizon=1, action_horizon=8, mask_style="masked_frame",
        end_effector={"state_position": [0, 1, 2], "action_delta": [0, 1, 2], "delta_scale": 0.01},
        perception=dict(vit=dict(image_size=128, patch_size=16, width=96, layers=3, heads=4, mlp_ratio=4.0,
                                 output_dim=96, act="quick_gelu"),
                        convnext=dict(depths=[1, 1, 2, 1], dims=[16, 32, 64, 128]), hr_image_size=256,
                        fpn_channels=32, hr_level=0, fusion_heads=4, injection_blocks=4, injection_heads=4,
                        block_mlp_ratio=2),
        dit=dict(width=96, depth=3, heads=4, mlp_ratio=2, chunk_len=16, action_dim=4, time_embed_dim=128),
        # Meta-World's bounds of the hand position (SawyerXYZEnv._HAND_SPACE) and its gripper opening 0..1; actions
        # are the env's [-1, 1] box.
        normalization={"state": {"min": [-0.525, 0.348, -0.0525, 0.0], "max": [0.525, 1.025, 0.7, 1.0]},
                       "action": {"min": [-1.0] * 4, "max": [1.0] * 4}}),
    # The paper's two perception presets (ViT-B/16 and ConvNeXt-Base + FPN 256, as PerceptionConfig::simulation and
    # ::real_world in src/model/perception.rs) with the paper-sized head of tools/bench/bench_action_head.py: random
    # policies of about 1 GB for the GPU benchmarks (tools/bench/gpu_check.sh), not for training.
    **{name: dict(
        out=f"runs/random-{name}", seed=3,
        description=f"Untrained policy of the paper's {name} preset (random weights, seed 3) for benchmarks: 2 "
                    f"cameras, ViT-B/16 at {lr} px, ConvNeXt-Base at {hr} px, DiT 512 wide x 8 blocks",
        cameras=["front", "wrist"], state_dim=9, obs_horizon=1, action_horizon=8, mask_style="masked_frame",
        end_effector=None,
        perception=dict(vit=dict(image_size=lr, patch_size=16, width=768, layers=12, heads=12, mlp_ratio=4.0,
                                 output_dim=512, act="quick_gelu"),
                        convnext=dict(depths=[3, 3, 27, 3], dims=[128, 256, 512, 1024]), hr_image_size=hr,
                        fpn_channels=256, hr_level=0, fusion_heads=12, injection_blocks=4, injection_heads=12,
                        block_mlp_ratio=4),
        dit=dict(width=512, depth=8, heads=8, mlp_ratio=4, chunk_len=16, action_dim=7, time_embed_dim=256),
        normalization={"state": {"min": [-1.0] * 9, "max": [1.0] * 9}, "action": {"min": [-1.0] * 7, "max": [1.0] * 7}})
       for name, lr, hr in [("simulation", 128, 256), ("real_world", 224, 448)]},
    "tiny": dict(
        out="tests/fixtures/tiny_policy", seed=2,
        description="Tiny random policy for tests: 2 cameras, obs_horizon 2, colour-coded masks, one constant state "
                    "feature",
        cameras=["left", "right"], state_dim=5, obs_horizon=2, action_horizon=4, mask_style="color_coded",
        end_effector=None,
        perception=dict(vit=dict(image_size=32, patch_size=8, width=32, layers=2, heads=4, mlp_ratio=2.0,
                                 output_dim=16, act="quick_gelu"),
                        convnext=dict(depths=[1, 1, 1, 1], dims=[8, 12, 16, 24]), hr_image_size=64,
                        fpn_channels=12, hr_level=0, fusion_heads=2, injection_blocks=2, injection_heads=4,
                        block_mlp_ratio=2),
        dit=dict(width=32, depth=2, heads=4, mlp_ratio=2, chunk_len=8, action_dim=3, time_embed_dim=16),
        # State feature 4 is constant in the "data set" (range 5e-5 < 1e-4): the limits normaliser must only shift it.
        normalization={"state": {"min": [-0.5, 0.2, 0.0, -1.0, 0.3], "max": [0.5, 0.9, 0.4, 1.0, 0.30005]},
                       "action": {"min": [-1.0, -0.5, 0.0], "max": [1.0, 0.5, 2.0]}}),
}


def redraw(module):
    """Re-draws every parameter, as the fixture generators do, so that no block is an identity (nn.TransformerDecoder
    starts with identical layers, timm's layer scales at 1e-6). Norm gains (initialised to one) stay near one and
    the rest is scaled by 1/sqrt(fan-in), so activations stay O(1) through the stacks."""
    for p in module.parameters():
        if p.dim() > 1:
            p.copy_(torch.randn_like(p) * (0.7 / p[0].numel() ** 0.5))
        elif bool((p == 1).all()):
            p.copy_(1 + 0.2 * torch.randn_like(p))
        else:
            p.copy_(0.2 * torch.randn_like(p))
    # Query and key rows 3x (logits 9x): near-uniform attention averages the memory, and then a swapped history or
    # camera order would move the fixture's actions by only ~1% (with this, ~5-15%).
    for m in module.modules():
        if isinstance(m, torch.nn.MultiheadAttention):
            m.in_proj_weight[:2 * m.embed_dim] *= 3


def make_config(p):
    v = p["perception"]["vit"]
    grid = v["image_size"] // v["patch_size"]
    head = dict(p["dit"], cameras=p["obs_horizon"] * len(p["cameras"]), tokens_per_camera=grid * grid,
                feature_dim=v["width"], proprio_dim=p["obs_horizon"] * p["state_dim"],
                time_input_scale=1000.0, student=True)  # 1000 c_noise = sony/ctm's 250 ln(sigma)
    cfg = {"format": "imitdiff-policy/1", "trained": False, "description": p["description"],
           "cameras": p["cameras"], "state_dim": p["state_dim"], "obs_horizon": p["obs_horizon"],
           "action_horizon": p["action_horizon"], "mask_style": p["mask_style"]}
    if p["end_effector"]:
        cfg["end_effector"] = p["end_effector"]
    cfg.update(perception=p["perception"], action_head=head, sampler=CTM, normalization=p["normalization"])
    return cfg


def build(cfg, seed):
    torch.manual_seed(seed)
    nets = {"perception": perception_ref.Perception(cfg["perception"]).eval(),
            "action_head": ref.ActionHead(cfg["action_head"]).eval(),
            "teacher": ref.ActionHead(dict(cfg["action_head"], student=False)).eval()}
    with torch.no_grad():
        for net in nets.values():
            redraw(net)
    return nets


def state_dict(nets):
    return {f"{name}.{k}": v.detach().cpu().float().contiguous().clone() for name, net in nets.items()
            for k, v in net.state_dict().items()}


def load_policy(policy_dir):
    """A policy directory -> (config, {"perception", "action_head", "teacher": PyTorch modules in eval mode}).
    A teacher-only policy (action_head.student false, no teacher.* weights) is its own teacher."""
    with open(os.path.join(policy_dir, "config.json")) as f:
        cfg = json.load(f)
    weights = load_file(os.path.join(policy_dir, "model.safetensors"))
    nets = {"perception": perception_ref.Perception(cfg["perception"]),
            "action_head": ref.ActionHead(cfg["action_head"])}
    if any(k.startswith("teacher.") for k in weights):
        nets["teacher"] = ref.ActionHead(dict(cfg["action_head"], student=False))
    for name, net in nets.items():
        net.load_state_dict({k[len(name) + 1:]: v for k, v in weights.items() if k.startswith(name + ".")})
        net.eval()
    if not cfg["action_head"]["student"]:
        nets.setdefault("teacher", nets["action_head"])
    return cfg, nets


def metadata(**kv):
    """One JSON string under one key: safetensors writes several metadata keys in hash order, so the same weights
    would give a different file on every run."""
    return {"imitdiff": json.dumps(dict(kv, torch=torch.__version__))}


# ---- the runtime's preprocessing, step by step -------------------------------------------------------------------

def resize(x, size):
    """[C, H, W] in [0, 1] -> [C, size, size]: separable triangle (bilinear, antialiased when shrinking) filter."""
    return F.interpolate(x[None], size=(size, size), mode="bilinear", align_corners=False, antialias=True)[0]


def triangle_weights(n_in, n_out):
    """The image crate's resize weights, written out literally ([n_out, n_in], rows sum to 1)."""
    ratio = n_in / n_out
    support = max(ratio, 1.0)
    w = np.zeros((n_out, n_in))
    for i in range(n_out):
        c = (i + 0.5) * ratio
        for j in range(max(math.floor(c - support), 0), min(math.ceil(c + support), n_in)):
            w[i, j] = max(0.0, 1 - abs((j + 0.5 - c) / support))
        w[i] /= w[i].sum()
    return w


def resize_literal(x, size):
    x = x.double().numpy()
    out = np.einsum("oh,chw,pw->cop", triangle_weights(x.shape[1], size), x, triangle_weights(x.shape[2], size))
    return torch.from_numpy(out).float()


def clip_normalise(x):
    return (x - torch.tensor(CLIP_MEAN)[:, None, None]) / torch.tensor(CLIP_STD)[:, None, None]


def mask_image(frame, masks, style):
    """The RGB semantic-mask image at frame resolution, u8 [H, W, 3]."""
    if style == "none":  # a policy trained without masks sees black
        return np.zeros_like(frame)
    if style == "masked_frame":
        keep = np.zeros(frame.shape[:2], bool)
        for m in masks:
            keep |= m != 0
        return np.where(keep[..., None], frame, 0).astype(np.uint8)
    img = np.zeros_like(frame)
    for k, m in enumerate(masks):  # later objects paint over earlier ones
        img[m != 0] = PALETTE[k % len(PALETTE)]
    return img


def to_chw(u8):
    return torch.from_numpy(u8.astype(np.float32) / 255).permute(2, 0, 1)


def limits(norm):
    """Diffusion Policy's LinearNormalizer, mode "limits", to [-1, 1]; a range under 1e-4 is only shifted to 0."""
    lo, hi = torch.tensor(norm["min"]), torch.tensor(norm["max"])
    flat = hi - lo < 1e-4
    scale = torch.where(flat, torch.ones_like(lo), 2 / (hi - lo))
    offset = torch.where(flat, -lo, -1 - scale * lo)
    return scale, offset


def preprocess(cfg, obs):
    """obs: {camera: (frame u8 [H, W, 3], [mask [H, W]])} -> lr frames, mask images, hr frames [cams, 3, S, S]."""
    per = cfg["perception"]
    s, s_hr = per["vit"]["image_size"], per["hr_image_size"]
    lr, masks, hr = [], [], []
    for cam in cfg["cameras"]:
        frame, ms = obs[cam]
        x = to_chw(frame)
        lr.append(clip_normalise(resize(x, s)))
        hr.append(clip_normalise(resize(x, s_hr)))
        masks.append(clip_normalise(resize(to_chw(mask_image(frame, ms, cfg["mask_style"])), s)))
    return torch.stack(lr), torch.stack(masks), torch.stack(hr)


def act(cfg, nets, history, sampler, noise):
    """One control step on a history of (F_sem, normalised state), oldest first -> unnormalised actions."""
    f_sem = torch.cat([f for f, _ in history])[None].flatten(1, 2)  # [1, To * cams * N, D]
    proprio = torch.cat([s for _, s in history])[None]  # [1, To * state_dim]
    if sampler["kind"] == "ctm":
        x = ref.sample_ctm(nets["action_head"], f_sem, proprio, noise, sampler["steps"], sampler["gamma"])
    else:
        x = ref.sample_edm(nets["teacher"], f_sem, proprio, noise, sampler["steps"], sampler["solver"])
    scale, offset = limits(cfg["normalization"]["action"])
    return (x - offset) / scale, proprio


def make_fixture(cfg, nets, path, seed=3):
    gen = np.random.default_rng(seed)
    h, w = 37, 45  # odd, non-square frames: the resize must handle both axes on their own
    out, observations = {}, []
    lo, hi = np.array(cfg["normalization"]["state"]["min"]), np.array(cfg["normalization"]["state"]["max"])
    for o in range(2):
        obs = {}
        for cam in cfg["cameras"]:
            frame = gen.integers(0, 256, (h, w, 3), dtype=np.uint8)
            ms = []
            for _ in range(2):  # two overlapping rectangles, so that the colour order of the overlap is tested
                y0, x0 = gen.integers(0, h // 2), gen.integers(0, w // 2)
                m = np.zeros((h, w), np.uint8)
                m[y0:y0 + gen.integers(h // 3, h // 2 + 6), x0:x0 + gen.integers(w // 3, w // 2 + 6)] = 1
                ms.append(m)
            assert (ms[0] & ms[1]).any()
            obs[cam] = (frame, ms)
            out[f"obs{o}.{cam}.frame"] = torch.from_numpy(frame.astype(np.float32))
            for k, m in enumerate(ms):
                out[f"obs{o}.{cam}.mask{k}"] = torch.from_numpy(m.astype(np.float32))
        state = torch.from_numpy(lo + gen.random(lo.shape) * (hi - lo)).float()
        out[f"obs{o}.state"] = state
        observations.append((obs, state))

    # The torch resize against the literal triangle filter, on every frame and mask image.
    diff = 0.0
    for obs, _ in observations:
        for frame, ms in obs.values():
            for img in (frame, mask_image(frame, ms, "color_coded"), mask_image(frame, ms, "masked_frame")):
                for size in (cfg["perception"]["vit"]["image_size"], cfg["perception"]["hr_image_size"]):
                    diff = max(diff, (resize(to_chw(img), size) - resize_literal(to_chw(img), size)).abs().max().item())
    print(f"torch antialiased bilinear vs literal triangle filter: max |diff| = {diff:.2e}")
    assert diff < 1e-5, "the torch resize is not the image crate's triangle filter"

    scale, offset = limits(cfg["normalization"]["state"])
    with torch.no_grad():
        steps = []
        for o, (obs, state) in enumerate(observations):
            lr, masks, hr = preprocess(cfg, obs)
            steps.append((nets["perception"](lr, masks, hr), state * scale + offset))
            if o == 1:
                out.update({"expected.lr_frames.obs1": lr, "expected.masks.obs1": masks,
                            "expected.hr_frames.obs1": hr, "expected.f_sem.obs1": steps[-1][0]})
                # The other mask style on the same observation, for the preprocessing alone.
                out["expected.masks_masked_frame.obs1"] = preprocess(dict(cfg, mask_style="masked_frame"), obs)[1]
        to = cfg["obs_horizon"]
        hist0 = [steps[0]] * to  # first act() of an episode: the history is filled with the first observation
        hist1 = (hist0 + [steps[1]])[-to:]
        head = cfg["action_head"]
        shape = (1, 1, head["chunk_len"], head["action_dim"])
        out["noise.ctm"], out["noise.edm"] = torch.randn(shape), torch.randn(shape)
        out["expected.ctm.act0"], _ = act(cfg, nets, hist0, CTM, out["noise.ctm"])
        out["expected.ctm.act1"], out["expected.proprio.act1"] = act(cfg, nets, hist1, CTM, out["noise.ctm"])
        out["expected.edm.act1"], _ = act(cfg, nets, hist1, EDM_HEUN_4, out["noise.edm"])
    out = {k: v.float().contiguous() for k, v in out.items()}
    for k, v in out.items():
        assert torch.isfinite(v).all(), k
    save_file(out, path, metadata=metadata(generator="tools/reference/make_policy.py --preset tiny", ctm_sampler=CTM,
                                           edm_sampler=EDM_HEUN_4, resize_max_abs_diff_torch_vs_triangle=diff))
    print(f"wrote {len(out)} tensors ({os.path.getsize(path) / 1e3:.1f} kB) to {path}")
    for k in ("expected.f_sem.obs1", "expected.ctm.act0", "expected.ctm.act1", "expected.edm.act1"):
        print(f"  {k}: {list(out[k].shape)} mean |x| {out[k].abs().mean():.3f} max |x| {out[k].abs().max():.3f}")


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--preset", choices=PRESETS, required=True)
    parser.add_argument("--out", help="policy directory (default: the preset's)")
    parser.add_argument("--fixture", default="tests/fixtures/policy_e2e.safetensors",
                        help="the end-to-end fixture (tiny preset only)")
    args = parser.parse_args()
    p = PRESETS[args.preset]
    cfg = make_config(p)
    nets = build(cfg, p["seed"])
    out = args.out or p["out"]
    os.makedirs(out, exist_ok=True)
    with open(os.path.join(out, "config.json"), "w") as f:
        json.dump(cfg, f, indent=2)
        f.write("\n")
    path = os.path.join(out, "model.safetensors")
    generator = f"tools/reference/make_policy.py --preset {args.preset}"
    save_file(state_dict(nets), path, metadata=metadata(generator=generator, seed=p["seed"]))
    print(f"wrote {out}/config.json and {path} ({os.path.getsize(path) / 1e6:.2f} MB)")
    if args.preset == "tiny":
        make_fixture(cfg, nets, args.fixture)


if __name__ == "__main__":
    main()
