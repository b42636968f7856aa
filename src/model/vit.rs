//! The low-resolution encoder E_LR: open_clip's VisionTransformer (../shared/SPEC.md section 5), under its key
//! names (`visual.*` in a CLIP checkpoint). Bias-free patch convolution, class token, learned positional embedding,
//! ln_pre, pre-LN blocks with packed q|k|v attention and QuickGELU or GELU MLPs, ln_post; returns the patch tokens
//! (post-ln_post, unprojected, as open_clip's `output_tokens=True`). The pooled projection `proj` is read and checked
//! but not used: the policy works on tokens. A positional embedding trained for another resolution (224-px CLIP
//! weights in the 128-px simulation preset) is resampled at load exactly as open_clip's resize_pos_embed does.

use crate::error::{Error, Result};
use crate::graph::{Activation, Graph, TensorId};
use crate::model::layers::{linear_params, norm_params, self_attention, self_attention_params, Affine};
use crate::model::weights::WeightReader;
use crate::tensor::Tensor;
use serde::{Deserialize, Serialize};

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum VitActivation {
    /// OpenAI CLIP weights.
    QuickGelu,
    /// LAION / open_clip-trained weights (erf GELU).
    Gelu,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VitConfig {
    pub image_size: usize,
    pub patch_size: usize,
    pub width: usize,
    pub layers: usize,
    pub heads: usize,
    /// MLP hidden width = mlp_ratio * width (open_clip stores the ratio as a float).
    pub mlp_ratio: f64,
    /// Width of the pooled projection `proj` in the checkpoint.
    pub output_dim: usize,
    pub act: VitActivation,
}

impl VitConfig {
    /// ViT-B/16 as in open_clip's model_configs/ViT-B-16.json, at a given resolution.
    pub fn vit_b16(image_size: usize, act: VitActivation) -> VitConfig {
        VitConfig {
            image_size,
            patch_size: 16,
            width: 768,
            layers: 12,
            heads: 12,
            mlp_ratio: 4.0,
            output_dim: 512,
            act,
        }
    }

    pub fn validate(&self) -> Result<()> {
        let bad = |field: &str, msg: String| Err(Error::Config { field: format!("vit.{field}"), msg });
        if self.patch_size == 0 || self.image_size == 0 || self.image_size % self.patch_size != 0 {
            return bad(
                "patch_size",
                format!(
                    "{} does not divide the image size {}; pick a multiple of it",
                    self.patch_size, self.image_size
                ),
            );
        }
        if self.width == 0 || self.heads == 0 || self.width % self.heads != 0 {
            return bad("heads", format!("width {} is not divisible by {} heads", self.width, self.heads));
        }
        if self.layers == 0 || !(self.mlp_ratio > 0.0) || self.output_dim == 0 {
            return bad("layers", "layers, mlp_ratio and output_dim must be positive".into());
        }
        let hidden = self.width as f64 * self.mlp_ratio;
        if !(1.0..=crate::tensor::MAX_ELEMENTS as f64).contains(&hidden) {
            return bad(
                "mlp_ratio",
                format!("gives an MLP width of {hidden}; need 1 to {}", crate::tensor::MAX_ELEMENTS),
            );
        }
        Ok(())
    }

    pub fn grid(&self) -> usize {
        self.image_size / self.patch_size
    }

    pub fn hidden(&self) -> usize {
        (self.width as f64 * self.mlp_ratio) as usize
    }
}

struct Block {
    ln_1: Affine,
    attn: [Affine; 2], // in_proj (q | k | v), out_proj
    ln_2: Affine,
    c_fc: Affine,
    c_proj: Affine,
}

pub struct Vit {
    pub cfg: VitConfig,
    conv1: TensorId,
    class_embedding: Tensor,
    positional_embedding: TensorId,
    ln_pre: Affine,
    blocks: Vec<Block>,
    ln_post: Affine,
}

/// open_clip's LayerNorm eps.
const LN_EPS: f32 = 1e-5;

impl Vit {
    /// Declares the weights (keys relative to the reader's prefix, for example `visual.`).
    pub fn declare(g: &mut Graph, cfg: &VitConfig, r: &mut WeightReader) -> Result<Vit> {
        cfg.validate()?;
        let (d, p, n) = (cfg.width, cfg.patch_size, cfg.grid() * cfg.grid());
        let conv1 = g.weight("conv1.weight", r.take("conv1.weight", &[d, 3, p, p])?)?;
        let class_embedding = r.take("class_embedding", &[d])?;
        // A checkpoint trained at another resolution has another grid: resample it as open_clip does at load.
        let pos = match r.shape("positional_embedding") {
            Some(&[rows, cols]) if cols == d && rows != n + 1 && rows > 0 => {
                let old = rows - 1;
                let side = (old as f64).sqrt().round() as usize;
                if side * side == old {
                    resize_pos_embed(&r.take("positional_embedding", &[rows, d])?, side, cfg.grid())
                } else {
                    r.take("positional_embedding", &[n + 1, d])?
                }
            }
            _ => r.take("positional_embedding", &[n + 1, d])?,
        };
        let positional_embedding = g.weight("positional_embedding", pos)?;
        let ln_pre = norm_params(g, r, "ln_pre", d)?;
        let mut blocks = Vec::new();
        for i in 0..cfg.layers {
            let b = format!("transformer.resblocks.{i}");
            blocks.push(Block {
                ln_1: norm_params(g, r, &format!("{b}.ln_1"), d)?,
                attn: self_attention_params(g, r, &format!("{b}.attn"), d)?,
                ln_2: norm_params(g, r, &format!("{b}.ln_2"), d)?,
                c_fc: linear_params(g, r, &format!("{b}.mlp.c_fc"), cfg.hidden(), d)?,
                c_proj: linear_params(g, r, &format!("{b}.mlp.c_proj"), d, cfg.hidden())?,
            });
        }
        let ln_post = norm_params(g, r, "ln_post", d)?;
        r.take("proj", &[d, cfg.output_dim])?;
        Ok(Vit { cfg: cfg.clone(), conv1, class_embedding, positional_embedding, ln_pre, blocks, ln_post })
    }

    /// Patch tokens of images [B, 3, S, S] (CLIP-normalised): [B, grid * grid, width], row-major over the grid.
    pub fn tokens(&self, g: &mut Graph, images: TensorId) -> Result<TensorId> {
        let c = &self.cfg;
        let dims = g.shape(images).dims().to_vec();
        if dims.len() != 4 || dims[1..] != [3, c.image_size, c.image_size] {
            return Err(Error::Shape {
                op: "vit".into(),
                msg: format!("images must be [B, 3, {0}, {0}], got {dims:?}", c.image_size),
            });
        }
        let (b, d, n) = (dims[0], c.width, c.grid() * c.grid());
        g.set_scope("vit.embed");
        let x = g.conv2d(images, self.conv1, None, [c.patch_size; 2], [0, 0], 1)?;
        let x = g.reshape(x, [b, d, n])?;
        let x = g.permute(x, &[0, 2, 1])?;
        // The class token is the same for every image: a constant [B, 1, D].
        let cls = self.class_embedding.data.repeat(b);
        let cls = g.weight("class_embedding:batched", Tensor::new([b, 1, d], cls)?)?;
        let x = g.concat(&[cls, x], 1)?;
        let x = g.add(x, self.positional_embedding)?;
        let mut x = g.layer_norm(x, Some(self.ln_pre.0), Some(self.ln_pre.1), LN_EPS)?;
        let act = match c.act {
            VitActivation::QuickGelu => Activation::QuickGelu,
            VitActivation::Gelu => Activation::GeluErf,
        };
        for (i, blk) in self.blocks.iter().enumerate() {
            g.set_scope(format!("vit.resblocks.{i}"));
            let a = g.layer_norm(x, Some(blk.ln_1.0), Some(blk.ln_1.1), LN_EPS)?;
            let a = self_attention(g, a, &blk.attn, c.heads)?;
            x = g.add(x, a)?;
            let m = g.layer_norm(x, Some(blk.ln_2.0), Some(blk.ln_2.1), LN_EPS)?;
            let m = g.linear(m, blk.c_fc.0, Some(blk.c_fc.1), Some(act))?;
            let m = g.linear(m, blk.c_proj.0, Some(blk.c_proj.1), None)?;
            x = g.add(x, m)?;
        }
        g.set_scope("vit.post");
        let x = g.layer_norm(x, Some(self.ln_post.0), Some(self.ln_post.1), LN_EPS)?;
        g.slice(x, 1, 1, n + 1)
    }
}

/// open_clip's resize_pos_embed: the class token's row is kept, the grid rows [old x old, D] are resampled to
/// [new x new, D] by torch's antialiased bicubic (F.interpolate(mode="bicubic", antialias=True,
/// align_corners=False): Keys' cubic with a = -0.5, widened by the scale when shrinking, weights normalised).
pub fn resize_pos_embed(pos: &Tensor, old: usize, new: usize) -> Tensor {
    let d = pos.shape.dims()[1];
    // Separable weights along one axis: (first input index, weights) per output index.
    let weights = |inp: usize, out: usize| -> Vec<(usize, Vec<f64>)> {
        let scale = inp as f64 / out as f64;
        let (support, invscale) = if scale >= 1.0 { (2.0 * scale, 1.0 / scale) } else { (2.0, 1.0) };
        let cubic = |x: f64| {
            let (x, a) = (x.abs(), -0.5);
            if x < 1.0 {
                ((a + 2.0) * x - (a + 3.0)) * x * x + 1.0
            } else if x < 2.0 {
                (((x - 5.0) * x + 8.0) * x - 4.0) * a
            } else {
                0.0
            }
        };
        (0..out)
            .map(|i| {
                let center = scale * (i as f64 + 0.5);
                let lo = ((center - support + 0.5) as i64).max(0) as usize;
                let hi = ((center + support + 0.5) as i64).min(inp as i64) as usize;
                let mut w: Vec<f64> = (lo..hi).map(|j| cubic((j as f64 - center + 0.5) * invscale)).collect();
                let total: f64 = w.iter().sum();
                if total != 0.0 {
                    w.iter_mut().for_each(|v| *v /= total);
                }
                (lo, w)
            })
            .collect()
    };
    let wx = weights(old, new);
    let grid = &pos.data[d..];
    // Along the width, then the height, as torch's separable pass.
    let mut rows = vec![0.0f64; old * new * d];
    for y in 0..old {
        for (x, (lo, w)) in wx.iter().enumerate() {
            for (k, wk) in w.iter().enumerate() {
                let src = &grid[(y * old + lo + k) * d..][..d];
                let dst = &mut rows[(y * new + x) * d..][..d];
                dst.iter_mut().zip(src).for_each(|(o, s)| *o += wk * *s as f64);
            }
        }
    }
    let mut data = pos.data[..d].to_vec();
    data.resize(d + new * new * d, 0.0);
    let mut out = vec![0.0f64; new * new * d];
    for (y, (lo, w)) in wx.iter().enumerate() {
        for x in 0..new {
            for (k, wk) in w.iter().enumerate() {
                let src = &rows[((lo + k) * new + x) * d..][..d];
                let dst = &mut out[(y * new + x) * d..][..d];
                dst.iter_mut().zip(src).for_each(|(o, s)| *o += wk * s);
            }
        }
    }
    data[d..].iter_mut().zip(&out).for_each(|(o, v)| *o = *v as f32);
    Tensor { shape: crate::tensor::Shape::new([new * new + 1, d]), data }
}
