//! The action head's network: a transformer decoder in the paper's form (Sec. III-D). Queries are the embedded
//! noisy action chunk plus a learned positional embedding; memory tokens are
//! [F_sem of every camera (projected to the width, plus a learned per-camera embedding); one proprio token; a time
//! token of t; for the CTM student, a token of s]. Each block is pre-LN: self-attention, cross-attention to the
//! memory, MLP (erf GELU) — exactly torch.nn.TransformerDecoderLayer(batch_first, norm_first, activation="gelu"),
//! whose key names the weights use (tools/reference/action_head_ref.py is the PyTorch twin).
//!
//! The memory's cross-attention keys and values are computed once per control step ([`Dit::memory`]) and reused by
//! every network evaluation; only the one or two time tokens are projected per evaluation. For a sampler with
//! very few evaluations (one-step CTM) projecting all the memory tokens costs more than attending to them in their
//! own basis, and [`MemoryForm::cheaper`] picks that form instead.

use crate::error::{Error, Result};
use crate::graph::{Activation, Graph, Sinusoidal, TensorId};
use crate::model::layers::{
    in_proj, linear_params, norm_params, rows, rows_of, self_attention, self_attention_params, Affine,
};
use crate::model::weights::WeightReader;
use crate::tensor::Tensor;
use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DitConfig {
    /// Model width D.
    pub width: usize,
    /// Number of decoder blocks.
    pub depth: usize,
    pub heads: usize,
    /// MLP hidden width = mlp_ratio * D.
    pub mlp_ratio: usize,
    /// Actions per chunk T.
    pub chunk_len: usize,
    /// Action dimension A (Meta-World: 4).
    pub action_dim: usize,
    /// Memory layout: cameras x tokens per camera of F_sem, each of feature_dim.
    pub cameras: usize,
    pub tokens_per_camera: usize,
    pub feature_dim: usize,
    pub proprio_dim: usize,
    /// Width of the sinusoidal features of the time input.
    pub time_embed_dim: usize,
    /// The time input is c_noise * time_input_scale (EDM / CTM: c_noise = ln(sigma) / 4, so 1000 gives sony/ctm's
    /// 250 ln sigma; DDPM / DDIM: the integer timestep, scale 1).
    pub time_input_scale: f32,
    /// The CTM student also embeds the target time s.
    pub student: bool,
}

impl DitConfig {
    pub fn validate(&self) -> Result<()> {
        let bad = |field: &str, msg: String| Err(Error::Config { field: format!("action_head.{field}"), msg });
        for (field, v) in [
            ("width", self.width),
            ("depth", self.depth),
            ("heads", self.heads),
            ("mlp_ratio", self.mlp_ratio),
            ("chunk_len", self.chunk_len),
            ("action_dim", self.action_dim),
            ("cameras", self.cameras),
            ("tokens_per_camera", self.tokens_per_camera),
            ("feature_dim", self.feature_dim),
            ("proprio_dim", self.proprio_dim),
        ] {
            if v == 0 {
                return bad(field, "must be at least 1".into());
            }
        }
        if self.width % self.heads != 0 {
            return bad("heads", format!("width {} is not divisible by {} heads", self.width, self.heads));
        }
        if self.time_embed_dim < 2 || self.time_embed_dim % 2 != 0 {
            return bad("time_embed_dim", format!("must be even and at least 2, got {}", self.time_embed_dim));
        }
        Ok(())
    }

    /// Memory tokens that do not change during sampling: every camera's F_sem and the proprio token.
    pub fn static_tokens(&self) -> usize {
        self.cameras * self.tokens_per_camera + 1
    }
}

struct Block {
    norm1: Affine,
    norm2: Affine,
    norm3: Affine,
    sa: [Affine; 2], // in_proj (q | k | v), out_proj
    ca_q: Affine,
    /// The cross-attention's in_proj [3D, D] / [3D]: its k and v rows become weights in the memory's form
    /// ([`Dit::memory`]).
    ca_in: (Tensor, Tensor),
    ca_out: Affine,
    linear1: Affine,
    linear2: Affine,
}

