//! The perception stack of Sec. III-B / III-C, as one graph builder: every camera, and both inputs of the shared
//! ViT (frames and semantic-mask images), in one batched pass.
//!
//! - E_LR: the ViT on [frames; mask images] -> F_LR and F_mask_raw (patch tokens; the class token takes no part).
//! - E_HR: ConvNeXt on the high-resolution frames -> stage maps -> FPN -> the fused map at `hr_level` (0 = the
//!   finest, the paper's literal reading) -> 3x3 conv `hr_smooth` (the paper's anti-aliasing conv) -> 1x1 conv
//!   `hr_proj` to the ViT width D = F_HR, its (grid * M)^2 positions regrouped so that low-res token (i, j) owns
//!   the M x M high-res patches of its own image region.
//! - Dual-resolution fusion `fusion`: a pre-LN block, patch-level cross-attention (each F_LR token queries only its
//!   group) then an MLP, both residual -> F_DR.
//! - Semantic injection: F_mask = `mask_proj`(F_mask_raw); `injection.{0..}` pre-LN cross-attention blocks with
//!   F_DR as queries and F_mask as keys / values (plus an MLP each) -> F_sem.
//!
//! The fusion and injection blocks share one layout, `CrossBlock`: norm_q, norm_kv, attn (torch's
//! MultiheadAttention, packed in_proj), norm_mlp, mlp.0 / mlp.2 (GELU). tools/reference/perception_ref.py is the PyTorch twin.

use crate::error::{Error, Result};
use crate::graph::{Activation, Graph, TensorId};
use crate::model::convnext::{ConvNext, ConvNextConfig};
use crate::model::fpn::{Fpn, FpnConfig};
use crate::model::layers::{in_proj, linear_params, norm_params, rows_of, Affine};
use crate::model::vit::{Vit, VitConfig};
use crate::model::weights::WeightReader;
use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PerceptionConfig {
    pub vit: VitConfig,
    pub convnext: ConvNextConfig,
    /// Side of the square high-resolution frames.
    pub hr_image_size: usize,
    pub fpn_channels: usize,
    /// Which fused FPN map is F_HR: 0 is the finest (stride 4).
    pub hr_level: usize,
    pub fusion_heads: usize,
    pub injection_blocks: usize,
    pub injection_heads: usize,
    /// MLP width of the fusion and injection blocks, as a multiple of D.
    pub block_mlp_ratio: usize,
}

impl PerceptionConfig {
    /// The paper's real-world setting: ViT-B/16 at 224 px, ConvNeXt-Base at 448 px, F_HR from the finest FPN level
    /// (112 x 112, so M = 8). Its 3x3 smoothing conv on that map is the costly part (see `real_world_fast`).
    pub fn real_world() -> PerceptionConfig {
        Self::preset(224, 448, 256, 0)
    }
    /// The same at a cheaper reading: F_HR from FPN level 1 (56 x 56, M = 4).
    pub fn real_world_fast() -> PerceptionConfig {
        Self::preset(224, 448, 256, 1)
    }
    /// The paper's simulation setting: 128 px low-res, 256 px high-res (M = 8 at level 0).
    pub fn simulation() -> PerceptionConfig {
        Self::preset(128, 256, 256, 0)
    }

    fn preset(lr: usize, hr: usize, fpn_channels: usize, hr_level: usize) -> PerceptionConfig {
        PerceptionConfig {
            vit: VitConfig::vit_b16(lr, crate::model::vit::VitActivation::QuickGelu),
            convnext: ConvNextConfig::base(),
            hr_image_size: hr,
            fpn_channels,
            hr_level,
            fusion_heads: 12,
            injection_blocks: 4,
            injection_heads: 12,
            block_mlp_ratio: 4,
        }
    }

