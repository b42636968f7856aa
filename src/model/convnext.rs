//! The high-resolution encoder E_HR: timm's ConvNeXt (../shared/SPEC.md section 6), under timm's key names, with or
//! without open_clip's `visual.trunk.` prefix (the caller's reader prefix). Stem 4x4/4 conv + LayerNorm2d; stages
//! 1..3 open with LayerNorm2d + 2x2/2 conv; blocks are 7x7 depthwise conv, channel LayerNorm (eps 1e-6), MLP (erf
//! GELU), layer scale gamma, residual. timm runs the MLP channels-last; here it is the same product as 1x1
//! convolutions on NCHW maps, so no permutes are needed. Returns every stage's map (strides 4, 8, 16, 32), as
//! timm's forward_intermediates. The classifier head, if the checkpoint has one, is accepted and unused.

use crate::error::{Error, Result};
use crate::graph::{Activation, Graph, TensorId};
use crate::model::layers::Affine;
use crate::model::weights::WeightReader;
use crate::tensor::Tensor;
use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ConvNextConfig {
    pub depths: Vec<usize>,
    pub dims: Vec<usize>,
}

impl ConvNextConfig {
    /// timm's convnext_base (CLIP's ConvNeXt-Base trunk).
    pub fn base() -> ConvNextConfig {
        ConvNextConfig { depths: vec![3, 3, 27, 3], dims: vec![128, 256, 512, 1024] }
    }

    pub fn validate(&self) -> Result<()> {
        if self.depths.is_empty()
            || self.depths.len() > 16
            || self.depths.len() != self.dims.len()
            || self.dims.contains(&0)
        {
            return Err(Error::Config {
                field: "convnext.dims".into(),
                msg: format!(
                    "need one positive width per stage (1 to 16 stages), got depths {:?} and dims {:?}",
                    self.depths, self.dims
                ),
            });
        }
        Ok(())
    }

    /// Total downsampling of the last stage (`validate` bounds the stages, so this does not overflow).
    pub fn stride(&self) -> usize {
        4 << (self.dims.len() - 1)
    }
}

struct Block {
    conv_dw: Affine,
    norm: Affine,
    fc1: Affine,
    /// With the layer scale gamma folded in.
    fc2: Affine,
}

struct Stage {
    downsample: Option<(Affine, Affine)>,
    blocks: Vec<Block>,
}

pub struct ConvNext {
    pub cfg: ConvNextConfig,
    stem: (Affine, Affine),
    stages: Vec<Stage>,
}

/// timm's LayerNorm2d eps in ConvNeXt.
const LN_EPS: f32 = 1e-6;

fn param(g: &mut Graph, r: &mut WeightReader, name: &str, shape: &[usize]) -> Result<TensorId> {
    g.weight(name, r.take(name, shape)?)
}

fn conv(g: &mut Graph, r: &mut WeightReader, name: &str, w: [usize; 4]) -> Result<Affine> {
    Ok((param(g, r, &format!("{name}.weight"), &w)?, param(g, r, &format!("{name}.bias"), &[w[0]])?))
}

fn norm(g: &mut Graph, r: &mut WeightReader, name: &str, c: usize) -> Result<Affine> {
    Ok((param(g, r, &format!("{name}.weight"), &[c])?, param(g, r, &format!("{name}.bias"), &[c])?))
}

/// A Linear [out, inp] as the weight of a 1x1 convolution, each output channel o scaled by `scale[o]` (all ones
/// but for fc2).
fn linear_as_conv(
    g: &mut Graph,
    r: &mut WeightReader,
    name: &str,
    [out, inp]: [usize; 2],
    scale: Option<&[f32]>,
) -> Result<Affine> {
    let mut w = r.take(&format!("{name}.weight"), &[out, inp])?;
    let mut b = r.take(&format!("{name}.bias"), &[out])?;
    if let Some(scale) = scale {
        for (o, &s) in scale.iter().enumerate() {
            w.data[o * inp..(o + 1) * inp].iter_mut().for_each(|v| *v *= s);
            b.data[o] *= s;
        }
    }
    let w = g.weight(&format!("{name}.weight"), Tensor::new([out, inp, 1, 1], w.data)?)?;
    Ok((w, g.weight(&format!("{name}.bias"), b)?))
}

