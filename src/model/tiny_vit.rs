//! MobileSAM's image encoder: TinyViT (Wu et al. 2022) with SAM's neck, exactly as ultralytics ships it
//! (`ultralytics/models/sam/modules/tiny_encoder.py`), under the official checkpoint's key names below the reader's
//! prefix (`image_encoder.` in `mobile_sam.pt`).
//!
//! - Patch embedding: two 3x3 stride-2 convolutions (each a `Conv2d_BN`: a bias-free convolution and BatchNorm,
//!   folded into one convolution at load) with GELU between: stride 4.
//! - Stage 0: MBConv blocks on the NCHW map (1x1 expand, GELU, 3x3 depthwise, GELU, 1x1 project, residual, GELU).
//! - Stages 1-3: TinyViT blocks on tokens: windowed self-attention (the map zero-padded to whole windows, the
//!   attention's LayerNorm inside the windows, a learned bias per head and relative offset) with a residual, a 3x3
//!   depthwise `Conv2d_BN` on the map (no residual), then an MLP (LayerNorm, GELU) with a residual.
//! - Patch merging after stages 0-2: 1x1, GELU, 3x3 depthwise of stride 2 (stride 1 where the output width is 320,
//!   448 or 576, the reference's rule, so the last merge keeps the map), GELU, 1x1.
//! - Neck: 1x1 to 256 channels, LayerNorm2d, 3x3, LayerNorm2d (no biases, eps 1e-6): the image embedding
//!   [B, 256, S/16, S/16].
//!
//! At load: BatchNorm folds into its convolution (eps 1e-5), each attention's qkv (packed per head: q, k, v) is
//! reordered to q | k | v across heads, one linear whose output the attention reads in place, and
//! `attention_biases` [heads, window^2] are gathered into the additive mask [1, heads, window^2, window^2] that the
//! attention op takes.

use crate::error::{Error, Result};
use crate::graph::{Activation, Graph, TensorId};
use crate::model::layers::{linear_params, norm_params, Affine};
use crate::model::weights::WeightReader;
use crate::tensor::Tensor;
use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TinyVitConfig {
    /// Side of the square input (SAM resizes the longest side to it and pads).
    pub image_size: usize,
    /// Width, depth, heads and attention window of each of the 4 stages (stage 0's heads and window are unused).
    pub embed_dims: Vec<usize>,
    pub depths: Vec<usize>,
    pub num_heads: Vec<usize>,
    pub window_sizes: Vec<usize>,
    pub mlp_ratio: f32,
    pub mbconv_expand_ratio: f32,
}

/// BatchNorm2d's eps in `Conv2d_BN`.
const BN_EPS: f32 = 1e-5;
/// LayerNorm's eps in the blocks (PyTorch's default), and LayerNorm2d's in the neck.
const LN_EPS: f32 = 1e-5;
const NECK_EPS: f32 = 1e-6;
/// SAM's prompt embedding width: the neck's output channels.
pub const EMBED_DIM: usize = 256;
/// Largest window side (its attention bias is [heads, side^4]).
const MAX_WINDOW: usize = 64;

impl TinyVitConfig {
    /// MobileSAM's encoder: 1024 px, widths 64/128/160/320, depths 2/2/6/2, heads 2/4/5/10, windows 7/7/14/7.
    pub fn mobile_sam() -> TinyVitConfig {
        TinyVitConfig {
            image_size: 1024,
            embed_dims: vec![64, 128, 160, 320],
            depths: vec![2, 2, 6, 2],
            num_heads: vec![2, 4, 5, 10],
            window_sizes: vec![7, 7, 14, 7],
            mlp_ratio: 4.0,
            mbconv_expand_ratio: 4.0,
        }
    }

    fn merge_stride(width: usize) -> usize {
        if matches!(width, 320 | 448 | 576) {
            1
        } else {
            2
        }
    }

