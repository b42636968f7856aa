//! A policy directory's `config.json`: every architecture field, the cameras, the horizons, the sampler and the
//! normalisation statistics. [`PolicyConfig::problems`] checks all of it, and how the parts fit together, before
//! anything is built, so a user fixes a config in one go.

use crate::budget::Budget;
use crate::diffusion::Sampler;
use crate::model::dit::DitConfig;
use crate::model::perception::PerceptionConfig;
use serde::{Deserialize, Serialize};

/// The `format` a config must declare; bumped when the directory layout changes incompatibly.
pub const FORMAT: &str = "imitdiff-policy/1";

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicyConfig {
    pub format: String,
    /// False for randomly initialised weights (the demo policy until it is trained): outputs are then meaningless.
    #[serde(default)]
    pub trained: bool,
    #[serde(default)]
    pub description: String,
    /// Camera names, in the order the network was trained on (the order of F_sem in the memory).
    pub cameras: Vec<String>,
    /// Length of one proprio state vector.
    pub state_dim: usize,
    /// Observations the network sees per control step (To): the current one and To - 1 earlier ones, stacked.
    #[serde(default = "one")]
    pub obs_horizon: usize,
    /// Actions meant to be executed from each chunk (Ta): chunk rows To - 1 .. To - 1 + Ta, as Diffusion Policy.
    pub action_horizon: usize,
    #[serde(default)]
    pub mask_style: MaskStyle,
    /// Where the end effector is in the state and how actions move it; only the demo's path drawing uses it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub end_effector: Option<EndEffector>,
    pub perception: PerceptionConfig,
    /// The network the sampler runs (weights under `action_head.`); the optional EDM teacher under `teacher.` has
    /// the same config with `student = false`.
    pub action_head: DitConfig,
    pub sampler: Sampler,
    pub normalization: Normalization,
    /// How the GPU backend stores weights and activations: `f32` (the default) or `f16` (half the bytes, f32
    /// arithmetic) on adapters with SHADER_F16; `IMITDIFF_GPU_PRECISION` overrides it. The CPU backend ignores it.
    #[serde(default, skip_serializing_if = "is_f32")]
    pub gpu_precision: crate::backend::gpu::Precision,
    /// How the CPU backend multiplies in its linears' and convolutions' GEMMs: `f32` (the default) or `bf16`
    /// (operands rounded to bf16, f32 sums) on CPUs with AVX512-BF16; `IMITDIFF_CPU_PRECISION` overrides it. The
    /// GPU backend ignores it.
    #[serde(default, skip_serializing_if = "is_cpu_f32")]
    pub cpu_precision: crate::backend::cpu::Precision,
}

fn is_f32(p: &crate::backend::gpu::Precision) -> bool {
    *p == crate::backend::gpu::Precision::F32
}

fn is_cpu_f32(p: &crate::backend::cpu::Precision) -> bool {
    *p == crate::backend::cpu::Precision::F32
}

fn one() -> usize {
    1
}

/// How per-object binary masks become the 3-channel "RGB semantic mask" image the ViT encodes (Sec. III-B).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MaskStyle {
    /// The frame with every pixel outside the task objects' masks set to black: the masks keep the objects'
    /// appearance, in the same modality as the frame (the default).
    #[default]
    MaskedFrame,
    /// Black background, object k painted in `PALETTE[k % 8]` (a later object covers an earlier one): identity
    /// and shape without appearance.
    ColorCoded,
    /// Always black: the same architecture trained and run without masks (the paper's ablation). Masks given to
    /// such a policy are ignored.
    None,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EndEffector {
    /// Indices of the end-effector position in the state vector.
    pub state_position: Vec<usize>,
    /// Indices of the position delta in an action.
    pub action_delta: Vec<usize>,
    /// Position change per unit of action (Meta-World: 0.01).
    pub delta_scale: f32,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Normalization {
    pub state: Limits,
    pub action: Limits,
}

/// Per-feature dataset limits; features are mapped to [-1, 1] as Diffusion Policy's LinearNormalizer ("limits")
/// does: scale = 2 / (max - min), offset = -1 - scale * min, and a feature whose range is below 1e-4 is only
/// shifted (scale 1, offset -min).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Limits {
    pub min: Vec<f32>,
    pub max: Vec<f32>,
}

impl Limits {
    fn scale_offset(&self, i: usize) -> (f32, f32) {
        let (lo, hi) = (self.min[i], self.max[i]);
        if hi - lo < 1e-4 {
            (1.0, -lo)
        } else {
            let scale = 2.0 / (hi - lo);
            (scale, -1.0 - scale * lo)
        }
    }

    pub fn normalize(&self, x: &[f32]) -> Vec<f32> {
        x.iter().enumerate().map(|(i, &v)| v * self.scale_offset(i).0 + self.scale_offset(i).1).collect()
    }

