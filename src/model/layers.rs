//! Parameter groups shared by the model builders, under PyTorch's key names.

use crate::error::Result;
use crate::graph::{Graph, TensorId};
use crate::model::weights::WeightReader;
use crate::tensor::Tensor;

/// A weight and its bias.
pub type Affine = (TensorId, TensorId);

pub fn linear_params(g: &mut Graph, r: &mut WeightReader, name: &str, out: usize, inp: usize) -> Result<Affine> {
    let w = g.weight(&format!("{name}.weight"), r.take(&format!("{name}.weight"), &[out, inp])?)?;
    let b = g.weight(&format!("{name}.bias"), r.take(&format!("{name}.bias"), &[out])?)?;
    Ok((w, b))
}

/// Splits torch's packed in_proj [3D, D] / [3D] into q, k and v linears (rows q | k | v).
pub fn attention_params(g: &mut Graph, r: &mut WeightReader, name: &str, d: usize) -> Result<[Affine; 4]> {
    let w = r.take(&format!("{name}.in_proj_weight"), &[3 * d, d])?;
    let b = r.take(&format!("{name}.in_proj_bias"), &[3 * d])?;
    let mut parts = Vec::new();
    for (i, which) in ["q", "k", "v"].iter().enumerate() {
        let wi = Tensor::new([d, d], w.data[i * d * d..(i + 1) * d * d].to_vec())?;
        let bi = Tensor::new([d], b.data[i * d..(i + 1) * d].to_vec())?;
        parts.push((g.weight(&format!("{name}.{which}.weight"), wi)?, g.weight(&format!("{name}.{which}.bias"), bi)?));
    }
    let out = linear_params(g, r, &format!("{name}.out_proj"), d, d)?;
    Ok([parts[0], parts[1], parts[2], out])
}

pub fn norm_params(g: &mut Graph, r: &mut WeightReader, name: &str, d: usize) -> Result<Affine> {
    let w = g.weight(&format!("{name}.weight"), r.take(&format!("{name}.weight"), &[d])?)?;
    let b = g.weight(&format!("{name}.bias"), r.take(&format!("{name}.bias"), &[d])?)?;
    Ok((w, b))
}

/// torch.nn.MultiheadAttention on x attending to itself: q, k, v projections, fused attention, out projection.
pub fn self_attention(g: &mut Graph, x: TensorId, p: &[Affine; 4], heads: usize) -> Result<TensorId> {
    let d = g.shape(x).last();
    let lin = |g: &mut Graph, p: Affine| g.linear(x, p.0, Some(p.1), None);
    let (q, k, v) = (lin(g, p[0])?, lin(g, p[1])?, lin(g, p[2])?);
    let a = g.attention(q, k, v, None, heads, 1.0 / ((d / heads) as f32).sqrt())?;
    g.linear(a, p[3].0, Some(p[3].1), None)
}
