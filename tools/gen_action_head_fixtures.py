#!/usr/bin/env python3
"""Generates tests/fixtures/action_head.safetensors: random-initialised action-head weights (three networks: an EDM
teacher, a CTM student, a DDPM/DDIM epsilon network), inputs, injected noise, one network evaluation each, every
sampler's final actions, and the schedules of k-diffusion and diffusers. tests/action_head.rs checks the runtime
against them. Seeded; versions pinned in tools/requirements.txt.
Usage: python tools/gen_action_head_fixtures.py [--out tests/fixtures/action_head.safetensors]
"""
import argparse
import json
import os
import sys

import torch
from safetensors.torch import save_file

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import action_head_ref as ref  # noqa: E402

torch.manual_seed(0)
BASE = dict(width=64, depth=2, heads=4, mlp_ratio=4, chunk_len=8, action_dim=4, cameras=2, tokens_per_camera=5,
            feature_dim=48, proprio_dim=7, time_embed_dim=32)
NETS = {
    "edm": dict(BASE, time_input_scale=1000.0, student=False),
    "ctm": dict(BASE, time_input_scale=1000.0, student=True),
    "eps": dict(BASE, time_input_scale=1.0, student=False),
}
B = 2
out = {}


def put(name, t):
    out[name] = t.detach().float().clone().contiguous()


nets = {}
for name, cfg in NETS.items():
    net = ref.ActionHead(cfg).eval()
    # nn.TransformerDecoder clones one layer, so every layer would start identical: re-draw every parameter so
    # that a mix-up of layers, or of q / k / v rows, cannot pass.
    with torch.no_grad():
        for p in net.parameters():
            p.copy_(torch.randn_like(p) * (0.5 / max(p.shape[-1], 1) ** 0.5 if p.dim() > 1 else 0.1))
    nets[name] = net
    for k, v in net.state_dict().items():
        put(f"{name}.{k}", v)

f_sem = torch.randn(B, BASE["cameras"] * BASE["tokens_per_camera"], BASE["feature_dim"])
proprio = torch.randn(B, BASE["proprio_dim"])
x = torch.randn(B, BASE["chunk_len"], BASE["action_dim"])
put("inputs.f_sem", f_sem)
put("inputs.proprio", proprio)
put("inputs.x", x)

with torch.no_grad():
    # One evaluation each: teacher at c_noise(2.5), student at (c_noise(2.5), c_noise(0.3)), eps net at t = 37.
    tb = lambda v: torch.full((B,), v)
    put("eval.edm", nets["edm"](x, tb(float(torch.log(torch.tensor(2.5)) / 4)), f_sem, proprio))
    put("eval.ctm", nets["ctm"](x, tb(float(torch.log(torch.tensor(2.5)) / 4)), f_sem, proprio,
                                tb(float(torch.log(torch.tensor(0.3)) / 4))))
    put("eval.eps", nets["eps"](x, tb(37.0), f_sem, proprio))

    shape = (B, BASE["chunk_len"], BASE["action_dim"])
    cases = {
        # name: (network, sampler settings as the Rust Sampler JSON, number of noise slices, reference call)
        "edm_heun_18": ("edm", {"kind": "edm", "steps": 18, "solver": "heun"}, 1,
                        lambda n, z: ref.sample_edm(n, f_sem, proprio, z, 18, "heun")),
        "edm_euler_10": ("edm", {"kind": "edm", "steps": 10, "solver": "euler"}, 1,
                         lambda n, z: ref.sample_edm(n, f_sem, proprio, z, 10, "euler")),
        "edm_heun_6_churn": ("edm", {"kind": "edm", "steps": 6, "solver": "heun", "s_churn": 10.0}, 7,
                             lambda n, z: ref.sample_edm(n, f_sem, proprio, z, 6, "heun", s_churn=10.0)),
        "ctm_1": ("ctm", {"kind": "ctm", "steps": 1, "gamma": 0.0}, 1,
                  lambda n, z: ref.sample_ctm(n, f_sem, proprio, z, 1)),
        "ctm_3_gamma": ("ctm", {"kind": "ctm", "steps": 3, "gamma": 0.5}, 3,
                        lambda n, z: ref.sample_ctm(n, f_sem, proprio, z, 3, gamma=0.5)),
        "ddpm_100": ("eps", {"kind": "ddpm", "steps": 100}, 100,
                     lambda n, z: ref.sample_diffusers("ddpm", n, f_sem, proprio, z, 100)),
        "ddpm_10": ("eps", {"kind": "ddpm", "steps": 10}, 10,
                    lambda n, z: ref.sample_diffusers("ddpm", n, f_sem, proprio, z, 10)),
        "ddim_8": ("eps", {"kind": "ddim", "steps": 8}, 1,
                   lambda n, z: ref.sample_diffusers("ddim", n, f_sem, proprio, z, 8)),
    }
    for name, (net, settings, k, run) in cases.items():
        noise = torch.randn(k, *shape)
        put(f"{name}.noise", noise)
        put(f"{name}.actions", run(nets[net], noise))

    kd = ref.load_k_diffusion_sampling()
    put("schedule.karras_18", kd.get_sigmas_karras(18, 0.002, 80.0, 7.0))
    ddpm = ref.diffusers_scheduler("ddpm", 100)
    put("schedule.betas", ddpm.betas)
    put("schedule.alphas_cumprod", ddpm.alphas_cumprod)
    put("schedule.ddpm_timesteps_100", ddpm.timesteps.float())
    put("schedule.ddim_timesteps_8", ref.diffusers_scheduler("ddim", 8).timesteps.float())
    put("schedule.ddim_timesteps_15", ref.diffusers_scheduler("ddim", 15).timesteps.float())

import diffusers  # noqa: E402

meta = {"generator": "tools/gen_action_head_fixtures.py", "torch": torch.__version__, "diffusers": diffusers.__version__,
        "networks": json.dumps(NETS), "samplers": json.dumps({k: [v[0], v[1]] for k, v in cases.items()})}
parser = argparse.ArgumentParser()
parser.add_argument("--out", default="tests/fixtures/action_head.safetensors")
path = parser.parse_args().out
save_file(out, path, metadata=meta)
print(f"wrote {len(out)} tensors ({os.path.getsize(path) / 1e6:.2f} MB) to {path}")