pub struct Dit {
    pub cfg: DitConfig,
    input_emb: Affine,
    pos_emb: TensorId,
    cond_proj: Affine,
    camera_emb: TensorId,
    proprio: [Affine; 2],
    t_embedder: [Affine; 2],
    s_embedder: Option<[Affine; 2]>,
    blocks: Vec<Block>,
    ln_f: Affine,
    head: Affine,
    evals: usize,
}

/// How cross-attention reaches the memory tokens X [B, L, D].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MemoryForm {
    /// Per-block keys X W_k^T + b_k and values X W_v^T + b_v of the static tokens, projected once per control step
    /// and reused by every evaluation: 4 L D^2 flops per block, once.
    Projected,
    /// Nothing projected: scores_h = (q_h W_k,h) X^T (b_k shifts every score of a row alike, which the softmax
    /// ignores) and out_h = (p_h X) W_v,h^T + b_v (p_h sums to one), with the time tokens in X: 4 T D^2 +
    /// 4 H T D L flops per block and evaluation, for T queries and H heads.
    Absorbed,
}

impl MemoryForm {
    /// The form with fewer flops for `evaluations` network evaluations. For the paper-sized head (L = 393
    /// static tokens, D = 512, T = 16, 8 heads) the absorbed form costs 0.29x the projection per evaluation, so it
    /// wins up to three evaluations.
    pub fn cheaper(cfg: &DitConfig, evaluations: usize) -> MemoryForm {
        // Flop estimates in f64: sizes from a config must not overflow here, before the budget checks them.
        let f = |v: usize| v as f64;
        let (l, d, t, h) = (f(cfg.static_tokens()), f(cfg.width), f(cfg.chunk_len), f(cfg.heads));
        let time_tokens = if cfg.student { 2.0 } else { 1.0 };
        let projected = 4.0 * l * d * d;
        let absorbed = 4.0 * t * d * d + 4.0 * h * t * d * (l + time_tokens);
        if f(evaluations) * absorbed < projected {
            MemoryForm::Absorbed
        } else {
            MemoryForm::Projected
        }
    }
}

/// The static memory tokens [B, static_tokens, D] and what each block's cross-attention reads of them.
pub struct Memory {
    tokens: TensorId,
    blocks: Vec<BlockMemory>,
    batch: usize,
}

/// One block's cross-attention memory in its form.
#[derive(Clone, Copy)]
enum BlockMemory {
    /// The static tokens' keys and values, packed k | v [B, static_tokens, 2D], and their projection (for the
    /// time tokens).
    Projected { kv: TensorId, proj: Affine },
    /// W_k [D, D] and (W_v, b_v), for attention in the tokens' own basis (b_k drops out of the softmax).
    Absorbed { wk: TensorId, wv: Affine },
}

const LN_EPS: f32 = 1e-5;