    pub fn validate(&self) -> Result<()> {
        let bad = |field: &str, msg: String| Err(Error::Config { field: format!("segmenter.{field}"), msg });
        let four = |v: &[usize]| v.len() == 4 && !v.contains(&0);
        if !four(&self.embed_dims) || !four(&self.depths) || !four(&self.num_heads) || !four(&self.window_sizes) {
            return bad(
                "embed_dims",
                format!(
                    "embed_dims, depths, num_heads and window_sizes need 4 positive entries each, got {:?}, {:?}, \
                     {:?}, {:?}",
                    self.embed_dims, self.depths, self.num_heads, self.window_sizes
                ),
            );
        }
        for i in 1..4 {
            if !self.embed_dims[i].is_multiple_of(self.num_heads[i]) {
                return bad(
                    "num_heads",
                    format!("stage {i}: width {} is not divisible by {} heads", self.embed_dims[i], self.num_heads[i]),
                );
            }
            if self.window_sizes[i] > MAX_WINDOW {
                return bad("window_sizes", format!("stage {i}: window {} is over {MAX_WINDOW}", self.window_sizes[i]));
            }
        }
        // The reference sizes its stages for merges of stride 2, 2 and 1 (a total stride of 16): the last width
        // must be one of those its rule gives stride 1, the others not.
        let strides: Vec<usize> = self.embed_dims[1..].iter().map(|&w| Self::merge_stride(w)).collect();
        if strides != [2, 2, 1] {
            return bad(
                "embed_dims",
                format!(
                    "TinyViT's merges must have strides 2, 2, 1 (the last merge has stride 1 exactly when its width \
                     is 320, 448 or 576); widths {:?} give {strides:?}",
                    self.embed_dims
                ),
            );
        }
        if self.image_size == 0 || !self.image_size.is_multiple_of(16) || self.image_size > 4096 {
            return bad("image_size", format!("must be a positive multiple of 16 up to 4096, got {}", self.image_size));
        }
        for (name, r) in [("mlp_ratio", self.mlp_ratio), ("mbconv_expand_ratio", self.mbconv_expand_ratio)] {
            if !(r.is_finite() && r > 0.0 && r <= 16.0) {
                return bad(name, format!("must be in (0, 16], got {r}"));
            }
        }
        Ok(())
    }

    /// Side of the image embedding.
    pub fn embedding_side(&self) -> usize {
        self.image_size / 16
    }
}

struct MbConv {
    conv1: Affine,
    conv2: Affine,
    conv3: Affine,
}

struct Merge {
    conv1: Affine,
    conv2: Affine,
    conv3: Affine,
    stride: usize,
}

struct Block {
    norm: Affine,
    /// q | k | v, each with the heads side by side.
    qkv: Affine,
    proj: Affine,
    /// [1, heads, window^2, window^2].
    bias: TensorId,
    local_conv: Affine,
    mlp_norm: Affine,
    fc1: Affine,
    fc2: Affine,
}

struct Stage {
    mbconv: Vec<MbConv>,
    blocks: Vec<Block>,
    merge: Option<Merge>,
}

pub struct TinyVit {
    pub cfg: TinyVitConfig,
    stem: [Affine; 2],
    stages: Vec<Stage>,
    neck: [TensorId; 2],
    neck_norms: [Affine; 2],
}

/// A `Conv2d_BN` (`name.c` a bias-free convolution [o, i, k, k], `name.bn` a BatchNorm2d) as one convolution.
fn conv_bn(g: &mut Graph, r: &mut WeightReader, name: &str, w: [usize; 4]) -> Result<Affine> {
    let conv = r.take(&format!("{name}.c.weight"), &w)?;
    let o = w[0];
    let [gamma, beta, mean, var] =
        ["weight", "bias", "running_mean", "running_var"].map(|p| r.take(&format!("{name}.bn.{p}"), &[o]));
    let (gamma, beta, mean, var) = (gamma?, beta?, mean?, var?);
    r.skip(&format!("{name}.bn.num_batches_tracked"));
    let per = conv.data.len() / o;
    let mut weight = conv.data;
    let mut bias = vec![0.0; o];
    for c in 0..o {
        let scale = gamma.data[c] / (var.data[c] + BN_EPS).sqrt();
        weight[c * per..(c + 1) * per].iter_mut().for_each(|x| *x *= scale);
        bias[c] = beta.data[c] - mean.data[c] * scale;
    }
    Ok((
        g.weight(&format!("{name}.weight"), Tensor::new(w, weight)?)?,
        g.weight(&format!("{name}.bias"), Tensor::new([o], bias)?)?,
    ))
}

