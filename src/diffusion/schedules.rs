//! Noise schedules, computed exactly as the reference implementations do (../shared/SPEC.md):
//! Karras sigmas in f64 as NVlabs/edm; DDPM/DDIM betas as diffusers' squaredcos_cap_v2 (f64, stored f32) with
//! alphas_cumprod accumulated in f32; DDPM and DDIM ("leading") timesteps as diffusers.

/// Karras et al. (2022): sigma_i = (max^(1/rho) + i/(n-1) (min^(1/rho) - max^(1/rho)))^rho for i < n, then 0.
pub fn karras_sigmas(n: usize, sigma_min: f64, sigma_max: f64, rho: f64) -> Vec<f64> {
    let (lo, hi) = (sigma_min.powf(1.0 / rho), sigma_max.powf(1.0 / rho));
    let mut s: Vec<f64> = (0..n)
        .map(|i| {
            let ramp = if n > 1 { i as f64 / (n - 1) as f64 } else { 0.0 };
            (hi + ramp * (lo - hi)).powf(rho)
        })
        .collect();
    s.push(0.0);
    s
}

/// EDM preconditioning (NVlabs/edm EDMPrecond): (c_skip, c_out, c_in, c_noise) at sigma.
pub fn edm_scalings(sigma: f64, sigma_data: f64) -> (f64, f64, f64, f64) {
    let s2 = sigma * sigma + sigma_data * sigma_data;
    (sigma_data * sigma_data / s2, sigma * sigma_data / s2.sqrt(), 1.0 / s2.sqrt(), sigma.ln() / 4.0)
}

/// diffusers' betas_for_alpha_bar with the cosine alpha_bar ("squaredcos_cap_v2"), max_beta 0.999.
pub fn squaredcos_cap_v2_betas(train_steps: usize) -> Vec<f32> {
    let alpha_bar = |t: f64| ((t + 0.008) / 1.008 * std::f64::consts::FRAC_PI_2).cos().powi(2);
    (0..train_steps)
        .map(|i| {
            let (t1, t2) = (i as f64 / train_steps as f64, (i + 1) as f64 / train_steps as f64);
            (1.0 - alpha_bar(t2) / alpha_bar(t1)).min(0.999) as f32
        })
        .collect()
}

/// cumprod(1 - beta) in f32, as torch.cumprod over the f32 alphas.
pub fn alphas_cumprod(betas: &[f32]) -> Vec<f32> {
    let mut acc = 1.0f32;
    betas
        .iter()
        .map(|b| {
            acc *= 1.0 - b;
            acc
        })
        .collect()
}

/// DDPMScheduler.set_timesteps ("leading" in effect): arange(0, T, T // N) reversed.
pub fn ddpm_timesteps(train_steps: usize, steps: usize) -> Vec<usize> {
    let ratio = train_steps / steps;
    (0..steps).map(|i| i * ratio).rev().collect()
}

/// DDIMScheduler.set_timesteps with "leading" spacing and steps_offset 0: round(arange(N) * (T // N)) reversed.
pub fn ddim_timesteps(train_steps: usize, steps: usize) -> Vec<usize> {
    ddpm_timesteps(train_steps, steps)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn karras_endpoints_and_length() {
        let s = karras_sigmas(18, 0.002, 80.0, 7.0);
        assert_eq!(s.len(), 19);
        assert!((s[0] - 80.0).abs() < 1e-12 && (s[17] - 0.002).abs() < 1e-15 && s[18] == 0.0);
        assert!(s.windows(2).all(|w| w[0] > w[1]));
    }

    #[test]
    fn ddim_eight_steps_skip_t99() {
        assert_eq!(ddim_timesteps(100, 8), vec![84, 72, 60, 48, 36, 24, 12, 0]);
        assert_eq!(ddpm_timesteps(100, 100).first(), Some(&99));
    }
}
