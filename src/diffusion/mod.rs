//! Samplers, unrolled into the graph: a sampler's schedule is fixed when the policy loads, so every step's
//! coefficients are constants and the whole loop — every network evaluation and every update — is recorded once and
//! submitted once per control step. Noise is a graph input `[K, B, T, A]`: slice 0 starts the chain, later slices
//! are the per-step noise that stochastic samplers add (so callers inject it for parity, or draw it from a seeded
//! RNG for reproducible actions on every backend).
//!
//! Conventions (../shared/SPEC.md):
//! - EDM (NVlabs/edm, k-diffusion): D = c_skip x + c_out F(c_in x, c_noise), c_noise = ln(sigma) / 4, Karras
//!   sigmas, x_0 = z sigma_max; Heun with the final step to sigma = 0 done as Euler (2N - 1 evaluations), or Euler.
//!   Optional churn as EDM's stochastic sampler, with its noise taken from the noise input.
//! - CTM (sony/ctm, EDM inner scalings): G(x, t, s) = (s/t) x + (1 - s/t) g(x, t, s), g = c_skip(t) x + c_out(t)
//!   F(c_in(t) x, c_noise(t), c_noise(s)). gamma multistep over karras(steps + 1) levels: s_i = sqrt(1 - gamma^2)
//!   (sigma_{i+1} - sigma_min) + sigma_min, x = G(x, sigma_i, s_i), then + sqrt(sigma_{i+1}^2 - s_i^2) eps except on
//!   the last step. One step is G(x_T, sigma_max, sigma_min). The last jump ends at sigma_min, not 0: its residual
//!   noise (0.002 against a data std of 0.5) is left in, as sony/ctm's sampler does, so one step costs one
//!   evaluation.
//! - DDPM / DDIM as diffusers with squaredcos_cap_v2, epsilon prediction, x_0 clipped to [-1, 1], "leading"
//!   timesteps, DDIM with eta 0 and set_alpha_to_one; x_T = z unscaled; the network sees the integer timestep.

pub mod schedules;