    pub fn validate(&self) -> Result<()> {
        self.vit.validate()?;
        self.convnext.validate()?;
        let bad = |field: &str, msg: String| Err(Error::Config { field: format!("perception.{field}"), msg });
        let levels = self.convnext.dims.len();
        if self.hr_level >= levels {
            return bad(
                "hr_level",
                format!("FPN level {} does not exist; the ConvNeXt has levels 0..{}", self.hr_level, levels - 1),
            );
        }
        let stride = self.convnext.stride();
        if self.hr_image_size == 0 || self.hr_image_size % stride != 0 {
            return bad(
                "hr_image_size",
                format!("{} must be a positive multiple of the ConvNeXt's stride {stride}", self.hr_image_size),
            );
        }
        let (side, grid) = (self.hr_side(), self.vit.grid());
        if side % grid != 0 {
            return bad(
                "hr_image_size",
                format!(
                    "the F_HR map ({side} x {side} at level {}) does not split into the ViT's {grid} x {grid} grid: pick sizes whose ratio gives an integer M",
                    self.hr_level
                ),
            );
        }
        for (field, heads) in [("fusion_heads", self.fusion_heads), ("injection_heads", self.injection_heads)] {
            if heads == 0 || self.vit.width % heads != 0 {
                return bad(field, format!("width {} is not divisible by {heads} heads", self.vit.width));
            }
        }
        if self.fpn_channels == 0 || self.block_mlp_ratio == 0 {
            return bad("fpn_channels", "fpn_channels and block_mlp_ratio must be positive".into());
        }
        Ok(())
    }

    /// Side of the F_HR map.
    pub fn hr_side(&self) -> usize {
        self.hr_image_size / (4 << self.hr_level)
    }

    /// M: high-res patches per low-res token along each side.
    pub fn m(&self) -> usize {
        self.hr_side() / self.vit.grid()
    }
}

/// How a cross-attention projects its keys and values.
enum KeysValues {
    /// One linear, k | v, read in place by the attention.
    Packed(Affine),
    /// Two: the fusion's keys, [B, N, M^2, D], are the step's largest tensors (77 MB each at the real-world preset),
    /// and k | v in one would pass WebGPU's default 128 MiB binding.
    Apart(Affine, Affine),
}

/// Pre-LN cross-attention and MLP, both residual.
struct CrossBlock {
    norm_q: Affine,
    norm_kv: Affine,
    q: Affine,
    kv: KeysValues,
    out: Affine,
    norm_mlp: Affine,
    mlp: [Affine; 2],
}

impl CrossBlock {
    /// `grouped`: the fusion's block, whose keys and values stay apart (`KeysValues::Apart`).
    fn declare(
        g: &mut Graph,
        r: &mut WeightReader,
        name: &str,
        d: usize,
        hidden: usize,
        grouped: bool,
    ) -> Result<Self> {
        let attn = format!("{name}.attn");
        let in_proj = in_proj(r, &attn, d)?;
        let kv = if grouped {
            KeysValues::Apart(
                rows_of(g, &format!("{attn}.k"), &in_proj, d, 2 * d)?,
                rows_of(g, &format!("{attn}.v"), &in_proj, 2 * d, 3 * d)?,
            )
        } else {
            KeysValues::Packed(rows_of(g, &format!("{attn}.kv"), &in_proj, d, 3 * d)?)
        };
        Ok(CrossBlock {
            norm_q: norm_params(g, r, &format!("{name}.norm_q"), d)?,
            norm_kv: norm_params(g, r, &format!("{name}.norm_kv"), d)?,
            q: rows_of(g, &format!("{attn}.q"), &in_proj, 0, d)?,
            kv,
            out: linear_params(g, r, &format!("{attn}.out_proj"), d, d)?,
            norm_mlp: norm_params(g, r, &format!("{name}.norm_mlp"), d)?,
            mlp: [
                linear_params(g, r, &format!("{name}.mlp.0"), hidden, d)?,
                linear_params(g, r, &format!("{name}.mlp.2"), d, hidden)?,
            ],
        })
    }

    /// x [B, N, D]; kv [B, L, D] (dense) or [B, N, S, D] (grouped: query n sees only kv[:, n]).
    fn forward(&self, g: &mut Graph, x: TensorId, kv: TensorId, heads: usize) -> Result<TensorId> {
        let d = g.shape(x).last();
        let lin = |g: &mut Graph, t, p: Affine, act| g.linear(t, p.0, Some(p.1), act);
        let q = g.layer_norm(x, Some(self.norm_q.0), Some(self.norm_q.1), LN_EPS)?;
        let kvn = g.layer_norm(kv, Some(self.norm_kv.0), Some(self.norm_kv.1), LN_EPS)?;
        let q = lin(g, q, self.q, None)?;
        let scale = 1.0 / ((d / heads) as f32).sqrt();
        let a = match self.kv {
            KeysValues::Packed(kv_proj) => {
                let kv = lin(g, kvn, kv_proj, None)?;
                g.attention_kv(q, kv, None, heads, scale)?
            }
            KeysValues::Apart(k, v) => {
                let (k, v) = (lin(g, kvn, k, None)?, lin(g, kvn, v, None)?);
                match g.shape(kv).rank() {
                    4 => g.grouped_attention(q, k, v, heads, scale)?,
                    _ => g.attention(q, k, v, None, heads, scale)?,
                }
            }
        };
        let a = lin(g, a, self.out, None)?;
        let x = g.add(x, a)?;
        let m = g.layer_norm(x, Some(self.norm_mlp.0), Some(self.norm_mlp.1), LN_EPS)?;
        let m = lin(g, m, self.mlp[0], Some(Activation::GeluErf))?;
        let m = lin(g, m, self.mlp[1], None)?;
        g.add(x, m)
    }
}

