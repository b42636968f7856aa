"""PyTorch reference of the ImitDiff perception stack (tools/ twin of src/model/perception.rs), built on the
reference modules themselves: open_clip's VisionTransformer (E_LR), timm's ConvNeXt (E_HR), torchvision's
FeaturePyramidNetwork, and torch.nn.MultiheadAttention in the fusion and injection blocks. Its state_dict keys are
the ones the runtime loads (`vit.*` = open_clip `visual.*`, `convnext.*` = timm, `fpn.*` = torchvision, ...).
"""
import torch
from open_clip.transformer import QuickGELU, VisionTransformer
from timm.models.convnext import ConvNeXt
from torch import nn
from torchvision.ops import FeaturePyramidNetwork


class CrossBlock(nn.Module):
    """Pre-LN cross-attention then MLP, both residual. With grouped keys [B, N, S, D], query n sees only kv[:, n]."""

    def __init__(self, width, heads, mlp_ratio):
        super().__init__()
        self.norm_q, self.norm_kv, self.norm_mlp = nn.LayerNorm(width), nn.LayerNorm(width), nn.LayerNorm(width)
        self.attn = nn.MultiheadAttention(width, heads, batch_first=True)
        self.mlp = nn.Sequential(nn.Linear(width, mlp_ratio * width), nn.GELU(), nn.Linear(mlp_ratio * width, width))

    def forward(self, x, kv):
        q, kvn = self.norm_q(x), self.norm_kv(kv)
        if kv.dim() == 4:  # patch-level: every query is its own batch row over its own group
            b, n, s, d = kv.shape
            a = self.attn(q.reshape(b * n, 1, d), kvn.reshape(b * n, s, d), kvn.reshape(b * n, s, d),
                          need_weights=False)[0].reshape(b, n, d)
        else:
            a = self.attn(q, kvn, kvn, need_weights=False)[0]
        x = x + a
        return x + self.mlp(self.norm_mlp(x))


class Perception(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        v, c = cfg["vit"], cfg["convnext"]
        self.cfg = cfg
        self.vit = VisionTransformer(v["image_size"], v["patch_size"], v["width"], v["layers"], v["heads"], v["mlp_ratio"],
                                     output_dim=v["output_dim"], output_tokens=True,
                                     act_layer=QuickGELU if v["act"] == "quick_gelu" else nn.GELU)
        self.convnext = ConvNeXt(in_chans=3, num_classes=0, depths=c["depths"], dims=c["dims"])
        f = cfg["fpn_channels"]
        self.fpn = FeaturePyramidNetwork(c["dims"], f)
        self.hr_smooth = nn.Conv2d(f, f, 3, padding=1)
        self.hr_proj = nn.Conv2d(f, v["width"], 1)
        self.fusion = CrossBlock(v["width"], cfg["fusion_heads"], cfg["block_mlp_ratio"])
        self.mask_proj = nn.Linear(v["width"], v["width"])
        self.injection = nn.ModuleList(CrossBlock(v["width"], cfg["injection_heads"], cfg["block_mlp_ratio"])
                                       for _ in range(cfg["injection_blocks"]))

    def forward(self, lr_frames, masks, hr_frames):
        cams = lr_frames.shape[0]
        _, tokens = self.vit(torch.cat([lr_frames, masks]))
        f_lr, f_mask_raw = tokens[:cams], tokens[cams:]
        maps = self.convnext.forward_intermediates(hr_frames, indices=list(range(len(self.cfg["convnext"]["dims"]))),
                                                   intermediates_only=True)
        fused = list(self.fpn({str(i): m for i, m in enumerate(maps)}).values())
        x = self.hr_proj(self.hr_smooth(fused[self.cfg["hr_level"]]))
        d, grid = x.shape[1], self.cfg["vit"]["image_size"] // self.cfg["vit"]["patch_size"]
        m = x.shape[2] // grid
        # [cams, D, grid*M, grid*M] -> [cams, grid^2, M^2, D]: low-res token (i, j) owns its M x M patches.
        f_hr = x.reshape(cams, d, grid, m, grid, m).permute(0, 2, 4, 3, 5, 1).reshape(cams, grid * grid, m * m, d)
        x = self.fusion(f_lr, f_hr)
        f_mask = self.mask_proj(f_mask_raw)
        for blk in self.injection:
            x = blk(x, f_mask)
        return x