use crate::error::{Error, Result};
use crate::graph::{Graph, TensorId};
use serde::{Deserialize, Serialize};

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EdmSolver {
    Heun,
    Euler,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Sampler {
    Edm {
        steps: usize,
        sigma_min: f64,
        sigma_max: f64,
        rho: f64,
        sigma_data: f64,
        solver: EdmSolver,
        // Churn settings may be left out of a config: the defaults are the deterministic sampler (k-diffusion's).
        #[serde(default)]
        s_churn: f64,
        #[serde(default)]
        s_tmin: f64,
        /// Infinite by default; JSON has no infinity, so it is left out of a config when infinite.
        #[serde(default = "infinity", skip_serializing_if = "is_infinite")]
        s_tmax: f64,
        #[serde(default = "one")]
        s_noise: f64,
    },
    Ctm {
        steps: usize,
        gamma: f64,
        sigma_min: f64,
        sigma_max: f64,
        rho: f64,
        sigma_data: f64,
        clip_denoised: bool,
    },
    Ddpm {
        train_steps: usize,
        steps: usize,
        clip_sample: bool,
    },
    Ddim {
        train_steps: usize,
        steps: usize,
        clip_sample: bool,
    },
}

fn infinity() -> f64 {
    f64::INFINITY
}
fn is_infinite(v: &f64) -> bool {
    v.is_infinite()
}
fn one() -> f64 {
    1.0
}

impl Sampler {
    /// The EDM teacher's default: Heun, 18 steps (35 evaluations), deterministic.
    pub fn edm_heun(steps: usize) -> Sampler {
        Sampler::Edm {
            steps,
            sigma_min: 0.002,
            sigma_max: 80.0,
            rho: 7.0,
            sigma_data: 0.5,
            solver: EdmSolver::Heun,
            s_churn: 0.0,
            s_tmin: 0.0,
            s_tmax: f64::INFINITY,
            s_noise: 1.0,
        }
    }
    /// The CTM student: `steps` = 1 is one-step generation.
    pub fn ctm(steps: usize, gamma: f64) -> Sampler {
        Sampler::Ctm {
            steps,
            gamma,
            sigma_min: 0.002,
            sigma_max: 80.0,
            rho: 7.0,
            sigma_data: 0.5,
            clip_denoised: false,
        }
    }
    pub fn ddpm(steps: usize) -> Sampler {
        Sampler::Ddpm { train_steps: 100, steps, clip_sample: true }
    }
    pub fn ddim(steps: usize) -> Sampler {
        Sampler::Ddim { train_steps: 100, steps, clip_sample: true }
    }

    pub fn name(&self) -> &'static str {
        match self {
            Sampler::Edm { solver: EdmSolver::Heun, .. } => "edm_heun",
            Sampler::Edm { solver: EdmSolver::Euler, .. } => "edm_euler",
            Sampler::Ctm { .. } => "ctm",
            Sampler::Ddpm { .. } => "ddpm",
            Sampler::Ddim { .. } => "ddim",
        }
    }

    /// Whether the network takes a second time (CTM's target time s).
    pub fn needs_student(&self) -> bool {
        matches!(self, Sampler::Ctm { .. })
    }

    pub fn validate(&self) -> Result<()> {
        let bad = |field: &str, msg: String| Err(Error::Config { field: format!("sampler.{field}"), msg });
        let sigmas = |min: f64, max: f64, rho: f64, data: f64| {
            if !(min > 0.0 && min < max && max.is_finite()) {
                return bad("sigma_min", format!("need 0 < sigma_min < sigma_max < inf, got {min} and {max}"));
            }
            if !(rho > 0.0) || !(data > 0.0) {
                return bad("rho", format!("rho ({rho}) and sigma_data ({data}) must be positive"));
            }
            Ok(())
        };
        match *self {
            Sampler::Edm { steps, sigma_min, sigma_max, rho, sigma_data, s_churn, s_noise, s_tmin, s_tmax, .. } => {
                if steps == 0 {
                    return bad("steps", "must be at least 1".into());
                }
                sigmas(sigma_min, sigma_max, rho, sigma_data)?;
                if !(s_churn >= 0.0) || !(s_noise >= 0.0) || !(s_tmin <= s_tmax) {
                    return bad("s_churn", format!("need s_churn >= 0, s_noise >= 0, s_tmin <= s_tmax; got {s_churn}, {s_noise}, {s_tmin}, {s_tmax}"));
                }
            }
            Sampler::Ctm { steps, gamma, sigma_min, sigma_max, rho, sigma_data, .. } => {
                if steps == 0 {
                    return bad("steps", "must be at least 1".into());
                }
                sigmas(sigma_min, sigma_max, rho, sigma_data)?;
                if !(0.0..=1.0).contains(&gamma) {
                    return bad("gamma", format!("must lie in [0, 1], got {gamma}"));
                }
            }
            Sampler::Ddpm { train_steps, steps, .. } | Sampler::Ddim { train_steps, steps, .. } => {
                if steps == 0 || train_steps == 0 {
                    return bad("steps", "steps and train_steps must be at least 1".into());
                }
                if steps > train_steps {
                    return bad("steps", format!("{steps} inference steps exceed the {train_steps} training steps"));
                }
            }
        }
        Ok(())
    }

    /// Network evaluations per action chunk.
    pub fn nfe(&self) -> usize {
        match *self {
            Sampler::Edm { steps, solver: EdmSolver::Heun, .. } => 2 * steps - 1,
            Sampler::Edm { steps, .. } | Sampler::Ctm { steps, .. } => steps,
            Sampler::Ddpm { steps, .. } | Sampler::Ddim { steps, .. } => steps,
        }
    }

    /// K, the number of [B, T, A] noise slices the sampler reads: the start, then one per stochastic step.
    pub fn noise_slices(&self) -> usize {
        1 + match *self {
            Sampler::Edm { steps, s_churn, .. } if s_churn > 0.0 => steps,
            Sampler::Edm { .. } => 0,
            Sampler::Ctm { steps, gamma, .. } if gamma > 0.0 => steps - 1,
            Sampler::Ctm { .. } => 0,
            Sampler::Ddpm { train_steps, steps, .. } => {
                schedules::ddpm_timesteps(train_steps, steps).iter().filter(|&&t| t > 0).count()
            }
            Sampler::Ddim { .. } => 0,
        }
    }

    /// Unrolls the sampler into `g`. `net(g, x, t, s)` adds one evaluation of the raw network F and returns its
    /// output; `noise` is [K, B, T, A] with K = `noise_slices()`. Returns the final sample [B, T, A].
    pub fn build(
        &self,
        g: &mut Graph,
        noise: TensorId,
        net: &mut dyn FnMut(&mut Graph, TensorId, f32, Option<f32>) -> Result<TensorId>,
    ) -> Result<TensorId> {
        self.validate()?;
        let dims = g.shape(noise).dims().to_vec();
        if dims.len() != 4 || dims[0] != self.noise_slices() {
            return Err(Error::Shape {
                op: "sampler".into(),
                msg: format!("noise must be [{}, B, T, A] for {}, got {dims:?}", self.noise_slices(), self.name()),
            });
        }
        let chunk = dims[1..].to_vec();
        let mut next_noise = 0;
        let mut take_noise = |g: &mut Graph| -> Result<TensorId> {
            let z = g.slice(noise, 0, next_noise, next_noise + 1)?;
            next_noise += 1;
            g.reshape(z, chunk.clone())
        };
        g.set_scope(self.name());
        let z = take_noise(g)?;
        match *self {
            Sampler::Edm { steps, sigma_min, sigma_max, rho, sigma_data, solver, s_churn, s_tmin, s_tmax, s_noise } => {
                let sig = schedules::karras_sigmas(steps, sigma_min, sigma_max, rho);
                // The raw network at `sigma`, and its scalings: D(x) = c_skip x + c_out F.
                let mut evaluate = |g: &mut Graph, x: TensorId, sigma: f64| -> Result<(TensorId, f64, f64)> {
                    let (c_skip, c_out, c_in, c_noise) = schedules::edm_scalings(sigma, sigma_data);
                    let xin = g.scale(x, c_in as f32)?;
                    Ok((net(g, xin, c_noise as f32, None)?, c_skip, c_out))
                };
                let mut x = g.scale(z, sig[0] as f32)?;
                for i in 0..steps {
                    let (s, sn) = (sig[i], sig[i + 1]);
                    let gamma =
                        if s_tmin <= s && s <= s_tmax { (s_churn / steps as f64).min(2f64.sqrt() - 1.0) } else { 0.0 };
                    let s_hat = s * (1.0 + gamma);
                    let x_hat = if s_churn > 0.0 {
                        let eps = take_noise(g)?;
                        if gamma > 0.0 {
                            g.axpby(1.0, x, ((s_hat * s_hat - s * s).sqrt() * s_noise) as f32, eps)?
                        } else {
                            x
                        }
                    } else {
                        x
                    };
                    // Every update is written over x and F, never over D: x - D = (1 - c_skip) x - c_out F, so the
                    // Heun correction at the lowest sigma (a factor h / sn of hundreds) multiplies two well-scaled
                    // terms instead of the difference of two nearly equal tensors, whose rounding it would amplify.
                    let (f, c_skip, c_out) = evaluate(g, x_hat, s_hat)?;
                    let h = sn - s_hat;
                    // x' = x_hat + h (x_hat - D) / s_hat
                    let k = h / s_hat;
                    let x_euler = g.axpby((1.0 + k * (1.0 - c_skip)) as f32, x_hat, (-k * c_out) as f32, f)?;
                    x = if solver == EdmSolver::Heun && sn > 0.0 {
                        // x = x_hat + h/2 ((x_hat - D) / s_hat + (x' - D') / sn)
                        let (f2, c_skip2, c_out2) = evaluate(g, x_euler, sn)?;
                        let (k, k2) = (h / (2.0 * s_hat), h / (2.0 * sn));
                        let a = g.axpby((1.0 + k * (1.0 - c_skip)) as f32, x_hat, (-k * c_out) as f32, f)?;
                        let b = g.axpby((k2 * (1.0 - c_skip2)) as f32, x_euler, (-k2 * c_out2) as f32, f2)?;
                        g.add(a, b)?
                    } else {
                        x_euler
                    };
                }
                Ok(x)
            }
            Sampler::Ctm { steps, gamma, sigma_min, sigma_max, rho, sigma_data, clip_denoised } => {
                let levels = schedules::karras_sigmas(steps + 1, sigma_min, sigma_max, rho);
                let mut x = g.scale(z, levels[0] as f32)?;
                for i in 0..steps {
                    let (t, tn) = (levels[i], levels[i + 1]);
                    let s = (1.0 - gamma * gamma).sqrt() * (tn - sigma_min) + sigma_min;
                    let (c_skip, c_out, c_in, c_noise_t) = schedules::edm_scalings(t, sigma_data);
                    let c_noise_s = s.ln() / 4.0;
                    let xin = g.scale(x, c_in as f32)?;
                    let f = net(g, xin, c_noise_t as f32, Some(c_noise_s as f32))?;
                    // G = (s/t) x + (1 - s/t)(c_skip x + c_out F)
                    let r = s / t;
                    let mut xh = g.axpby((r + (1.0 - r) * c_skip) as f32, x, ((1.0 - r) * c_out) as f32, f)?;
                    if clip_denoised {
                        xh = g.clamp(xh, -1.0, 1.0)?;
                    }
                    x = if i + 1 < steps && gamma > 0.0 {
                        let eps = take_noise(g)?;
                        g.axpby(1.0, xh, (tn * tn - s * s).max(0.0).sqrt() as f32, eps)?
                    } else {
                        xh
                    };
                }
                Ok(x)
            }
            Sampler::Ddpm { train_steps, steps, clip_sample } | Sampler::Ddim { train_steps, steps, clip_sample } => {
                let ddpm = matches!(self, Sampler::Ddpm { .. });
                let ac = schedules::alphas_cumprod(&schedules::squaredcos_cap_v2_betas(train_steps));
                let ratio = train_steps / steps;
                let mut x = z;
                for t in schedules::ddpm_timesteps(train_steps, steps) {
                    let eps = net(g, x, t as f32, None)?;
                    let a_t = ac[t] as f64;
                    let a_prev = if t >= ratio { ac[t - ratio] as f64 } else { 1.0 };
                    // x0 = (x - sqrt(1 - a_t) eps) / sqrt(a_t)
                    let mut x0 =
                        g.axpby((1.0 / a_t.sqrt()) as f32, x, (-(1.0 - a_t).sqrt() / a_t.sqrt()) as f32, eps)?;
                    if clip_sample {
                        x0 = g.clamp(x0, -1.0, 1.0)?;
                    }
                    x = if ddpm {
                        let (alpha, beta) = (a_t / a_prev, 1.0 - a_t / a_prev);
                        let c0 = a_prev.sqrt() * beta / (1.0 - a_t);
                        let c1 = alpha.sqrt() * (1.0 - a_prev) / (1.0 - a_t);
                        let mean = g.axpby(c0 as f32, x0, c1 as f32, x)?;
                        if t > 0 {
                            let var = ((1.0 - a_prev) / (1.0 - a_t) * beta).max(1e-20);
                            let zt = take_noise(g)?;
                            g.axpby(1.0, mean, var.sqrt() as f32, zt)?
                        } else {
                            mean
                        }
                    } else {
                        g.axpby(a_prev.sqrt() as f32, x0, (1.0 - a_prev).sqrt() as f32, eps)?
                    };
                }
                Ok(x)
            }
        }
    }
}