/// `name.qkv` [3 c, c], packed per head as (q, k, v), reordered to q | k | v with the heads side by side in each.
fn reorder_qkv(g: &mut Graph, r: &mut WeightReader, name: &str, c: usize, heads: usize) -> Result<Affine> {
    let w = r.take(&format!("{name}.qkv.weight"), &[3 * c, c])?;
    let b = r.take(&format!("{name}.qkv.bias"), &[3 * c])?;
    let hd = c / heads;
    let mut wp = Vec::with_capacity(3 * c * c);
    let mut bp = Vec::with_capacity(3 * c);
    for which in 0..3 {
        for h in 0..heads {
            let row0 = h * 3 * hd + which * hd;
            wp.extend_from_slice(&w.data[row0 * c..(row0 + hd) * c]);
            bp.extend_from_slice(&b.data[row0..row0 + hd]);
        }
    }
    let wt = g.weight(&format!("{name}.qkv.weight"), Tensor::new([3 * c, c], wp)?)?;
    Ok((wt, g.weight(&format!("{name}.qkv.bias"), Tensor::new([3 * c], bp)?)?))
}

/// `attention_biases` [heads, ws^2] gathered into [1, heads, ws^2, ws^2]: the bias of positions p1, p2 of a
/// window is that of their offset (|dy|, |dx|), which the reference numbers dy * ws + dx (its first-seen order).
fn attention_bias(g: &mut Graph, r: &mut WeightReader, name: &str, heads: usize, ws: usize) -> Result<TensorId> {
    let n = ws * ws;
    let table = r.take(&format!("{name}.attention_biases"), &[heads, n])?;
    let mut bias = Vec::with_capacity(heads * n * n);
    for h in 0..heads {
        for p1 in 0..n {
            for p2 in 0..n {
                let (dy, dx) = ((p1 / ws).abs_diff(p2 / ws), (p1 % ws).abs_diff(p2 % ws));
                bias.push(table.data[h * n + dy * ws + dx]);
            }
        }
    }
    g.weight(&format!("{name}.attention_bias"), Tensor::new([1, heads, n, n], bias)?)
}

impl TinyVit {
    pub fn declare(g: &mut Graph, cfg: &TinyVitConfig, r: &mut WeightReader) -> Result<TinyVit> {
        cfg.validate()?;
        let d = &cfg.embed_dims;
        let stem = [
            conv_bn(g, r, "patch_embed.seq.0", [d[0] / 2, 3, 3, 3])?,
            conv_bn(g, r, "patch_embed.seq.2", [d[0], d[0] / 2, 3, 3])?,
        ];
        let mut stages = Vec::new();
        for i in 0..4 {
            let (c, s) = (d[i], format!("layers.{i}"));
            let mut stage = Stage { mbconv: Vec::new(), blocks: Vec::new(), merge: None };
            for j in 0..cfg.depths[i] {
                let b = format!("{s}.blocks.{j}");
                if i == 0 {
                    let hidden = (c as f32 * cfg.mbconv_expand_ratio) as usize;
                    stage.mbconv.push(MbConv {
                        conv1: conv_bn(g, r, &format!("{b}.conv1"), [hidden, c, 1, 1])?,
                        conv2: conv_bn(g, r, &format!("{b}.conv2"), [hidden, 1, 3, 3])?,
                        conv3: conv_bn(g, r, &format!("{b}.conv3"), [c, hidden, 1, 1])?,
                    });
                    continue;
                }
                let (heads, ws) = (cfg.num_heads[i], cfg.window_sizes[i]);
                let hidden = (c as f32 * cfg.mlp_ratio) as usize;
                stage.blocks.push(Block {
                    norm: norm_params(g, r, &format!("{b}.attn.norm"), c)?,
                    qkv: reorder_qkv(g, r, &format!("{b}.attn"), c, heads)?,
                    proj: linear_params(g, r, &format!("{b}.attn.proj"), c, c)?,
                    bias: attention_bias(g, r, &format!("{b}.attn"), heads, ws)?,
                    local_conv: conv_bn(g, r, &format!("{b}.local_conv"), [c, 1, 3, 3])?,
                    mlp_norm: norm_params(g, r, &format!("{b}.mlp.norm"), c)?,
                    fc1: linear_params(g, r, &format!("{b}.mlp.fc1"), hidden, c)?,
                    fc2: linear_params(g, r, &format!("{b}.mlp.fc2"), c, hidden)?,
                });
            }
            if i < 3 {
                let o = d[i + 1];
                let m = format!("{s}.downsample");
                stage.merge = Some(Merge {
                    conv1: conv_bn(g, r, &format!("{m}.conv1"), [o, c, 1, 1])?,
                    conv2: conv_bn(g, r, &format!("{m}.conv2"), [o, 1, 3, 3])?,
                    conv3: conv_bn(g, r, &format!("{m}.conv3"), [o, o, 1, 1])?,
                    stride: TinyVitConfig::merge_stride(o),
                });
            }
            stages.push(stage);
        }
        let neck = [
            g.weight("neck.0.weight", r.take("neck.0.weight", &[EMBED_DIM, d[3], 1, 1])?)?,
            g.weight("neck.2.weight", r.take("neck.2.weight", &[EMBED_DIM, EMBED_DIM, 3, 3])?)?,
        ];
        let neck_norms = [norm_params(g, r, "neck.1", EMBED_DIM)?, norm_params(g, r, "neck.3", EMBED_DIM)?];
        // The classifier's norm and head: in the checkpoint, unused by the image encoder.
        r.skip("norm_head.");
        r.skip("head.");
        Ok(TinyVit { cfg: cfg.clone(), stem, stages, neck, neck_norms })
    }

