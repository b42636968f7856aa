//! torchvision's FeaturePyramidNetwork (../shared/SPEC.md section 7): 1x1 lateral convolutions, top-down nearest
//! upsampling (legacy rule) and addition, 3x3 output convolutions. Both key layouts load: torchvision >= 0.13's
//! `inner_blocks.{i}.0.weight` and the older `inner_blocks.{i}.weight`.

use crate::error::{Error, Result};
use crate::graph::{Graph, TensorId};
use crate::model::layers::Affine;
use crate::model::weights::WeightReader;
use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FpnConfig {
    /// Channels of each input map, finest first.
    pub in_channels: Vec<usize>,
    pub out_channels: usize,
}

pub struct Fpn {
    pub cfg: FpnConfig,
    inner: Vec<Affine>,
    layer: Vec<Affine>,
}

fn conv(g: &mut Graph, r: &mut WeightReader, block: &str, i: usize, shape: [usize; 4]) -> Result<Affine> {
    let mut take = |what: &str, s: &[usize]| {
        let (new, old) = (format!("{block}.{i}.0.{what}"), format!("{block}.{i}.{what}"));
        let t = r.take_either(&[new.as_str(), old.as_str()], s)?;
        g.weight(&new, t)
    };
    Ok((take("weight", &shape)?, take("bias", &[shape[0]])?))
}

impl Fpn {
    pub fn declare(g: &mut Graph, cfg: &FpnConfig, r: &mut WeightReader) -> Result<Fpn> {
        if cfg.in_channels.is_empty() || cfg.in_channels.contains(&0) || cfg.out_channels == 0 {
            return Err(Error::Config {
                field: "fpn.in_channels".into(),
                msg: format!("need positive channels, got {:?} -> {}", cfg.in_channels, cfg.out_channels),
            });
        }
        let o = cfg.out_channels;
        let mut inner = Vec::new();
        let mut layer = Vec::new();
        for (i, &c) in cfg.in_channels.iter().enumerate() {
            inner.push(conv(g, r, "inner_blocks", i, [o, c, 1, 1])?);
            layer.push(conv(g, r, "layer_blocks", i, [o, o, 3, 3])?);
        }
        Ok(Fpn { cfg: cfg.clone(), inner, layer })
    }

    /// The fused maps, finest first, each [B, out_channels, H_i, W_i].
    pub fn forward(&self, g: &mut Graph, maps: &[TensorId]) -> Result<Vec<TensorId>> {
        if maps.len() != self.inner.len() {
            return Err(Error::Shape {
                op: "fpn".into(),
                msg: format!("configured for {} levels, given {}", self.inner.len(), maps.len()),
            });
        }
        g.set_scope("fpn");
        let top = maps.len() - 1;
        let (w, b) = self.inner[top];
        let mut last = g.conv2d(maps[top], w, Some(b), [1, 1], [0, 0], 1)?;
        let (w, b) = self.layer[top];
        let mut out = vec![g.conv2d(last, w, Some(b), [1, 1], [1, 1], 1)?];
        for i in (0..top).rev() {
            let (w, b) = self.inner[i];
            let lateral = g.conv2d(maps[i], w, Some(b), [1, 1], [0, 0], 1)?;
            let d = g.shape(maps[i]).dims().to_vec();
            let top_down = g.upsample_nearest(last, [d[2], d[3]])?;
            last = g.add(lateral, top_down)?;
            let (w, b) = self.layer[i];
            out.insert(0, g.conv2d(last, w, Some(b), [1, 1], [1, 1], 1)?);
        }
        Ok(out)
    }
}
