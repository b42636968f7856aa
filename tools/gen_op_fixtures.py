#!/usr/bin/env python3
"""Generates tests/fixtures/ops.safetensors: inputs and PyTorch's outputs for the runtime's core ops.

The CPU backend is the reference every GPU kernel is tested against, so it is itself checked against PyTorch
(torch.nn.functional), code nobody here wrote. Each case stores `<case>.<name>` tensors: its inputs, weights and
`<case>.out`. tests/torch_ops.rs builds the same op from the same tensors and compares.

Reproducible: fixed seed, float32, versions pinned in tools/requirements.txt.
Usage: python tools/gen_op_fixtures.py [--out tests/fixtures/ops.safetensors]
"""
import argparse
import math

import torch
import torch.nn.functional as F
from safetensors.torch import save_file

torch.manual_seed(0)
cases = {}


def add(case, **tensors):
    for k, v in tensors.items():
        cases[f"{case}.{k}"] = v.detach().float().clone().contiguous()


def randn(*shape, std=1.0):
    return torch.randn(*shape) * std


# Linear layers with each activation the models use.
x, w, b = randn(3, 10, 45), randn(67, 45, std=0.2), randn(67, std=0.5)
add("linear_gelu", x=x, w=w, b=b, out=F.gelu(F.linear(x, w, b)))
add("linear_gelu_tanh", x=x, w=w, b=b, out=F.gelu(F.linear(x, w, b), approximate="tanh"))
y = F.linear(x, w, b)
add("linear_quick_gelu", x=x, w=w, b=b, out=y * torch.sigmoid(1.702 * y))  # open_clip's QuickGELU
add("linear_silu", x=x, w=w, b=b, out=F.silu(y))
add("linear_mish", x=x, w=w, b=b, out=F.mish(y))

# Convolutions of the perception stack.
x, w = randn(2, 3, 32, 48), randn(8, 3, 16, 16, std=0.1)
add("conv_patchify", x=x, w=w, out=F.conv2d(x, w, stride=16))
x, w, b = randn(2, 10, 13, 11), randn(10, 1, 7, 7, std=0.2), randn(10)
add("conv_depthwise", x=x, w=w, b=b, out=F.conv2d(x, w, b, padding=3, groups=10))
x, w, b = randn(2, 12, 9, 9), randn(20, 12, 2, 2, std=0.2), randn(20)
add("conv_downsample", x=x, w=w, b=b, out=F.conv2d(x, w, b, stride=2))
x, w, b = randn(1, 8, 7, 10), randn(6, 4, 3, 3, std=0.2), randn(6)
add("conv_3x3_groups2", x=x, w=w, b=b, out=F.conv2d(x, w, b, padding=1, groups=2))
x, w, b = randn(2, 13, 9, 7), randn(17, 13, 1, 1, std=0.2), randn(17)
add("conv_1x1", x=x, w=w, b=b, out=F.conv2d(x, w, b))

# Norms: last dim (eps 1e-5, CLIP), and channels of NCHW (eps 1e-6, timm's LayerNorm2d).
x, w, b = randn(5, 7, 129, std=2.0), randn(129), randn(129)
add("layer_norm", x=x, w=w, b=b, out=F.layer_norm(x, (129,), w, b, 1e-5))
x, w, b = randn(2, 19, 7, 9, std=1.5), randn(19), randn(19)
ln2d = F.layer_norm(x.permute(0, 2, 3, 1), (19,), w, b, 1e-6).permute(0, 3, 1, 2)
add("layer_norm2d", x=x, w=w, b=b, out=ln2d)

x = randn(7, 300, std=3.0)
add("softmax", x=x, out=torch.softmax(x, -1))

# Attention: 2 heads of 32 over 70 keys with an additive float mask, as F.scaled_dot_product_attention.
q, k, v = randn(2, 19, 64), randn(2, 70, 64), randn(2, 70, 64)
mask = randn(19, 70)
mask[:, 50:] = float("-inf")
heads = 2


def split(t):
    return t.view(t.shape[0], t.shape[1], heads, -1).transpose(1, 2)


o = F.scaled_dot_product_attention(split(q), split(k), split(v), attn_mask=mask, scale=0.3)
add("attention", q=q, k=k, v=v, mask=mask, out=o.transpose(1, 2).reshape(2, 19, 64))

# Patch-grouped attention: every query sees only its own group of S keys (SDPA per group).
B, G, S, D, heads = 2, 6, 16, 32, 4
q, k, v = randn(B, G, D), randn(B, G, S, D), randn(B, G, S, D)
qg = q.reshape(B * G, 1, heads, D // heads).transpose(1, 2)
kg = k.reshape(B * G, S, heads, D // heads).transpose(1, 2)
vg = v.reshape(B * G, S, heads, D // heads).transpose(1, 2)
o = F.scaled_dot_product_attention(qg, kg, vg)
add("grouped_attention", q=q, k=k, v=v, out=o.transpose(1, 2).reshape(B, G, D))

# Nearest upsampling, torch's legacy rule (torchvision's FPN uses it), to integer and non-integer sizes.
x = randn(2, 3, 5, 7)
add("upsample_2x", x=x, out=F.interpolate(x, size=(10, 14), mode="nearest"))
add("upsample_odd", x=x, out=F.interpolate(x, size=(12, 9), mode="nearest"))

x = randn(3, 50, 17)
add("mean_axis1", x=x, out=x.mean(1))

# DiT's timestep embedding (facebookresearch/DiT models.py TimestepEmbedder.timestep_embedding).
t = torch.tensor([0.0, 0.5, 3.0, 17.0, 999.0])
half = 128
freqs = torch.exp(-math.log(10000) * torch.arange(half, dtype=torch.float32) / half)
args = t[:, None] * freqs[None]
add("sinusoidal_dit", t=t, out=torch.cat([torch.cos(args), torch.sin(args)], -1))

parser = argparse.ArgumentParser()
parser.add_argument("--out", default="tests/fixtures/ops.safetensors")
path = parser.parse_args().out
save_file(cases, path, metadata={"generator": "tools/gen_op_fixtures.py", "torch": torch.__version__})
print(f"wrote {len(cases)} tensors to {path}")