    /// The inverse of `normalize`, feature `i % len` for element `i` (so a whole chunk unnormalises at once).
    pub fn unnormalize(&self, x: &[f32]) -> Vec<f32> {
        let n = self.min.len();
        x.iter()
            .enumerate()
            .map(|(i, &v)| {
                let (scale, offset) = self.scale_offset(i % n);
                (v - offset) / scale
            })
            .collect()
    }

    fn problems(&self, field: &str, len: usize, out: &mut Vec<String>) {
        if self.min.len() != len || self.max.len() != len {
            out.push(format!(
                "normalization.{field}: min and max need {len} values each, got {} and {}",
                self.min.len(),
                self.max.len()
            ));
            return;
        }
        for (i, (&lo, &hi)) in self.min.iter().zip(&self.max).enumerate() {
            // The range itself must be finite too: min -3e38 and max 3e38 are each finite, their difference not.
            if !lo.is_finite() || !hi.is_finite() || lo > hi || !(hi - lo).is_finite() {
                out.push(format!(
                    "normalization.{field}: feature {i} has min {lo} and max {hi}; need finite min <= max with a finite range"
                ));
            }
        }
    }
}

impl PolicyConfig {
    /// Parses a config; an error names the field's path (`perception.vit.width`) and, for an unknown field, the
    /// nearest valid name.
    pub fn from_json(text: &str) -> Result<PolicyConfig, String> {
        let de = &mut serde_json::Deserializer::from_str(text);
        serde_path_to_error::deserialize(de).map_err(|e| {
            let path = e.path().to_string();
            let inner = e.into_inner();
            let msg = match suggest(&inner.to_string()) {
                Some(hint) => format!("{inner} ({hint})"),
                None => inner.to_string(),
            };
            if path == "." {
                msg
            } else {
                format!("{path}: {msg}")
            }
        })
    }

    /// The chunk rows meant to be executed: Diffusion Policy's To - 1 .. To - 1 + Ta.
    pub fn execute_rows(&self) -> std::ops::Range<usize> {
        let start = self.obs_horizon.saturating_sub(1);
        start..start + self.action_horizon
    }

    /// Memory groups the action head sees: every camera of every stacked observation.
    pub fn memory_views(&self) -> usize {
        self.obs_horizon * self.cameras.len()
    }

    /// Every field past the budget, each naming the field and the limit; checked before `problems`' derived sizes
    /// and before anything is built.
    pub fn budget_problems(&self, b: &Budget) -> Vec<String> {
        let mut out = Vec::new();
        let (p, h) = (&self.perception, &self.action_head);
        let mut layers = vec![
            ("perception.vit.layers", p.vit.layers),
            ("perception.injection_blocks", p.injection_blocks),
            ("perception.convnext.depths (stages)", p.convnext.depths.len()),
            ("action_head.depth", h.depth),
            ("obs_horizon", self.obs_horizon),
        ];
        layers.extend(p.convnext.depths.iter().map(|&d| ("perception.convnext.depths", d)));
        for (field, n) in layers {
            if n > b.max_layers {
                out.push(format!("{field}: {n} is more than max_layers {} (Budget)", b.max_layers));
            }
        }
        let steps = match self.sampler {
            Sampler::Edm { steps, .. } | Sampler::Ctm { steps, .. } => vec![("steps", steps)],
            Sampler::Ddpm { steps, train_steps, .. } | Sampler::Ddim { steps, train_steps, .. } => {
                vec![("steps", steps), ("train_steps", train_steps)]
            }
        };
        for (field, n) in steps {
            if n > b.max_sampler_steps {
                out.push(format!(
                    "sampler.{field}: {n} is more than max_sampler_steps {} (Budget)",
                    b.max_sampler_steps
                ));
            }
        }
        for (field, side) in
            [("perception.vit.image_size", p.vit.image_size), ("perception.hr_image_size", p.hr_image_size)]
        {
            let pixels = (side as u64).checked_mul(side as u64);
            if pixels.is_none_or(|px| px > b.max_frame_pixels) {
                out.push(format!(
                    "{field}: {side} x {side} is more than max_frame_pixels {} (Budget)",
                    b.max_frame_pixels
                ));
            }
        }
        for (field, n) in [
            ("state_dim", self.state_dim),
            ("action_horizon", self.action_horizon),
            ("action_head.chunk_len", h.chunk_len),
            ("action_head.action_dim", h.action_dim),
        ] {
            if n as u64 > b.max_tensor_elements {
                out.push(format!("{field}: {n} is more than max_tensor_elements {} (Budget)", b.max_tensor_elements));
            }
        }
        out
    }

