#!/usr/bin/env python3
"""Generates tests/fixtures/perception.safetensors from random-initialised reference modules (small configs):
- open_clip VisionTransformers (one with QuickGELU as OpenAI CLIP, one with GELU as LAION) under `<name>.visual.`,
  input images, and the patch tokens open_clip returns with output_tokens=True;
- a timm ConvNeXt, under timm's keys (`convnext.`) and open_clip's (`clip.visual.trunk.`), its input and the stage
  maps of forward_intermediates;
- a torchvision FeaturePyramidNetwork over those maps, under the current key layout (`fpn.`) and the pre-0.13 one
  (`fpn_v1.`), and its outputs.
- the whole perception stack of tools/perception_ref.py (F_sem of 2 cameras) under `perception.`;
- a 14 x 14-grid positional embedding and open_clip's resize_pos_embed of it to 8 x 8 and 20 x 20.
tests/perception.rs checks the runtime against them. Seeded; versions pinned in tools/requirements.txt.
Usage: python tools/gen_perception_fixtures.py [--out tests/fixtures/perception.safetensors]
"""
import argparse
import json
import os
import sys

import open_clip
import timm
import torch
import torchvision
from open_clip.transformer import QuickGELU, VisionTransformer
from safetensors.torch import save_file
from timm.models.convnext import ConvNeXt
from torchvision.ops import FeaturePyramidNetwork

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import perception_ref  # noqa: E402

torch.manual_seed(0)
CONVNEXT = dict(depths=[1, 1, 2, 1], dims=[16, 24, 32, 40])
FPN = dict(in_channels=[16, 24, 32, 40], out_channels=20)
PERCEPTION = dict(vit=dict(image_size=32, patch_size=8, width=48, layers=2, heads=4, mlp_ratio=4.0, output_dim=16,
                           act="quick_gelu"),
                  convnext=dict(depths=[1, 1, 1, 1], dims=[16, 24, 32, 40]), hr_image_size=64, fpn_channels=20,
                  hr_level=0, fusion_heads=4, injection_blocks=4, injection_heads=2, block_mlp_ratio=2)
CONFIGS = {
    "quick": dict(image_size=32, patch_size=8, width=64, layers=2, heads=4, mlp_ratio=4.0, output_dim=32, act="quick_gelu"),
    "gelu": dict(image_size=48, patch_size=16, width=48, layers=3, heads=2, mlp_ratio=2.0, output_dim=16, act="gelu"),
}
out = {}


def put(name, t):
    out[name] = t.detach().float().clone().contiguous()


def redraw(module):
    """Every parameter re-drawn (layer norms and layer scales included), so a skipped affine cannot pass."""
    for p in module.parameters():
        p.copy_(torch.randn_like(p) * (0.6 / max(p[0].numel(), 1) ** 0.5 if p.dim() > 1 else 0.3))


with torch.no_grad():
    for name, c in CONFIGS.items():
        vit = VisionTransformer(c["image_size"], c["patch_size"], c["width"], c["layers"], c["heads"], c["mlp_ratio"],
                                output_dim=c["output_dim"], output_tokens=True,
                                act_layer=QuickGELU if c["act"] == "quick_gelu" else torch.nn.GELU).eval()
        redraw(vit)
        for k, v in vit.state_dict().items():
            put(f"{name}.visual.{k}", v)
        images = torch.randn(3, 3, c["image_size"], c["image_size"])
        _, tokens = vit(images)
        put(f"{name}.images", images)
        put(f"{name}.tokens", tokens)




with torch.no_grad():
    cnx = ConvNeXt(in_chans=3, num_classes=10, depths=CONVNEXT["depths"], dims=CONVNEXT["dims"]).eval()
    redraw(cnx)
    for k, v in cnx.state_dict().items():
        put(f"convnext.{k}", v)
        put(f"clip.visual.trunk.{k}", v)
    x = torch.randn(2, 3, 64, 96)
    maps = cnx.forward_intermediates(x, indices=[0, 1, 2, 3], intermediates_only=True)
    put("data.convnext_input", x)
    for i, m in enumerate(maps):
        put(f"data.convnext_out{i}", m)
    fpn = FeaturePyramidNetwork(FPN["in_channels"], FPN["out_channels"]).eval()
    redraw(fpn)
    for k, v in fpn.state_dict().items():
        put(f"fpn.{k}", v)
        put("fpn_v1." + k.replace(".0.weight", ".weight").replace(".0.bias", ".bias"), v)
    fused = fpn({str(i): m for i, m in enumerate(maps)})
    for i, f in enumerate(fused.values()):
        put(f"data.fpn_out{i}", f)

with torch.no_grad():
    per = perception_ref.Perception(PERCEPTION).eval()
    redraw(per)
    for k, v in per.state_dict().items():
        put(f"perception.{k}", v)
    lr, masks, hr = torch.randn(2, 3, 32, 32), torch.randn(2, 3, 32, 32), torch.randn(2, 3, 64, 64)
    put("data.perception_lr", lr)
    put("data.perception_masks", masks)
    put("data.perception_hr", hr)
    put("data.perception_f_sem", per(lr, masks, hr))

with torch.no_grad():
    from types import SimpleNamespace

    from open_clip.model import resize_pos_embed

    src = torch.randn(197, 48)
    put("data.posemb_src", src)
    for grid in (8, 20):
        sd = {"visual.positional_embedding": src.clone()}
        resize_pos_embed(sd, SimpleNamespace(visual=SimpleNamespace(grid_size=(grid, grid), positional_embedding=None)))
        put(f"data.posemb_to{grid}", sd["visual.positional_embedding"])

parser = argparse.ArgumentParser()
parser.add_argument("--out", default="tests/fixtures/perception.safetensors")
path = parser.parse_args().out
save_file(out, path, metadata={"generator": "tools/gen_perception_fixtures.py", "torch": torch.__version__,
                               "open_clip": open_clip.__version__, "timm": timm.__version__,
                               "torchvision": torchvision.__version__, "vit": json.dumps(CONFIGS),
                               "convnext": json.dumps(CONVNEXT), "fpn": json.dumps(FPN),
                               "perception": json.dumps(PERCEPTION)})
print(f"wrote {len(out)} tensors ({os.path.getsize(path) / 1e6:.2f} MB) to {path}")