const LN_EPS: f32 = 1e-5;

pub struct Perception {
    pub cfg: PerceptionConfig,
    vit: Vit,
    convnext: ConvNext,
    fpn: Fpn,
    hr_smooth: Affine,
    hr_proj: Affine,
    fusion: CrossBlock,
    mask_proj: Affine,
    injection: Vec<CrossBlock>,
}

impl Perception {
    /// Declares every weight, keys relative to the reader's prefix: `vit.` (open_clip `visual.` keys), `convnext.`
    /// (timm), `fpn.` (torchvision), `hr_smooth`, `hr_proj`, `fusion`, `mask_proj`, `injection.{i}`.
    pub fn declare(g: &mut Graph, cfg: &PerceptionConfig, r: &mut WeightReader) -> Result<Perception> {
        cfg.validate()?;
        let (d, c) = (cfg.vit.width, cfg.fpn_channels);
        let hidden = cfg.block_mlp_ratio * d;
        let vit = Vit::declare(g, &cfg.vit, &mut r.sub("vit."))?;
        let convnext = ConvNext::declare(g, &cfg.convnext, &mut r.sub("convnext."))?;
        let fpn_cfg = FpnConfig { in_channels: cfg.convnext.dims.clone(), out_channels: c };
        let fpn = Fpn::declare(g, &fpn_cfg, &mut r.sub("fpn."))?;
        let conv = |g: &mut Graph, r: &mut WeightReader, name: &str, shape: [usize; 4]| -> Result<Affine> {
            let w = g.weight(&format!("{name}.weight"), r.take(&format!("{name}.weight"), &shape)?)?;
            let b = g.weight(&format!("{name}.bias"), r.take(&format!("{name}.bias"), &[shape[0]])?)?;
            Ok((w, b))
        };
        let hr_smooth = conv(g, r, "hr_smooth", [c, c, 3, 3])?;
        let (w, b) = conv(g, r, "hr_proj", [d, c, 1, 1])?;
        let hr_proj = (g.reshape(w, [d, c])?, b);
        let fusion = CrossBlock::declare(g, r, "fusion", d, hidden, true)?;
        let mask_proj = linear_params(g, r, "mask_proj", d, d)?;
        let injection = (0..cfg.injection_blocks)
            .map(|i| CrossBlock::declare(g, r, &format!("injection.{i}"), d, hidden, false))
            .collect::<Result<_>>()?;
        Ok(Perception { cfg: cfg.clone(), vit, convnext, fpn, hr_smooth, hr_proj, fusion, mask_proj, injection })
    }

