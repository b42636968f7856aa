//! The action head of one control step as one graph: memory keys and values once, then the whole sampler loop.
//!
//! Graph inputs, in order: `f_sem` [B, cameras * tokens, feature_dim], `proprio` [B, proprio_dim] and `noise`
//! [K, B, chunk_len, action_dim] (K = `sampler.noise_slices()`); output: the action chunk [B, chunk_len,
//! action_dim], in the normalised action space the network was trained in.

use crate::diffusion::Sampler;
use crate::error::{Error, Result};
use crate::graph::Graph;
use crate::model::dit::{Dit, DitConfig, MemoryForm};
use crate::model::weights::WeightFile;
use crate::tensor::{Rng, Tensor};

pub struct ActionHead;

impl ActionHead {
    /// Builds the graph, checking the config, the sampler and every weight (under `prefix`) before anything runs.
    /// The memory takes the form with fewer operations for the sampler's evaluations ([`MemoryForm::cheaper`]).
    pub fn build(
        cfg: &DitConfig,
        sampler: &Sampler,
        batch: usize,
        weights: &WeightFile,
        prefix: &str,
    ) -> Result<Graph> {
        Self::build_with_memory(cfg, sampler, batch, weights, prefix, MemoryForm::cheaper(cfg, sampler.nfe()))
    }

    /// `build` with the memory in the given form (both give the same actions; tests check each).
    pub fn build_with_memory(
        cfg: &DitConfig,
        sampler: &Sampler,
        batch: usize,
        weights: &WeightFile,
        prefix: &str,
        form: MemoryForm,
    ) -> Result<Graph> {
        cfg.validate()?;
        sampler.validate()?;
        if sampler.needs_student() != cfg.student {
            return Err(Error::Config {
                field: "action_head.student".into(),
                msg: format!(
                    "sampler {} needs {} network, but the config says student = {}",
                    sampler.name(),
                    if sampler.needs_student() {
                        "a CTM student (student = true)"
                    } else {
                        "a teacher (student = false)"
                    },
                    cfg.student
                ),
            });
        }
        if batch == 0 {
            return Err(Error::Config { field: "batch".into(), msg: "must be at least 1".into() });
        }
        let mut g = Graph::new();
        let f_sem = g.input("f_sem", [batch, cfg.cameras * cfg.tokens_per_camera, cfg.feature_dim])?;
        let proprio = g.input("proprio", [batch, cfg.proprio_dim])?;
        let noise = g.input("noise", [sampler.noise_slices(), batch, cfg.chunk_len, cfg.action_dim])?;
        let mut dit = weights.read(prefix, |r| Dit::declare(&mut g, cfg, r))?;
        let mem = dit.memory(&mut g, f_sem, proprio, form)?;
        let actions = sampler.build(&mut g, noise, &mut |g, x, t, s| dit.eval(g, &mem, x, t, s))?;
        g.output(actions);
        Ok(g)
    }

    /// The `noise` input drawn from a seeded generator: the same seed gives the same actions on every backend.
    pub fn noise(cfg: &DitConfig, sampler: &Sampler, batch: usize, rng: &mut Rng) -> Tensor {
        Tensor::randn([sampler.noise_slices(), batch, cfg.chunk_len, cfg.action_dim], 1.0, rng)
    }

    /// One evaluation of the raw network F(x, t[, s]) with the memory in the given form, for parity tests: inputs
    /// `f_sem`, `proprio`, `x`.
    #[allow(clippy::too_many_arguments)]
    pub fn build_single_eval(
        cfg: &DitConfig,
        batch: usize,
        weights: &WeightFile,
        prefix: &str,
        t: f32,
        s: Option<f32>,
        form: MemoryForm,
    ) -> Result<Graph> {
        let mut g = Graph::new();
        let f_sem = g.input("f_sem", [batch, cfg.cameras * cfg.tokens_per_camera, cfg.feature_dim])?;
        let proprio = g.input("proprio", [batch, cfg.proprio_dim])?;
        let x = g.input("x", [batch, cfg.chunk_len, cfg.action_dim])?;
        let mut dit = weights.read(prefix, |r| Dit::declare(&mut g, cfg, r))?;
        let mem = dit.memory(&mut g, f_sem, proprio, form)?;
        let out = dit.eval(&mut g, &mem, x, t, s)?;
        g.output(out);
        Ok(g)
    }
}
