//! SAM's prompt encoder and mask decoder (Meta's `segment_anything`: `PromptEncoder`, `MaskDecoder`,
//! `TwoWayTransformer`; MobileSAM keeps them unchanged), under the official checkpoint's key names below the
//! readers' prefixes (`prompt_encoder.`, `mask_decoder.`).
//!
//! The prompt encoder runs on the host: a prompt is a few points, and its embedding (a random-Fourier encoding of
//! the coordinates plus a learned embedding per point kind) is a few hundred floats, an input of the decoder's
//! graph. Its dense positional encoding of the embedding grid is a constant, computed at load. Mask prompts
//! (`mask_downscaling`) are not supported: their weights are accepted and unused, and the decoder adds the
//! no-mask embedding everywhere, as SAM does without a mask prompt.
//!
//! The mask decoder is a graph: output tokens (IoU token, 4 mask tokens) and the prompt tokens attend to the image
//! embedding and it to them through the two-way transformer; the image side is upscaled 4x by two transposed
//! convolutions; each mask token's hypernetwork MLP gives the weights of its mask over the upscaled map, and an MLP
//! on the IoU token predicts each mask's IoU. All 4 masks are returned (SAM's single-mask output is the first, its
//! multimask outputs the other 3).

use crate::error::{Error, Result};
use crate::graph::{Activation, Graph, TensorId};
use crate::model::layers::{linear_params, norm_params, Affine};
use crate::model::weights::WeightReader;
use crate::tensor::Tensor;
use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SamDecoderConfig {
    /// Width of the prompt and image embeddings (SAM: 256, the image encoder's neck).
    pub embed_dim: usize,
    /// Side of the square model input the prompts' coordinates refer to (SAM: 1024).
    pub image_size: usize,
    /// Side of the image embedding (SAM: 64).
    pub embedding_side: usize,
    /// Two-way transformer blocks, heads, MLP width (SAM: 2, 8, 2048), and the IoU head's width (SAM: 256).
    pub depth: usize,
    pub heads: usize,
    pub mlp_dim: usize,
    pub iou_head_hidden: usize,
}

/// Mask tokens: SAM's single-mask output and its 3 multimask outputs.
pub const MASKS: usize = 4;
/// The cross-attentions' internal width is embed_dim / ATTENTION_DOWNSAMPLE.
const ATTENTION_DOWNSAMPLE: usize = 2;
const LN_EPS: f32 = 1e-5;
/// segment_anything's LayerNorm2d.
const LN2D_EPS: f32 = 1e-6;

impl SamDecoderConfig {
    /// SAM's (and MobileSAM's) decoder for 1024 px inputs.
    pub fn sam() -> SamDecoderConfig {
        SamDecoderConfig {
            embed_dim: 256,
            image_size: 1024,
            embedding_side: 64,
            depth: 2,
            heads: 8,
            mlp_dim: 2048,
            iou_head_hidden: 256,
        }
    }

    pub fn validate(&self) -> Result<()> {
        let bad = |field: &str, msg: String| Err(Error::Config { field: format!("segmenter.decoder.{field}"), msg });
        let d = self.embed_dim;
        if d == 0 || d > 4096 || !d.is_multiple_of(8 * ATTENTION_DOWNSAMPLE) {
            return bad("embed_dim", format!("must be a positive multiple of 16 up to 4096, got {d}"));
        }
        if self.heads == 0 || !(d / ATTENTION_DOWNSAMPLE).is_multiple_of(self.heads) {
            return bad("heads", format!("{} heads must divide the cross-attention width {}", self.heads, d / 2));
        }
        for (name, v) in [("depth", self.depth), ("mlp_dim", self.mlp_dim), ("iou_head_hidden", self.iou_head_hidden)] {
            if v == 0 || v > 1 << 16 {
                return bad(name, format!("must be in 1..=65536, got {v}"));
            }
        }
        if self.embedding_side == 0 || self.image_size == 0 || self.embedding_side > self.image_size {
            return bad(
                "embedding_side",
                format!("must be positive and at most image_size {}, got {}", self.image_size, self.embedding_side),
            );
        }
        Ok(())
    }
}