impl Dit {
    /// Declares every weight in `g`, read (and checked) through `r` (from [`crate::model::weights::WeightFile::read`], which reports
    /// every problem at once).
    pub fn declare(g: &mut Graph, cfg: &DitConfig, r: &mut WeightReader) -> Result<Dit> {
        cfg.validate()?;
        let d = cfg.width;
        let input_emb = linear_params(g, r, "input_emb", d, cfg.action_dim)?;
        let pos_emb = g.weight("pos_emb", r.take("pos_emb", &[1, cfg.chunk_len, d])?)?;
        let cond_proj = linear_params(g, r, "cond_proj", d, cfg.feature_dim)?;
        let camera_emb = r.take("camera_emb", &[cfg.cameras, d])?;
        let camera_emb = g.weight("camera_emb", Tensor::new([cfg.cameras, 1, d], camera_emb.data)?)?;
        let proprio =
            [linear_params(g, r, "proprio_emb.0", d, cfg.proprio_dim)?, linear_params(g, r, "proprio_emb.2", d, d)?];
        let t_embedder = [
            linear_params(g, r, "t_embedder.mlp.0", d, cfg.time_embed_dim)?,
            linear_params(g, r, "t_embedder.mlp.2", d, d)?,
        ];
        let s_embedder = if cfg.student {
            Some([
                linear_params(g, r, "s_embedder.mlp.0", d, cfg.time_embed_dim)?,
                linear_params(g, r, "s_embedder.mlp.2", d, d)?,
            ])
        } else {
            None
        };
        let mut blocks = Vec::new();
        for i in 0..cfg.depth {
            let p = format!("decoder.layers.{i}");
            let ca_in = in_proj(r, &format!("{p}.multihead_attn"), d)?;
            blocks.push(Block {
                norm1: norm_params(g, r, &format!("{p}.norm1"), d)?,
                norm2: norm_params(g, r, &format!("{p}.norm2"), d)?,
                norm3: norm_params(g, r, &format!("{p}.norm3"), d)?,
                sa: self_attention_params(g, r, &format!("{p}.self_attn"), d)?,
                ca_q: rows_of(g, &format!("{p}.multihead_attn.q"), &ca_in, 0, d)?,
                ca_in,
                ca_out: linear_params(g, r, &format!("{p}.multihead_attn.out_proj"), d, d)?,
                linear1: linear_params(g, r, &format!("{p}.linear1"), cfg.mlp_ratio * d, d)?,
                linear2: linear_params(g, r, &format!("{p}.linear2"), d, cfg.mlp_ratio * d)?,
            });
        }
        let ln_f = norm_params(g, r, "ln_f", d)?;
        let head = linear_params(g, r, "head", cfg.action_dim, d)?;
        Ok(Dit {
            cfg: cfg.clone(),
            input_emb,
            pos_emb,
            cond_proj,
            camera_emb,
            proprio,
            t_embedder,
            s_embedder,
            blocks,
            ln_f,
            head,
            evals: 0,
        })
    }

    /// The static memory tokens and, in the projected form, their per-block keys and values. f_sem [B, cameras *
    /// tokens, feature_dim] (camera-major), proprio [B, proprio_dim].
    pub fn memory(&self, g: &mut Graph, f_sem: TensorId, proprio: TensorId, form: MemoryForm) -> Result<Memory> {
        let c = &self.cfg;
        let fs = g.shape(f_sem).dims().to_vec();
        let ps = g.shape(proprio).dims().to_vec();
        let n = c.cameras * c.tokens_per_camera;
        if fs.len() != 3 || fs[1] != n || fs[2] != c.feature_dim || ps != [fs[0], c.proprio_dim] {
            return Err(Error::Shape {
                op: "action_head.memory".into(),
                msg: format!(
                    "config expects f_sem [B, {n}, {}] ({} cameras x {} tokens) and proprio [B, {}], got {fs:?} and {ps:?}",
                    c.feature_dim, c.cameras, c.tokens_per_camera, c.proprio_dim
                ),
            });
        }
        let (b, d) = (fs[0], c.width);
        g.set_scope("action_head.memory");
        let cond = g.linear(f_sem, self.cond_proj.0, Some(self.cond_proj.1), None)?;
        let cond = g.reshape(cond, [b, c.cameras, c.tokens_per_camera, d])?;
        let cond = g.add(cond, self.camera_emb)?;
        let cond = g.reshape(cond, [b, n, d])?;
        let p = g.linear(proprio, self.proprio[0].0, Some(self.proprio[0].1), Some(Activation::Mish))?;
        let p = g.linear(p, self.proprio[1].0, Some(self.proprio[1].1), None)?;
        let p = g.reshape(p, [b, 1, d])?;
        let tokens = g.concat(&[cond, p], 1)?;
        let mut blocks = Vec::new();
        for (i, blk) in self.blocks.iter().enumerate() {
            g.set_scope(format!("action_head.memory.layers.{i}"));
            let name = |which: &str| format!("decoder.layers.{i}.multihead_attn.{which}");
            blocks.push(match form {
                MemoryForm::Projected => {
                    // Keys and values in one product, read in place by the attention.
                    let proj = rows_of(g, &name("kv"), &blk.ca_in, d, 3 * d)?;
                    BlockMemory::Projected { kv: g.linear(tokens, proj.0, Some(proj.1), None)?, proj }
                }
                // b_k shifts every score of a row alike: the softmax drops it, so it is not declared.
                MemoryForm::Absorbed => BlockMemory::Absorbed {
                    wk: rows(g, &name("k.weight"), &blk.ca_in.0, d, 2 * d)?,
                    wv: rows_of(g, &name("v"), &blk.ca_in, 2 * d, 3 * d)?,
                },
            });
        }
        Ok(Memory { tokens, blocks, batch: b })
    }

