#!/usr/bin/env python3
"""Converts MobileSAM's official checkpoint (`mobile_sam.pt` from github.com/ChaoningZhang/MobileSAM, the state dict
that ultralytics' build_mobile_sam and MobileSAM's own sam_model_registry["vit_t"] load) into the segmenter's weight
file: the `image_encoder.*` (TinyViT), `prompt_encoder.*` and `mask_decoder.*` tensors under their own names, as
safetensors. BatchNorm statistics stay as they are (the runtime folds them at load); the classifier head and the
non-persistent buffers are not in the checkpoint. With --half the tensors are stored as float16 (half the size; the
runtime upcasts them), otherwise as float32.

Usage: python tools/train/convert_mobile_sam.py mobile_sam.pt --out segmenter.safetensors [--half]
"""
import argparse
import sys

import torch
from safetensors.torch import save_file

PARTS = ("image_encoder.", "prompt_encoder.", "mask_decoder.")


def convert(state_dict, half=False):
    """The segmenter's tensors from a MobileSAM state dict; raises ValueError naming what is missing or foreign."""
    if "model" in state_dict and isinstance(state_dict["model"], dict):
        state_dict = state_dict["model"]
    missing = [p for p in PARTS if not any(k.startswith(p) for k in state_dict)]
    if missing:
        raise ValueError(f"not a MobileSAM checkpoint: no {', '.join(p + '*' for p in missing)} tensors")
    foreign = sorted(k for k in state_dict if not k.startswith(PARTS))
    if foreign:
        raise ValueError(f"unexpected tensors outside {PARTS}: {foreign[:5]}{' ...' if len(foreign) > 5 else ''}")
    out = {}
    for k, v in state_dict.items():
        v = v.detach().cpu().contiguous()
        if v.is_floating_point():
            v = v.half() if half else v.float()
        out[k] = v
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("checkpoint", help="mobile_sam.pt (a state dict, or a dict with a 'model' state dict)")
    ap.add_argument("--out", required=True)
    ap.add_argument("--half", action="store_true", help="store float16")
    args = ap.parse_args()
    try:
        sd = torch.load(args.checkpoint, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 -- any unreadable file: say which and why
        sys.exit(f"{args.checkpoint}: cannot read it as a PyTorch checkpoint: {e!r}")
    try:
        tensors = convert(sd, args.half)
    except (ValueError, AttributeError, TypeError) as e:
        sys.exit(f"{args.checkpoint}: {e}")
    save_file(tensors, args.out, metadata={"converted_by": "tools/train/convert_mobile_sam.py"})
    print(f"wrote {len(tensors)} tensors to {args.out}")


if __name__ == "__main__":
    main()