/// A point prompt's kind, as SAM's labels: 1 foreground, 0 background, -1 padding ("not a point").
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PointLabel {
    Background,
    Foreground,
    NotAPoint,
}

impl PointLabel {
    /// SAM's numeric label.
    pub fn from_sam(label: i64) -> Result<PointLabel> {
        match label {
            1 => Ok(PointLabel::Foreground),
            0 => Ok(PointLabel::Background),
            -1 => Ok(PointLabel::NotAPoint),
            _ => Err(Error::Input { name: "point label".into(), msg: format!("{label} is not 1, 0 or -1") }),
        }
    }
}

pub struct PromptEncoder {
    pub cfg: SamDecoderConfig,
    /// [2, embed_dim / 2]: the random Fourier features' frequencies.
    gaussian: Tensor,
    /// Foreground point, background point, box top-left, box bottom-right.
    point_embeddings: [Vec<f32>; 4],
    not_a_point: Vec<f32>,
    no_mask: Vec<f32>,
}

fn embedding_row(r: &mut WeightReader, name: &str, d: usize) -> Result<Vec<f32>> {
    Ok(r.take(name, &[1, d])?.data)
}

impl PromptEncoder {
    pub fn declare(cfg: &SamDecoderConfig, r: &mut WeightReader) -> Result<PromptEncoder> {
        cfg.validate()?;
        let d = cfg.embed_dim;
        let gaussian = r.take("pe_layer.positional_encoding_gaussian_matrix", &[2, d / 2])?;
        let mut rows = Vec::new();
        for i in 0..4 {
            rows.push(embedding_row(r, &format!("point_embeddings.{i}.weight"), d)?);
        }
        let point_embeddings: [Vec<f32>; 4] = rows.try_into().expect("four point embeddings");
        let not_a_point = embedding_row(r, "not_a_point_embed.weight", d)?;
        let no_mask = embedding_row(r, "no_mask_embed.weight", d)?;
        r.skip("mask_downscaling.");
        Ok(PromptEncoder { cfg: cfg.clone(), gaussian, point_embeddings, not_a_point, no_mask })
    }

    /// `PositionEmbeddingRandom._pe_encoding` of a point in [0, 1]^2 (x, y): [sin(2 pi c G), cos(2 pi c G)] with
    /// c = 2 p - 1, into `out` (embed_dim floats).
    fn encode(&self, x: f32, y: f32, out: &mut [f32]) {
        let half = self.cfg.embed_dim / 2;
        let (cx, cy) = (2.0 * x - 1.0, 2.0 * y - 1.0);
        for j in 0..half {
            let a = 2.0 * std::f32::consts::PI * (cx * self.gaussian.data[j] + cy * self.gaussian.data[half + j]);
            out[j] = a.sin();
            out[half + j] = a.cos();
        }
    }

    /// The encoding of a point in input pixels (pixel centres at +0.5, as SAM shifts them).
    fn encode_pixel(&self, p: [f32; 2], out: &mut [f32]) -> Result<()> {
        if !p.iter().all(|v| v.is_finite()) {
            return Err(Error::Input { name: "prompt".into(), msg: format!("coordinates {p:?} must be finite") });
        }
        let s = self.cfg.image_size as f32;
        self.encode((p[0] + 0.5) / s, (p[1] + 0.5) / s, out);
        Ok(())
    }