    /// The image embedding [B, 256, S/16, S/16] of preprocessed images [B, 3, S, S].
    pub fn embed(&self, g: &mut Graph, images: TensorId) -> Result<TensorId> {
        let dims = g.shape(images).dims().to_vec();
        let s = self.cfg.image_size;
        if dims.len() != 4 || dims[1..] != [3, s, s] {
            return Err(Error::Shape {
                op: "tiny_vit".into(),
                msg: format!("images must be [B, 3, {s}, {s}], got {dims:?}"),
            });
        }
        let gelu = |g: &mut Graph, x| g.unary(x, Activation::GeluErf);
        g.set_scope("segmenter.patch_embed");
        let x = g.conv2d(images, self.stem[0].0, Some(self.stem[0].1), [2, 2], [1, 1], 1)?;
        let x = gelu(g, x)?;
        let mut x = g.conv2d(x, self.stem[1].0, Some(self.stem[1].1), [2, 2], [1, 1], 1)?;
        let mut side = s / 4;
        // Stage 0 works on the map, the others on tokens [B, side^2, C]; every merge takes a map.
        let mut tokens = None;
        for (i, stage) in self.stages.iter().enumerate() {
            let c = self.cfg.embed_dims[i];
            for (j, mb) in stage.mbconv.iter().enumerate() {
                g.set_scope(format!("segmenter.layers.{i}.blocks.{j}"));
                let y = g.conv2d(x, mb.conv1.0, Some(mb.conv1.1), [1, 1], [0, 0], 1)?;
                let y = gelu(g, y)?;
                let hidden = g.shape(y).dims()[1];
                let y = g.conv2d(y, mb.conv2.0, Some(mb.conv2.1), [1, 1], [1, 1], hidden)?;
                let y = gelu(g, y)?;
                let y = g.conv2d(y, mb.conv3.0, Some(mb.conv3.1), [1, 1], [0, 0], 1)?;
                let y = g.add(y, x)?;
                x = gelu(g, y)?;
            }
            for (j, blk) in stage.blocks.iter().enumerate() {
                g.set_scope(format!("segmenter.layers.{i}.blocks.{j}"));
                let t = tokens.expect("stages after the first start from the merge's tokens");
                let heads = self.cfg.num_heads[i];
                tokens = Some(self.block(g, blk, t, side, c, heads, self.cfg.window_sizes[i])?);
            }
            if let Some(m) = &stage.merge {
                g.set_scope(format!("segmenter.layers.{i}.downsample"));
                if let Some(t) = tokens {
                    x = tokens_to_map(g, t, side)?;
                }
                let o = self.cfg.embed_dims[i + 1];
                let y = g.conv2d(x, m.conv1.0, Some(m.conv1.1), [1, 1], [0, 0], 1)?;
                let y = gelu(g, y)?;
                let y = g.conv2d(y, m.conv2.0, Some(m.conv2.1), [m.stride, m.stride], [1, 1], o)?;
                let y = gelu(g, y)?;
                let y = g.conv2d(y, m.conv3.0, Some(m.conv3.1), [1, 1], [0, 0], 1)?;
                side = g.shape(y).dims()[2];
                tokens = Some(map_to_tokens(g, y)?);
            }
        }
        g.set_scope("segmenter.neck");
        let t = tokens.expect("the last stage ends in tokens");
        let x = tokens_to_map(g, t, side)?;
        let x = g.conv2d(x, self.neck[0], None, [1, 1], [0, 0], 1)?;
        let x = g.layer_norm2d(x, Some(self.neck_norms[0].0), Some(self.neck_norms[0].1), NECK_EPS)?;
        let x = g.conv2d(x, self.neck[1], None, [1, 1], [1, 1], 1)?;
        g.layer_norm2d(x, Some(self.neck_norms[1].0), Some(self.neck_norms[1].1), NECK_EPS)
    }