impl ConvNext {
    pub fn declare(g: &mut Graph, cfg: &ConvNextConfig, r: &mut WeightReader) -> Result<ConvNext> {
        cfg.validate()?;
        let d0 = cfg.dims[0];
        let stem = (conv(g, r, "stem.0", [d0, 3, 4, 4])?, norm(g, r, "stem.1", d0)?);
        let mut stages = Vec::new();
        for (i, (&depth, &c)) in cfg.depths.iter().zip(&cfg.dims).enumerate() {
            let s = format!("stages.{i}");
            let downsample = if i > 0 {
                let prev = cfg.dims[i - 1];
                Some((
                    norm(g, r, &format!("{s}.downsample.0"), prev)?,
                    conv(g, r, &format!("{s}.downsample.1"), [c, prev, 2, 2])?,
                ))
            } else {
                None
            };
            let mut blocks = Vec::new();
            for j in 0..depth {
                let b = format!("{s}.blocks.{j}");
                // The layer scale folded into fc2: gamma (W y + b) = (gamma W) y + gamma b, so the block's MLP ends
                // in one op (and, with the residual folded in at load, the block in four).
                let gamma = r.take(&format!("{b}.gamma"), &[c])?;
                blocks.push(Block {
                    conv_dw: conv(g, r, &format!("{b}.conv_dw"), [c, 1, 7, 7])?,
                    norm: norm(g, r, &format!("{b}.norm"), c)?,
                    fc1: linear_as_conv(g, r, &format!("{b}.mlp.fc1"), [4 * c, c], None)?,
                    fc2: linear_as_conv(g, r, &format!("{b}.mlp.fc2"), [c, 4 * c], Some(&gamma.data))?,
                });
            }
            stages.push(Stage { downsample, blocks });
        }
        r.skip("head.");
        Ok(ConvNext { cfg: cfg.clone(), stem, stages })
    }

    /// Stage maps of images [B, 3, S, S] (S a multiple of the total stride), finest first.
    pub fn features(&self, g: &mut Graph, images: TensorId) -> Result<Vec<TensorId>> {
        let dims = g.shape(images).dims().to_vec();
        let stride = self.cfg.stride();
        if dims.len() != 4 || dims[1] != 3 || dims[2] % stride != 0 || dims[3] % stride != 0 {
            return Err(Error::Shape {
                op: "convnext".into(),
                msg: format!("images must be [B, 3, H, W] with H and W multiples of {stride}, got {dims:?}"),
            });
        }
        g.set_scope("convnext.stem");
        let ((w, b), (nw, nb)) = self.stem;
        let x = g.conv2d(images, w, Some(b), [4, 4], [0, 0], 1)?;
        let mut x = g.layer_norm2d(x, Some(nw), Some(nb), LN_EPS)?;
        let mut maps = Vec::new();
        for (i, stage) in self.stages.iter().enumerate() {
            if let Some(((nw, nb), (w, b))) = stage.downsample {
                g.set_scope(format!("convnext.stages.{i}.downsample"));
                x = g.layer_norm2d(x, Some(nw), Some(nb), LN_EPS)?;
                x = g.conv2d(x, w, Some(b), [2, 2], [0, 0], 1)?;
            }
            let c = self.cfg.dims[i];
            for (j, blk) in stage.blocks.iter().enumerate() {
                g.set_scope(format!("convnext.stages.{i}.blocks.{j}"));
                let y = g.conv2d(x, blk.conv_dw.0, Some(blk.conv_dw.1), [1, 1], [3, 3], c)?;
                let y = g.layer_norm2d(y, Some(blk.norm.0), Some(blk.norm.1), LN_EPS)?;
                let y = g.conv2d(y, blk.fc1.0, Some(blk.fc1.1), [1, 1], [0, 0], 1)?;
                let y = g.unary(y, Activation::GeluErf)?;
                let y = g.conv2d(y, blk.fc2.0, Some(blk.fc2.1), [1, 1], [0, 0], 1)?;
                x = g.add(x, y)?;
            }
            maps.push(x);
        }
        Ok(maps)
    }
}