    /// Sparse embeddings [B, 2, D] of one box (x0, y0, x1, y1, input pixels) per object.
    pub fn embed_boxes(&self, boxes: &[[f32; 4]]) -> Result<Tensor> {
        let d = self.cfg.embed_dim;
        let mut out = vec![0.0; boxes.len() * 2 * d];
        for (b, rows) in boxes.iter().zip(out.chunks_exact_mut(2 * d)) {
            for (corner, row) in rows.chunks_exact_mut(d).enumerate() {
                self.encode_pixel([b[2 * corner], b[2 * corner + 1]], row)?;
                row.iter_mut().zip(&self.point_embeddings[2 + corner]).for_each(|(o, e)| *o += e);
            }
        }
        Tensor::new([boxes.len(), 2, d], out)
    }

    /// Sparse embeddings [B, N + 1, D] of N labelled points per object (the same N for each), with SAM's padding
    /// point appended (as SAM does when there is no box).
    pub fn embed_points(&self, points: &[Vec<([f32; 2], PointLabel)>]) -> Result<Tensor> {
        let d = self.cfg.embed_dim;
        let n = points.first().map_or(0, Vec::len);
        if points.iter().any(|p| p.len() != n) || n == 0 {
            return Err(Error::Input {
                name: "points".into(),
                msg: "every object needs the same number of points, at least one".into(),
            });
        }
        let mut out = vec![0.0; points.len() * (n + 1) * d];
        for (pts, rows) in points.iter().zip(out.chunks_exact_mut((n + 1) * d)) {
            let padding = ([0.0, 0.0], PointLabel::NotAPoint);
            for (&(p, label), row) in pts.iter().chain([&padding]).zip(rows.chunks_exact_mut(d)) {
                self.encode_pixel(p, row)?;
                let added = match label {
                    PointLabel::NotAPoint => {
                        row.fill(0.0);
                        &self.not_a_point
                    }
                    PointLabel::Background => &self.point_embeddings[0],
                    PointLabel::Foreground => &self.point_embeddings[1],
                };
                row.iter_mut().zip(added).for_each(|(o, e)| *o += e);
            }
        }
        Tensor::new([points.len(), n + 1, d], out)
    }

    /// The dense positional encoding [1, D, side, side] of the embedding grid's cell centres.
    pub fn dense_pe(&self) -> Tensor {
        let (d, side) = (self.cfg.embed_dim, self.cfg.embedding_side);
        let mut out = vec![0.0; d * side * side];
        let mut row = vec![0.0; d];
        for y in 0..side {
            for x in 0..side {
                self.encode((x as f32 + 0.5) / side as f32, (y as f32 + 0.5) / side as f32, &mut row);
                for (c, v) in row.iter().enumerate() {
                    out[(c * side + y) * side + x] = *v;
                }
            }
        }
        Tensor::new([1, d, side, side], out).expect("sizes agree")
    }
}

/// q, k, v and out projections of a `segment_anything` Attention.
struct Attention {
    proj: [Affine; 4],
}

impl Attention {
    fn declare(g: &mut Graph, r: &mut WeightReader, name: &str, d: usize, internal: usize) -> Result<Attention> {
        let p = |g: &mut Graph, r: &mut WeightReader, which: &str, out, inp| {
            linear_params(g, r, &format!("{name}.{which}_proj"), out, inp)
        };
        Ok(Attention {
            proj: [
                p(g, r, "q", internal, d)?,
                p(g, r, "k", internal, d)?,
                p(g, r, "v", internal, d)?,
                p(g, r, "out", d, internal)?,
            ],
        })
    }

    fn apply(&self, g: &mut Graph, q: TensorId, k: TensorId, v: TensorId, heads: usize) -> Result<TensorId> {
        let lin = |g: &mut Graph, x, p: Affine| g.linear(x, p.0, Some(p.1), None);
        let (q, k, v) = (lin(g, q, self.proj[0])?, lin(g, k, self.proj[1])?, lin(g, v, self.proj[2])?);
        let hd = g.shape(q).last() / heads;
        let a = g.attention(q, k, v, None, heads, 1.0 / (hd as f32).sqrt())?;
        lin(g, a, self.proj[3])
    }
}