    /// One TinyViT block on tokens x [B, side^2, C].
    #[allow(clippy::too_many_arguments)]
    fn block(
        &self,
        g: &mut Graph,
        blk: &Block,
        x: TensorId,
        side: usize,
        c: usize,
        heads: usize,
        ws: usize,
    ) -> Result<TensorId> {
        let b = g.shape(x).dims()[0];
        // Windows: the map [B, side, side, C] zero-padded to whole windows, then [B * nw^2, ws^2, C].
        let nw = side.div_ceil(ws);
        let padded = nw * ws;
        let mut m = g.reshape(x, [b, side, side, c])?;
        if padded > side {
            let pad = padded - side;
            let zeros_b = g.weight("zeros", Tensor::zeros([b, pad, side, c]))?;
            m = g.concat(&[m, zeros_b], 1)?;
            let zeros_r = g.weight("zeros", Tensor::zeros([b, padded, pad, c]))?;
            m = g.concat(&[m, zeros_r], 2)?;
        }
        let w = g.reshape(m, [b, nw, ws, nw, ws, c])?;
        let w = g.permute(w, &[0, 1, 3, 2, 4, 5])?;
        let w = g.reshape(w, [b * nw * nw, ws * ws, c])?;
        let h = g.layer_norm(w, Some(blk.norm.0), Some(blk.norm.1), LN_EPS)?;
        let qkv = g.linear(h, blk.qkv.0, Some(blk.qkv.1), None)?;
        let a = g.attention_qkv(qkv, Some(blk.bias), heads, 1.0 / ((c / heads) as f32).sqrt())?;
        let a = g.linear(a, blk.proj.0, Some(blk.proj.1), None)?;
        // Windows back to the map, the padding cropped.
        let a = g.reshape(a, [b, nw, nw, ws, ws, c])?;
        let a = g.permute(a, &[0, 1, 3, 2, 4, 5])?;
        let mut a = g.reshape(a, [b, padded, padded, c])?;
        if padded > side {
            a = g.slice(a, 1, 0, side)?;
            a = g.slice(a, 2, 0, side)?;
        }
        let a = g.reshape(a, [b, side * side, c])?;
        let x = g.add(x, a)?;
        // The depthwise local convolution on the map, without a residual.
        let map = tokens_to_map(g, x, side)?;
        let map = g.conv2d(map, blk.local_conv.0, Some(blk.local_conv.1), [1, 1], [1, 1], c)?;
        let x = map_to_tokens(g, map)?;
        let y = g.layer_norm(x, Some(blk.mlp_norm.0), Some(blk.mlp_norm.1), LN_EPS)?;
        let y = g.linear(y, blk.fc1.0, Some(blk.fc1.1), Some(Activation::GeluErf))?;
        let y = g.linear(y, blk.fc2.0, Some(blk.fc2.1), None)?;
        g.add(x, y)
    }
}

/// Tokens [B, side^2, C] (row-major positions) as the map [B, C, side, side].
fn tokens_to_map(g: &mut Graph, t: TensorId, side: usize) -> Result<TensorId> {
    let d = g.shape(t).dims().to_vec();
    let m = g.permute(t, &[0, 2, 1])?;
    g.reshape(m, [d[0], d[2], side, side])
}

/// The map [B, C, H, W] as tokens [B, H * W, C].
fn map_to_tokens(g: &mut Graph, m: TensorId) -> Result<TensorId> {
    let d = g.shape(m).dims().to_vec();
    let t = g.reshape(m, [d[0], d[1], d[2] * d[3]])?;
    g.permute(t, &[0, 2, 1])
}
