#!/usr/bin/env python3
"""Converts real CLIP / timm checkpoints into the policy's perception weight layout, so that a user who has the
pretrained weights can run them:

  open_clip (a CLIP model's state dict, `visual.*` keys)      -> perception.vit.*       (E_LR)
  timm ConvNeXt (plain keys, `stem_0`-style features_only keys,
  or open_clip's `visual.trunk.*`)                            -> perception.convnext.*  (E_HR)

Inputs may be .safetensors or PyTorch .pt/.bin files (a dict, or a dict with "state_dict"); f16 / bf16 tensors are
kept as they are (the runtime upcasts them). The other perception weights (FPN, fusion, injection) come from
training; pass --merge to add them (and anything else) from an existing weight file.
Usage: python tools/train/convert_checkpoint.py --clip CLIP.pt --convnext CONVNEXT.safetensors
       [--merge trained.safetensors] --out model.safetensors
"""
import argparse
import re
import sys

import torch
from safetensors.torch import load_file, save_file


def load(path):
    if path.endswith(".safetensors"):
        return load_file(path)
    sd = torch.load(path, map_location="cpu", weights_only=True)
    return sd.get("state_dict", sd) if isinstance(sd, dict) else sd


def clip_visual(sd):
    out = {k[len("visual."):]: v for k, v in sd.items() if k.startswith("visual.") and not k.startswith("visual.trunk.")}
    if not out:
        sys.exit("no `visual.*` keys: is this an open_clip CLIP checkpoint?")
    return out


def convnext(sd):
    if any(k.startswith("visual.trunk.") for k in sd):
        sd = {k[len("visual.trunk."):]: v for k, v in sd.items() if k.startswith("visual.trunk.")}
    # features_only checkpoints flatten the first level: stem_0 -> stem.0, stages_1 -> stages.1
    sd = {re.sub(r"^(stem|stages)_(\d+)", r"\1.\2", k): v for k, v in sd.items()}
    if "stem.0.weight" not in sd:
        sys.exit("no `stem.0.weight`: is this a timm ConvNeXt checkpoint?")
    return sd


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--clip", help="open_clip checkpoint with visual.* keys")
    ap.add_argument("--convnext", help="timm ConvNeXt checkpoint (or an open_clip ConvNeXt CLIP)")
    ap.add_argument("--merge", help="existing policy weights to keep (trained FPN, fusion, injection, action head)")
    ap.add_argument("--prefix", default="perception.")
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    out = dict(load(args.merge)) if args.merge else {}
    if args.clip:
        for k, v in clip_visual(load(args.clip)).items():
            out[f"{args.prefix}vit.{k}"] = v
    if args.convnext:
        for k, v in convnext(load(args.convnext)).items():
            out[f"{args.prefix}convnext.{k}"] = v
    out = {k: v.contiguous() for k, v in out.items()}
    save_file(out, args.out, metadata={"converted_by": "tools/train/convert_checkpoint.py"})
    print(f"wrote {len(out)} tensors to {args.out}")


if __name__ == "__main__":
    main()