struct TwoWayBlock {
    self_attn: Attention,
    token_to_image: Attention,
    image_to_token: Attention,
    mlp: [Affine; 2],
    norms: [Affine; 4],
}

/// A `segment_anything` MLP: linears with ReLU between them.
struct Mlp(Vec<Affine>);

impl Mlp {
    fn declare(g: &mut Graph, r: &mut WeightReader, name: &str, dims: &[usize]) -> Result<Mlp> {
        let layers = dims
            .windows(2)
            .enumerate()
            .map(|(i, io)| linear_params(g, r, &format!("{name}.layers.{i}"), io[1], io[0]))
            .collect::<Result<_>>()?;
        Ok(Mlp(layers))
    }

    fn apply(&self, g: &mut Graph, mut x: TensorId) -> Result<TensorId> {
        for (i, l) in self.0.iter().enumerate() {
            let act = (i + 1 < self.0.len()).then_some(Activation::Relu);
            x = g.linear(x, l.0, Some(l.1), act)?;
        }
        Ok(x)
    }
}

pub struct MaskDecoder {
    pub cfg: SamDecoderConfig,
    blocks: Vec<TwoWayBlock>,
    final_attn: Attention,
    final_norm: Affine,
    /// [1 + MASKS, D]: the IoU token, then the mask tokens.
    output_tokens: Tensor,
    /// [1, D]: added to every image-embedding position (no mask prompt).
    no_mask: Vec<f32>,
    /// [1, side^2, D]: the dense positional encoding as tokens.
    image_pe: TensorId,
    upscaling: [Affine; 3],
    hypernetworks: Vec<Mlp>,
    iou_head: Mlp,
}

impl MaskDecoder {
    /// The decoder under `r` (`mask_decoder.`), with the prompt encoder's constants it needs.
    pub fn declare(g: &mut Graph, prompts: &PromptEncoder, r: &mut WeightReader) -> Result<MaskDecoder> {
        let cfg = prompts.cfg.clone();
        let (d, cross) = (cfg.embed_dim, cfg.embed_dim / ATTENTION_DOWNSAMPLE);
        let mut blocks = Vec::new();
        for i in 0..cfg.depth {
            let b = format!("transformer.layers.{i}");
            blocks.push(TwoWayBlock {
                self_attn: Attention::declare(g, r, &format!("{b}.self_attn"), d, d)?,
                token_to_image: Attention::declare(g, r, &format!("{b}.cross_attn_token_to_image"), d, cross)?,
                image_to_token: Attention::declare(g, r, &format!("{b}.cross_attn_image_to_token"), d, cross)?,
                mlp: [
                    linear_params(g, r, &format!("{b}.mlp.lin1"), cfg.mlp_dim, d)?,
                    linear_params(g, r, &format!("{b}.mlp.lin2"), d, cfg.mlp_dim)?,
                ],
                norms: [
                    norm_params(g, r, &format!("{b}.norm1"), d)?,
                    norm_params(g, r, &format!("{b}.norm2"), d)?,
                    norm_params(g, r, &format!("{b}.norm3"), d)?,
                    norm_params(g, r, &format!("{b}.norm4"), d)?,
                ],
            });
        }
        let final_attn = Attention::declare(g, r, "transformer.final_attn_token_to_image", d, cross)?;
        let final_norm = norm_params(g, r, "transformer.norm_final_attn", d)?;
        let mut tokens = r.take("iou_token.weight", &[1, d])?.data;
        tokens.extend(r.take("mask_tokens.weight", &[MASKS, d])?.data);
        let output_tokens = Tensor::new([1 + MASKS, d], tokens)?;
        // The positional encoding [1, D, side, side] as tokens [1, side^2, D].
        let pe = prompts.dense_pe();
        let n = cfg.embedding_side * cfg.embedding_side;
        let mut pe_tokens = vec![0.0; n * d];
        for c in 0..d {
            for p in 0..n {
                pe_tokens[p * d + c] = pe.data[c * n + p];
            }
        }
        let image_pe = g.weight("image_pe", Tensor::new([1, n, d], pe_tokens)?)?;
        let up = |g: &mut Graph, r: &mut WeightReader, i: usize, shape: &[usize]| -> Result<Affine> {
            let w = g.weight(
                &format!("output_upscaling.{i}.weight"),
                r.take(&format!("output_upscaling.{i}.weight"), shape)?,
            )?;
            let b = g.weight(
                &format!("output_upscaling.{i}.bias"),
                r.take(&format!("output_upscaling.{i}.bias"), &[shape[1]])?,
            )?;
            Ok((w, b))
        };
        let upscaling = [
            up(g, r, 0, &[d, d / 4, 2, 2])?,
            norm_params(g, r, "output_upscaling.1", d / 4)?,
            up(g, r, 3, &[d / 4, d / 8, 2, 2])?,
        ];
        let hypernetworks = (0..MASKS)
            .map(|i| Mlp::declare(g, r, &format!("output_hypernetworks_mlps.{i}"), &[d, d, d, d / 8]))
            .collect::<Result<_>>()?;
        let h = cfg.iou_head_hidden;
        let iou_head = Mlp::declare(g, r, "iou_prediction_head", &[d, h, h, MASKS])?;
        Ok(MaskDecoder {
            cfg,
            blocks,
            final_attn,
            final_norm,
            output_tokens,
            no_mask: prompts.no_mask.clone(),
            image_pe,
            upscaling,
            hypernetworks,
            iou_head,
        })
    }