    /// F_sem [cams, N, D] from low-res frames and mask images [cams, 3, S, S] and high-res frames [cams, 3, S', S'].
    pub fn forward(
        &self,
        g: &mut Graph,
        lr_frames: TensorId,
        masks: TensorId,
        hr_frames: TensorId,
    ) -> Result<TensorId> {
        let c = &self.cfg;
        let cams = g.shape(lr_frames).dims()[0];
        let hr = g.shape(hr_frames).dims().to_vec();
        if g.shape(masks) != g.shape(lr_frames) || hr != [cams, 3, c.hr_image_size, c.hr_image_size] {
            return Err(Error::Shape {
                op: "perception".into(),
                msg: format!(
                    "need frames and masks [cams, 3, {0}, {0}] and high-res frames [cams, 3, {1}, {1}], got {2}, {3} and {hr:?}",
                    c.vit.image_size,
                    c.hr_image_size,
                    g.shape(lr_frames),
                    g.shape(masks)
                ),
            });
        }
        // One ViT pass over frames and masks together.
        let both = g.concat(&[lr_frames, masks], 0)?;
        let tokens = self.vit.tokens(g, both)?;
        let f_lr = g.slice(tokens, 0, 0, cams)?;
        let f_mask_raw = g.slice(tokens, 0, cams, 2 * cams)?;

        let maps = self.convnext.features(g, hr_frames)?;
        let fused = self.fpn.forward(g, &maps)?;
        g.set_scope("perception.hr");
        let x = g.conv2d(fused[c.hr_level], self.hr_smooth.0, Some(self.hr_smooth.1), [1, 1], [1, 1], 1)?;
        // [cams, C, grid*M, grid*M] -> [cams, grid, grid, M, M, C] -> [cams, grid^2, M^2, C], then the 1x1 conv
        // hr_proj as a linear over C: the same product as convolving first, with the regrouping done on C = 256
        // channels instead of D = 768.
        let (grid, m, ch) = (c.vit.grid(), c.m(), c.fpn_channels);
        let x = g.reshape(x, [cams, ch, grid, m, grid, m])?;
        let x = g.permute(x, &[0, 2, 4, 3, 5, 1])?;
        let x = g.reshape(x, [cams, grid * grid, m * m, ch])?;
        let f_hr = g.linear(x, self.hr_proj.0, Some(self.hr_proj.1), None)?;

        g.set_scope("perception.fusion");
        let f_dr = self.fusion.forward(g, f_lr, f_hr, c.fusion_heads)?;
        g.set_scope("perception.injection");
        let f_mask = g.linear(f_mask_raw, self.mask_proj.0, Some(self.mask_proj.1), None)?;
        let mut x = f_dr;
        for (i, blk) in self.injection.iter().enumerate() {
            g.set_scope(format!("perception.injection.{i}"));
            x = blk.forward(g, x, f_mask, c.injection_heads)?;
        }
        Ok(x)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::graph::planner::{plan, PlanLimits};
    use crate::model::weights::WeightFile;
    use safetensors::tensor::{serialize, Dtype, TensorView};

    /// The fusion block at the real-world preset (D = 768, 196 low-res tokens of two views, M = 8: 64 keys each)
    /// plans within WebGPU's default 128 MiB binding: its keys and values, 77 MB each, must stay apart.
    #[test]
    fn the_real_world_fusion_fits_webgpus_default_binding() {
        let cfg = PerceptionConfig::real_world();
        let (d, hidden, tokens) = (cfg.vit.width, cfg.block_mlp_ratio * cfg.vit.width, cfg.vit.grid().pow(2));
        let shapes: Vec<(String, Vec<usize>)> = [
            ("norm_q.weight", vec![d]),
            ("norm_q.bias", vec![d]),
            ("norm_kv.weight", vec![d]),
            ("norm_kv.bias", vec![d]),
            ("attn.in_proj_weight", vec![3 * d, d]),
            ("attn.in_proj_bias", vec![3 * d]),
            ("attn.out_proj.weight", vec![d, d]),
            ("attn.out_proj.bias", vec![d]),
            ("norm_mlp.weight", vec![d]),
            ("norm_mlp.bias", vec![d]),
            ("mlp.0.weight", vec![hidden, d]),
            ("mlp.0.bias", vec![hidden]),
            ("mlp.2.weight", vec![d, hidden]),
            ("mlp.2.bias", vec![d]),
        ]
        .into_iter()
        .map(|(k, s)| (format!("fusion.{k}"), s))
        .collect();
        let bytes: Vec<Vec<u8>> = shapes.iter().map(|(_, s)| vec![0u8; 4 * s.iter().product::<usize>()]).collect();
        let views = shapes
            .iter()
            .zip(&bytes)
            .map(|((k, s), b)| (k.clone(), TensorView::new(Dtype::F32, s.clone(), b).unwrap()))
            .collect::<Vec<_>>();
        let file = WeightFile::from_bytes(&serialize(views, None).unwrap(), "fusion.safetensors").unwrap();
        let mut g = Graph::new();
        let block = file.read("", |r| CrossBlock::declare(&mut g, r, "fusion", d, hidden, true)).unwrap();
        let lr = g.input("f_lr", [2, tokens, d]).unwrap();
        let hr = g.input("f_hr", [2, tokens, cfg.m() * cfg.m(), d]).unwrap();
        let y = block.forward(&mut g, lr, hr, cfg.fusion_heads).unwrap();
        g.output(y);
        let limits = PlanLimits { max_binding_bytes: 128 << 20, offset_alignment: 256, elem_bytes: 4 };
        plan(&g, limits).unwrap();
    }
}
