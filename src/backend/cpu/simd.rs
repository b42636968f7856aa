//! The CPU's SIMD tier: which instruction set the CPU backend's own kernels run with. Detected once; a lower tier
//! can be forced (`IMITDIFF_CPU=avx512|avx2|neon|scalar`, or `Tier::force`), so that one machine benchmarks and tests
//! every tier it has. The hand-vectorised kernels are written once over `pulp::Simd` and instantiated per tier by
//! `dispatch`; the plain-loop kernels are compiled per tier by the `multiversion!` macro. gemm (the dense matmul
//! library) picks its instruction set itself and is not affected.

use crate::error::{Error, Result};
use pulp::{Scalar, Simd, WithSimd};
use std::sync::atomic::{AtomicU8, Ordering};

#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Tier {
    /// Plain Rust, no vector instructions beyond the target's baseline.
    Scalar = 1,
    /// Arm's 128-bit vectors (every aarch64 CPU).
    Neon = 2,
    /// x86-64-v3: AVX2 and FMA, 256-bit vectors.
    Avx2 = 3,
    /// x86-64-v4: AVX-512 F, BW, CD, DQ and VL, 512-bit vectors.
    Avx512 = 4,
}

impl Tier {
    pub const ALL: [Tier; 4] = [Tier::Avx512, Tier::Avx2, Tier::Neon, Tier::Scalar];

    pub fn name(self) -> &'static str {
        match self {
            Tier::Scalar => "scalar",
            Tier::Neon => "neon",
            Tier::Avx2 => "avx2",
            Tier::Avx512 => "avx512",
        }
    }

    /// The best tier this CPU runs.
    pub fn detected() -> Tier {
        #[cfg(target_arch = "x86_64")]
        {
            if pulp::x86::V4::is_available() {
                return Tier::Avx512;
            }
            if pulp::x86::V3::is_available() {
                return Tier::Avx2;
            }
        }
        #[cfg(target_arch = "aarch64")]
        if pulp::aarch64::Neon::is_available() {
            return Tier::Neon;
        }
        Tier::Scalar
    }

    /// Every tier this CPU runs, best first (the tests run each).
    pub fn available() -> Vec<Tier> {
        Tier::ALL.into_iter().filter(|t| t.runs_here()).collect()
    }

    /// The tier the kernels run with now: a forced one (`force`, else `IMITDIFF_CPU`), else the detected one.
    pub fn current() -> Tier {
        match FORCED.load(Ordering::Relaxed) {
            0 => {
                // A bad IMITDIFF_CPU is reported by `from_env` when a CPU backend is made; here it is ignored.
                let tier = from_env().ok().flatten().unwrap_or_else(Tier::detected);
                FORCED.store(tier as u8, Ordering::Relaxed);
                tier
            }
            1 => Tier::Scalar,
            2 => Tier::Neon,
            3 => Tier::Avx2,
            _ => Tier::Avx512,
        }
    }

    /// Runs every CPU kernel of the process on this tier from now on; an error if this CPU does not run it.
    pub fn force(self) -> Result<()> {
        check_runs_here(self)?;
        FORCED.store(self as u8, Ordering::Relaxed);
        Ok(())
    }

    pub fn runs_here(self) -> bool {
        let best = Tier::detected();
        match self {
            Tier::Scalar => true,
            // Neon and the x86 tiers belong to different architectures: each is below only itself.
            Tier::Neon => best == Tier::Neon,
            Tier::Avx2 | Tier::Avx512 => best >= self && best != Tier::Neon,
        }
    }
}

impl std::str::FromStr for Tier {
    type Err = Error;
    fn from_str(s: &str) -> Result<Tier> {
        let tier = Tier::ALL.into_iter().find(|t| t.name() == s.trim().to_ascii_lowercase());
        let tier = tier.ok_or_else(|| Error::Config {
            field: "cpu tier".into(),
            msg: format!("`{s}` is not one of avx512, avx2, neon, scalar"),
        })?;
        check_runs_here(tier)?;
        Ok(tier)
    }
}

impl std::fmt::Display for Tier {
    fn fmt(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

fn check_runs_here(tier: Tier) -> Result<()> {
    if tier.runs_here() {
        return Ok(());
    }
    let have: Vec<_> = Tier::available().iter().map(|t| t.name()).collect();
    Err(Error::Config {
        field: "cpu tier".into(),
        msg: format!("this CPU does not run the {tier} tier; it runs {}", have.join(", ")),
    })
}

/// The tier in use, 0 until `Tier::current` or `Tier::force` first decides it.
static FORCED: AtomicU8 = AtomicU8::new(0);

/// `IMITDIFF_CPU`'s tier, if set; an unknown name or a tier this CPU does not run is an error naming the variable.
pub fn from_env() -> Result<Option<Tier>> {
    let value = std::env::var("IMITDIFF_CPU").unwrap_or_default();
    if value.trim().is_empty() {
        return Ok(None); // unset, or set empty to unset it
    }
    match value.parse() {
        Ok(tier) => Ok(Some(tier)),
        Err(Error::Config { msg, .. }) => Err(Error::Config { field: "IMITDIFF_CPU".into(), msg }),
        Err(e) => Err(e),
    }
}

/// Runs `op` with `tier`'s instruction set (the scalar one if this CPU does not run `tier`). Kernels take the tier
/// as an argument (`Tier::current()` in the backend), so the tests run every tier side by side without changing
/// the process's.
#[inline]
pub fn dispatch<Op: WithSimd>(tier: Tier, op: Op) -> Op::Output {
    match tier {
        #[cfg(target_arch = "x86_64")]
        Tier::Avx512 => match pulp::x86::V4::try_new() {
            Some(simd) => Simd::vectorize(simd, op),
            None => Simd::vectorize(Scalar::new(), op),
        },
        #[cfg(target_arch = "x86_64")]
        Tier::Avx2 => match pulp::x86::V3::try_new() {
            Some(simd) => Simd::vectorize(simd, op),
            None => Simd::vectorize(Scalar::new(), op),
        },
        #[cfg(target_arch = "aarch64")]
        Tier::Neon => match pulp::aarch64::Neon::try_new() {
            Some(simd) => Simd::vectorize(simd, op),
            None => Simd::vectorize(Scalar::new(), op),
        },
        _ => Simd::vectorize(Scalar::new(), op),
    }
}

/// `S::F32_LANES` floats at `p`, unaligned.
///
/// # Safety
/// `p` points to `S::F32_LANES` readable floats.
#[inline(always)]
pub unsafe fn load<S: Simd>(p: *const f32) -> S::f32s {
    // SAFETY: f32s is a plain vector of F32_LANES floats (Pod); the caller promises them readable.
    unsafe { (p as *const S::f32s).read_unaligned() }
}