    fn time_token(&self, g: &mut Graph, mlp: &[Affine; 2], value: f32, batch: usize, tag: &str) -> Result<TensorId> {
        let t = g.weight(&format!("time.{tag}"), Tensor::new([batch], vec![value; batch])?)?;
        let feats = Sinusoidal {
            dim: self.cfg.time_embed_dim,
            max_period: 10000.0,
            cos_first: true,
            denominator_shift: 0,
            scale: self.cfg.time_input_scale,
        };
        let e = g.sinusoidal(t, feats)?;
        let e = g.linear(e, mlp[0].0, Some(mlp[0].1), Some(Activation::Silu))?;
        let e = g.linear(e, mlp[1].0, Some(mlp[1].1), None)?;
        g.reshape(e, [batch, 1, self.cfg.width])
    }

    /// One evaluation of the raw network F(x, t[, s]): x [B, chunk_len, action_dim] -> same shape.
    pub fn eval(&mut self, g: &mut Graph, mem: &Memory, x: TensorId, t: f32, s: Option<f32>) -> Result<TensorId> {
        let c = self.cfg.clone();
        let (b, d) = (mem.batch, c.width);
        if g.shape(x).dims() != [b, c.chunk_len, c.action_dim] {
            return Err(Error::Shape {
                op: "action_head.eval".into(),
                msg: format!("x must be [{b}, {}, {}], got {}", c.chunk_len, c.action_dim, g.shape(x)),
            });
        }
        if s.is_some() != self.s_embedder.is_some() {
            return Err(Error::Config {
                field: "action_head.student".into(),
                msg: "the CTM sampler needs a student network (with s_embedder) and the others a teacher".into(),
            });
        }
        let e = self.evals;
        self.evals += 1;
        g.set_scope(format!("action_head.eval{e}"));
        let mut time = vec![self.time_token(g, &self.t_embedder, t, b, &format!("eval{e}.t"))?];
        if let (Some(s), Some(mlp)) = (s, &self.s_embedder) {
            time.push(self.time_token(g, mlp, s, b, &format!("eval{e}.s"))?);
        }
        let time = if time.len() == 1 { time[0] } else { g.concat(&time, 1)? };
        // The absorbed form attends to all the memory tokens at once, [static; time], and every block reads them
        // both as they are and transposed (gemm runs this faster than the transposed view of X per block): built
        // once, by the first block.
        let mut absorbed = None;
        let scale = 1.0 / ((d / c.heads) as f32).sqrt();
        let h = g.linear(x, self.input_emb.0, Some(self.input_emb.1), None)?;
        let mut h = g.add(h, self.pos_emb)?;
        for (i, blk) in self.blocks.iter().enumerate() {
            g.set_scope(format!("action_head.eval{e}.layers.{i}"));
            let lin = |g: &mut Graph, x, p: Affine, act| g.linear(x, p.0, Some(p.1), act);
            let a = g.layer_norm(h, Some(blk.norm1.0), Some(blk.norm1.1), LN_EPS)?;
            let sa = self_attention(g, a, &blk.sa, c.heads)?;
            h = g.add(h, sa)?;
            let a = g.layer_norm(h, Some(blk.norm2.0), Some(blk.norm2.1), LN_EPS)?;
            let q = lin(g, a, blk.ca_q, None)?;
            let ca = match mem.blocks[i] {
                BlockMemory::Projected { kv, proj } => {
                    // Memory = [static tokens; time tokens]: two key segments, so the static ones are never copied.
                    let kv_time = lin(g, time, proj, None)?;
                    g.attention_split_kv(q, kv, kv_time, c.heads, scale)?
                }
                BlockMemory::Absorbed { wk, wv } => {
                    let x = match absorbed {
                        Some(x) => x,
                        None => {
                            let x = g.concat(&[mem.tokens, time], 1)?;
                            *absorbed.insert((x, g.permute(x, &[0, 2, 1])?))
                        }
                    };
                    absorbed_attention(g, q, x, wk, wv, c.heads, scale)?
                }
            };
            let ca = lin(g, ca, blk.ca_out, None)?;
            h = g.add(h, ca)?;
            let a = g.layer_norm(h, Some(blk.norm3.0), Some(blk.norm3.1), LN_EPS)?;
            let f = lin(g, a, blk.linear1, Some(Activation::GeluErf))?;
            let f = lin(g, f, blk.linear2, None)?;
            h = g.add(h, f)?;
        }
        g.set_scope(format!("action_head.eval{e}"));
        let h = g.layer_norm(h, Some(self.ln_f.0), Some(self.ln_f.1), LN_EPS)?;
        g.linear(h, self.head.0, Some(self.head.1), None)
    }
}

