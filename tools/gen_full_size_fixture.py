#!/usr/bin/env python3
"""Full-size parity fixture for the opt-in test tests/full_size.rs: a random-initialised open_clip ViT-B/16 at 224 px
(OpenAI-style, QuickGELU) and a timm convnext_base at 448 px, their weights under the policy's keys
(perception.vit.*, perception.convnext.*), one input image each and the reference outputs (patch tokens; the four
stage maps). About 0.7 GB, so it is written to a directory of the caller's choosing, never committed.
Usage: python tools/gen_full_size_fixture.py OUT_DIR
"""
import json
import os
import sys

import open_clip
import timm
import torch
from safetensors.torch import save_file

out_dir = sys.argv[1]
os.makedirs(out_dir, exist_ok=True)
torch.manual_seed(0)
with torch.no_grad():
    vit = open_clip.create_model("ViT-B-16", pretrained=None, force_quick_gelu=True).visual.eval()
    vit.output_tokens = True
    cnx = timm.create_model("convnext_base", pretrained=False).eval()
    tensors = {f"perception.vit.{k}": v.contiguous() for k, v in vit.state_dict().items()}
    tensors.update({f"perception.convnext.{k}": v.contiguous() for k, v in cnx.state_dict().items()})
    lr, hr = torch.randn(1, 3, 224, 224), torch.randn(1, 3, 448, 448)
    tensors["data.lr"], tensors["data.hr"] = lr, hr
    tensors["data.tokens"] = vit(lr)[1].contiguous()
    for i, m in enumerate(cnx.forward_intermediates(hr, indices=[0, 1, 2, 3], intermediates_only=True)):
        tensors[f"data.stage{i}"] = m.contiguous()
path = os.path.join(out_dir, "full_size.safetensors")
save_file(tensors, path, metadata={"torch": torch.__version__, "open_clip": open_clip.__version__,
                                   "timm": timm.__version__, "vit": json.dumps("vit_b16_224_quick_gelu")})
print(f"wrote {len(tensors)} tensors ({os.path.getsize(path) / 1e9:.2f} GB) to {path}")
