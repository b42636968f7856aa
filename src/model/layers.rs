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

/// torch.nn.MultiheadAttention's in_proj [3D, D] / [3D], rows q | k | v.
pub fn in_proj(r: &mut WeightReader, name: &str, d: usize) -> Result<(Tensor, Tensor)> {
    Ok((r.take(&format!("{name}.in_proj_weight"), &[3 * d, d])?, r.take(&format!("{name}.in_proj_bias"), &[3 * d])?))
}

/// Rows [from, to) of a weight [rows, cols] (or a bias [rows]) as a weight of the graph.
pub fn rows(g: &mut Graph, name: &str, t: &Tensor, from: usize, to: usize) -> Result<TensorId> {
    let cols = if t.shape.rank() > 1 { t.shape.last() } else { 1 };
    let mut dims = t.shape.dims().to_vec();
    dims[0] = to - from;
    g.weight(name, Tensor::new(dims, t.data[from * cols..to * cols].to_vec())?)
}

/// Rows [from, to) of a weight [rows, cols] and of its bias, as one linear.
pub fn rows_of(g: &mut Graph, name: &str, (w, b): &(Tensor, Tensor), from: usize, to: usize) -> Result<Affine> {
    Ok((rows(g, &format!("{name}.weight"), w, from, to)?, rows(g, &format!("{name}.bias"), b, from, to)?))
}

/// Self-attention's weights: in_proj whole, one linear whose q | k | v the attention reads in place
/// (`self_attention`), and out_proj.
pub fn self_attention_params(g: &mut Graph, r: &mut WeightReader, name: &str, d: usize) -> Result<[Affine; 2]> {
    let (w, b) = in_proj(r, name, d)?;
    let qkv = (g.weight(&format!("{name}.in_proj_weight"), w)?, g.weight(&format!("{name}.in_proj_bias"), b)?);
    Ok([qkv, linear_params(g, r, &format!("{name}.out_proj"), d, d)?])
}

pub fn norm_params(g: &mut Graph, r: &mut WeightReader, name: &str, d: usize) -> Result<Affine> {
    let w = g.weight(&format!("{name}.weight"), r.take(&format!("{name}.weight"), &[d])?)?;
    let b = g.weight(&format!("{name}.bias"), r.take(&format!("{name}.bias"), &[d])?)?;
    Ok((w, b))
}

/// torch.nn.MultiheadAttention on x attending to itself: one packed q | k | v projection, fused attention reading
/// it in place, out projection.
pub fn self_attention(g: &mut Graph, x: TensorId, p: &[Affine; 2], heads: usize) -> Result<TensorId> {
    let d = g.shape(x).last();
    let qkv = g.linear(x, p[0].0, Some(p[0].1), None)?;
    let a = g.attention_qkv(qkv, None, heads, 1.0 / ((d / heads) as f32).sqrt())?;
    g.linear(a, p[1].0, Some(p[1].1), None)
}