/// Multi-head attention of q [B, T, D] over the keys x W_k^T + b_k and values x W_v^T + b_v of x [B, L, D], without
/// projecting x (see [`MemoryForm::Absorbed`]); `xt` is x transposed, [B, D, L]; `wk`, `wv.0` are [D, D] in
/// PyTorch's [out, in] layout, so head h owns their rows [h dh, (h + 1) dh).
fn absorbed_attention(
    g: &mut Graph,
    q: TensorId,
    (x, xt): (TensorId, TensorId),
    wk: TensorId,
    wv: Affine,
    heads: usize,
    scale: f32,
) -> Result<TensorId> {
    let (b, t, d) = match *g.shape(q).dims() {
        [b, t, d] => (b, t, d),
        _ => unreachable!("queries are [B, T, D]"),
    };
    let dh = d / heads;
    // q_h W_k,h for every head: [H, B T, dh] x [H, dh, D] -> [H, B T, D] -> [B, H T, D].
    let qh = g.reshape(q, [b, t, heads, dh])?;
    let qh = g.permute(qh, &[2, 0, 1, 3])?;
    let qh = g.reshape(qh, [heads, b * t, dh])?;
    // The attention scale goes into the weight (a constant, folded at load) rather than over the scores.
    let wk = g.reshape(wk, [heads, dh, d])?;
    let wk = g.scale(wk, scale)?;
    let qk = g.matmul(qh, wk, false)?;
    let qk = g.reshape(qk, [heads, b, t, d])?;
    let qk = g.permute(qk, &[1, 0, 2, 3])?;
    let qk = g.reshape(qk, [b, heads * t, d])?;
    // Scores over every token, softmax, and the weighted sum of the tokens themselves: [B, H T, D].
    let scores = g.matmul(qk, xt, false)?;
    let p = g.softmax(scores)?;
    let u = g.matmul(p, x, false)?;
    // (p_h X) W_v,h^T: [H, B T, D] x [H, D, dh] -> [H, B T, dh] -> [B, T, H dh], then b_v. (The weight's
    // transpose is a constant, folded at load.)
    let u = g.reshape(u, [b, heads, t, d])?;
    let u = g.permute(u, &[1, 0, 2, 3])?;
    let u = g.reshape(u, [heads, b * t, d])?;
    let wv_h = g.reshape(wv.0, [heads, dh, d])?;
    let wv_t = g.permute(wv_h, &[0, 2, 1])?;
    let o = g.matmul(u, wv_t, false)?;
    let o = g.reshape(o, [heads, b, t, dh])?;
    let o = g.permute(o, &[1, 2, 0, 3])?;
    let o = g.reshape(o, [b, t, d])?;
    g.add(o, wv.1)
}
