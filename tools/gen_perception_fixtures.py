#!/usr/bin/env python3
"""Generates tests/fixtures/vit.safetensors: random-initialised open_clip VisionTransformers (small configs, one
with QuickGELU as OpenAI CLIP, one with GELU as LAION), their checkpoint keys under `<name>.visual.`, input images
and the patch tokens open_clip returns with output_tokens=True. tests/vit.rs checks the runtime against them.
Seeded; versions pinned in tools/requirements.txt.
Usage: python tools/gen_perception_fixtures.py [--out tests/fixtures/vit.safetensors]
"""
import argparse
import json
import os

import open_clip
import torch
from open_clip.transformer import QuickGELU, VisionTransformer
from safetensors.torch import save_file

torch.manual_seed(0)
CONFIGS = {
    "quick": dict(image_size=32, patch_size=8, width=64, layers=2, heads=4, mlp_ratio=4.0, output_dim=32, act="quick_gelu"),
    "gelu": dict(image_size=48, patch_size=16, width=48, layers=3, heads=2, mlp_ratio=2.0, output_dim=16, act="gelu"),
}
out = {}


def put(name, t):
    out[name] = t.detach().float().clone().contiguous()


with torch.no_grad():
    for name, c in CONFIGS.items():
        vit = VisionTransformer(c["image_size"], c["patch_size"], c["width"], c["layers"], c["heads"], c["mlp_ratio"],
                                output_dim=c["output_dim"], output_tokens=True,
                                act_layer=QuickGELU if c["act"] == "quick_gelu" else torch.nn.GELU).eval()
        # Re-draw every parameter (layer norms included) so that a skipped affine or a swapped tensor cannot pass.
        for p in vit.parameters():
            p.copy_(torch.randn_like(p) * (0.6 / max(p.shape[-1], 1) ** 0.5 if p.dim() > 1 else 0.3))
        for k, v in vit.state_dict().items():
            put(f"{name}.visual.{k}", v)
        images = torch.randn(3, 3, c["image_size"], c["image_size"])
        _, tokens = vit(images)
        put(f"{name}.images", images)
        put(f"{name}.tokens", tokens)

parser = argparse.ArgumentParser()
parser.add_argument("--out", default="tests/fixtures/vit.safetensors")
path = parser.parse_args().out
save_file(out, path, metadata={"generator": "tools/gen_perception_fixtures.py", "torch": torch.__version__,
                               "open_clip": open_clip.__version__, "configs": json.dumps(CONFIGS)})
print(f"wrote {len(out)} tensors ({os.path.getsize(path) / 1e6:.2f} MB) to {path}")