    /// Every problem of the config, each naming its field; empty when the config is usable.
    pub fn problems(&self) -> Vec<String> {
        let mut out = Vec::new();
        if self.format != FORMAT {
            out.push(format!("format: `{}` is not `{FORMAT}`, the only layout this runtime reads", self.format));
        }
        if self.cameras.is_empty() {
            out.push("cameras: list at least one camera".into());
        }
        let mut seen = std::collections::HashSet::new();
        for (i, name) in self.cameras.iter().enumerate() {
            if name.trim().is_empty() {
                out.push(format!("cameras[{i}]: empty name"));
            } else if !seen.insert(name) {
                out.push(format!("cameras[{i}]: `{name}` is listed twice"));
            }
        }
        for (field, v) in
            [("state_dim", self.state_dim), ("obs_horizon", self.obs_horizon), ("action_horizon", self.action_horizon)]
        {
            if v == 0 {
                out.push(format!("{field}: must be at least 1"));
            }
        }
        // Each part's own check reports its first problem; the checks of how they fit follow, once the parts are
        // sound (a part's derived sizes, such as the ViT's grid, are meaningless before).
        let horizons_sound = self.state_dim > 0 && self.obs_horizon > 0 && self.action_horizon > 0;
        let parts = [self.perception.validate(), self.action_head.validate(), self.sampler.validate()];
        let perception_sound = parts[0].is_ok();
        out.extend(parts.into_iter().filter_map(|c| c.err().map(|e| e.to_string())));
        if !horizons_sound {
            return out;
        }
        let (p, h) = (&self.perception, &self.action_head);
        // Sizes from user data are multiplied checked: a product past usize is a problem, not a wrapped number.
        let (Some(views), Some(proprio), Some(rows_end)) = (
            self.obs_horizon.checked_mul(self.cameras.len()),
            self.obs_horizon.checked_mul(self.state_dim),
            self.obs_horizon.checked_add(self.action_horizon),
        ) else {
            out.push("obs_horizon, action_horizon: so large that the policy's sizes overflow".into());
            return out;
        };
        let mut fit = vec![
            ("cameras", h.cameras, views, "obs_horizon x the number of cameras"),
            ("feature_dim", h.feature_dim, p.vit.width, "the ViT's width"),
            ("proprio_dim", h.proprio_dim, proprio, "obs_horizon x state_dim"),
        ];
        // The ViT's grid means something only once its sizes are sound (a patch size of 0 divides by zero).
        if perception_sound {
            let grid = p.vit.grid();
            fit.push(("tokens_per_camera", h.tokens_per_camera, grid * grid, "the ViT's grid^2"));
        }
        for (field, got, want, what) in fit {
            if got != want {
                out.push(format!(
                    "action_head.{field}: is {got}, but the perception output needs {want} ({what}) — make them match"
                ));
            }
        }
        if rows_end - 1 > h.chunk_len {
            out.push(format!(
                "action_horizon: rows obs_horizon - 1 .. obs_horizon - 1 + action_horizon = {}..{} do not fit a chunk of {}",
                self.obs_horizon - 1,
                rows_end - 1,
                h.chunk_len
            ));
        }
        if h.student != self.sampler.needs_student() {
            out.push(format!(
                "action_head.student: is {}, but sampler `{}` needs {}",
                h.student,
                self.sampler.name(),
                if self.sampler.needs_student() { "a CTM student (true)" } else { "a teacher network (false)" }
            ));
        }
        self.normalization.state.problems("state", self.state_dim, &mut out);
        self.normalization.action.problems("action", h.action_dim, &mut out);
        if let Some(ee) = &self.end_effector {
            if ee.state_position.len() != ee.action_delta.len() || ee.state_position.is_empty() {
                out.push("end_effector: state_position and action_delta need the same, non-zero, length".into());
            }
            if ee.state_position.iter().any(|&i| i >= self.state_dim) {
                out.push(format!("end_effector.state_position: indices must be below state_dim {}", self.state_dim));
            }
            if ee.action_delta.iter().any(|&i| i >= h.action_dim) {
                out.push(format!("end_effector.action_delta: indices must be below action_dim {}", h.action_dim));
            }
            if !ee.delta_scale.is_finite() {
                out.push("end_effector.delta_scale: must be finite".into());
            }
        }
        out
    }
}

/// For serde's "unknown field `x`, expected one of `a`, `b`" (or "expected `a` or `b`"): "did you mean `a`?" with
/// the expected name nearest to `x` by edit distance, when it is near enough to be a typo.
fn suggest(msg: &str) -> Option<String> {
    let rest = msg.strip_prefix("unknown field `")?;
    let (unknown, expected) = rest.split_once('`')?;
    let names: Vec<&str> = expected.split('`').skip(1).step_by(2).collect();
    let (best, distance) = names.iter().map(|n| (*n, edit_distance(unknown, n))).min_by_key(|&(_, d)| d)?;
    (distance <= unknown.len().max(best.len()) / 3 + 1).then(|| format!("did you mean `{best}`?"))
}

/// Levenshtein distance (insertions, deletions and substitutions cost 1).
fn edit_distance(a: &str, b: &str) -> usize {
    let b: Vec<char> = b.chars().collect();
    let mut row: Vec<usize> = (0..=b.len()).collect();
    for (i, ca) in a.chars().enumerate() {
        let mut prev = row[0];
        row[0] = i + 1;
        for (j, &cb) in b.iter().enumerate() {
            let here = row[j + 1];
            row[j + 1] = (prev + usize::from(ca != cb)).min(row[j] + 1).min(here + 1);
            prev = here;
        }
    }
    row[b.len()]
}