    /// Low-resolution mask logits [B, 4, 4 side, 4 side] and predicted IoUs [B, 4] for B objects' prompt tokens
    /// `sparse` [B, N, D] on F images' embeddings [F, D, side, side], where image f has `objects[f]` of the B
    /// objects, in order (SAM's decoder sees one image; the images of one batch are each object's own).
    pub fn decode(
        &self,
        g: &mut Graph,
        image_embedding: TensorId,
        sparse: TensorId,
        objects: &[usize],
    ) -> Result<(TensorId, TensorId)> {
        let (d, side) = (self.cfg.embed_dim, self.cfg.embedding_side);
        let (es, ss) = (g.shape(image_embedding).dims().to_vec(), g.shape(sparse).dims().to_vec());
        let frames = objects.len();
        if es != [frames, d, side, side] || ss.len() != 3 || ss[2] != d || ss[0] != objects.iter().sum::<usize>() {
            return Err(Error::Shape {
                op: "mask_decoder".into(),
                msg: format!(
                    "needs image embeddings [{frames}, {d}, {side}, {side}] and prompts [{}, N, {d}] (objects by image \
                     {objects:?}), got {es:?} and {ss:?}",
                    objects.iter().sum::<usize>()
                ),
            });
        }
        if objects.contains(&0) {
            return Err(Error::Shape {
                op: "mask_decoder".into(),
                msg: format!("every image needs an object, got {objects:?}"),
            });
        }
        let (b, heads, n) = (ss[0], self.cfg.heads, side * side);
        g.set_scope("segmenter.mask_decoder");
        // Tokens: the output tokens then the prompts, per object.
        let out_tokens: Vec<f32> = (0..b).flat_map(|_| self.output_tokens.data.iter().copied()).collect();
        let out_tokens = g.weight("output_tokens", Tensor::new([b, 1 + MASKS, d], out_tokens)?)?;
        let tokens = g.concat(&[out_tokens, sparse], 1)?;
        // The image side per object: its image's embedding as tokens plus the no-mask embedding.
        let image = g.reshape(image_embedding, [frames, d, n])?;
        let image = g.permute(image, &[0, 2, 1])?;
        let mut keys = Vec::with_capacity(frames);
        for (f, &count) in objects.iter().enumerate() {
            let own = if frames == 1 { image } else { g.slice(image, 0, f, f + 1)? };
            let no_mask: Vec<f32> = (0..count).flat_map(|_| self.no_mask.iter().copied()).collect();
            let no_mask = g.weight("no_mask_embed", Tensor::new([count, 1, d], no_mask)?)?;
            keys.push(g.add(own, no_mask)?);
        }
        let mut keys = if frames == 1 { keys[0] } else { g.concat(&keys, 0)? };
        let mut queries = tokens;
        let ln = |g: &mut Graph, x, p: Affine| g.layer_norm(x, Some(p.0), Some(p.1), LN_EPS);
        for (i, blk) in self.blocks.iter().enumerate() {
            g.set_scope(format!("segmenter.mask_decoder.transformer.layers.{i}"));
            // The first block's self-attention sees no positional encoding and replaces the queries.
            queries = if i == 0 {
                blk.self_attn.apply(g, queries, queries, queries, heads)?
            } else {
                let q = g.add(queries, tokens)?;
                let a = blk.self_attn.apply(g, q, q, queries, heads)?;
                g.add(queries, a)?
            };
            queries = ln(g, queries, blk.norms[0])?;
            let q = g.add(queries, tokens)?;
            // The keys change only at the block's end, so both cross-attentions share their positional sum.
            let k = g.add(keys, self.image_pe)?;
            let a = blk.token_to_image.apply(g, q, k, keys, heads)?;
            let x = g.add(queries, a)?;
            queries = ln(g, x, blk.norms[1])?;
            let m = g.linear(queries, blk.mlp[0].0, Some(blk.mlp[0].1), Some(Activation::Relu))?;
            let m = g.linear(m, blk.mlp[1].0, Some(blk.mlp[1].1), None)?;
            let x = g.add(queries, m)?;
            queries = ln(g, x, blk.norms[2])?;
            let q = g.add(queries, tokens)?;
            let a = blk.image_to_token.apply(g, k, q, queries, heads)?;
            let x = g.add(keys, a)?;
            keys = ln(g, x, blk.norms[3])?;
        }
        g.set_scope("segmenter.mask_decoder.transformer");
        let q = g.add(queries, tokens)?;
        let k = g.add(keys, self.image_pe)?;
        let a = self.final_attn.apply(g, q, k, keys, heads)?;
        let x = g.add(queries, a)?;
        let queries = ln(g, x, self.final_norm)?;
        g.set_scope("segmenter.mask_decoder");
        let iou_token = g.slice(queries, 1, 0, 1)?;
        let iou_token = g.reshape(iou_token, [b, d])?;
        // Upscaling the image side: [B, D, side, side] -> [B, D / 8, 4 side, 4 side].
        let map = g.permute(keys, &[0, 2, 1])?;
        let map = g.reshape(map, [b, d, side, side])?;
        let [(w0, b0), (nw, nb), (w3, b3)] = self.upscaling;
        let up = g.conv_transpose2d(map, w0, Some(b0), [2, 2], [0, 0])?;
        let up = g.layer_norm2d(up, Some(nw), Some(nb), LN2D_EPS)?;
        let up = g.unary(up, Activation::GeluErf)?;
        let up = g.conv_transpose2d(up, w3, Some(b3), [2, 2], [0, 0])?;
        let up = g.unary(up, Activation::GeluErf)?;
        let hyper = self
            .hypernetworks
            .iter()
            .enumerate()
            .map(|(i, mlp)| {
                let t = g.slice(queries, 1, 1 + i, 2 + i)?;
                mlp.apply(g, t)
            })
            .collect::<Result<Vec<_>>>()?;
        let hyper = g.concat(&hyper, 1)?;
        let up = g.reshape(up, [b, d / 8, 16 * n])?;
        let masks = g.matmul(hyper, up, false)?;
        let masks = g.reshape(masks, [b, MASKS, 4 * side, 4 * side])?;
        let iou = self.iou_head.apply(g, iou_token)?;
        Ok((masks, iou))
    }
}
