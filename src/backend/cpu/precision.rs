//! The arithmetic precision of the CPU backend's GEMMs (f32, or bf16 operands with f32 sums on CPUs with
//! AVX512-BF16), and the process-wide override of the policies' configured one. It mirrors the GPU's storage
//! precision: opt-in, in the policy config or the environment, the f32 path unchanged.

use super::bf16;
use crate::error::{Error, Result};

/// How the GEMMs of linears and convolutions multiply: `F32`, or `Bf16` (both operands rounded to bf16, products
/// summed in f32: [`bf16`]). Attention, norms and the other ops compute in f32 either way.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    #[default]
    F32 = 0,
    Bf16 = 1,
}

/// Environment variable that overrides the policy config's `cpu_precision`: `f32` or `bf16`.
pub const PRECISION_ENV: &str = "IMITDIFF_CPU_PRECISION";

static FORCED: crate::backend::Override = crate::backend::Override::new(PRECISION_ENV);

impl Precision {
    /// Whether this CPU runs `self` at speed (bf16 needs AVX512-BF16; elsewhere its kernel is plain Rust, which
    /// the tests use and a policy does not).
    pub fn runs_here(self) -> bool {
        self == Precision::F32 || bf16::available()
    }

    /// The precision forced on every policy loaded from now on ([`Precision::force`], else `IMITDIFF_CPU_PRECISION`),
    /// or None to take each policy's config. A bad variable, or bf16 on a CPU without AVX512-BF16, is an error
    /// naming it.
    pub fn forced() -> Result<Option<Precision>> {
        let forced = FORCED.get(|value| {
            let p = value.parse::<Precision>()?;
            match p.runs_here() {
                true => Ok(p as u8),
                false => Err(Error::Config {
                    field: "cpu precision".into(),
                    msg: format!("{p} needs a CPU with AVX512-BF16, which this one lacks"),
                }),
            }
        })?;
        Ok(forced.map(|i| if i == Precision::Bf16 as u8 { Precision::Bf16 } else { Precision::F32 }))
    }

    /// Overrides every policy config's `cpu_precision` from now on (as the benchmark does to compare the two).
    pub fn force(self) {
        FORCED.force(self as u8);
    }
}

impl std::fmt::Display for Precision {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Precision::F32 => "f32",
            Precision::Bf16 => "bf16",
        })
    }
}

impl std::str::FromStr for Precision {
    type Err = Error;
    fn from_str(s: &str) -> Result<Precision> {
        match s {
            "f32" => Ok(Precision::F32),
            "bf16" => Ok(Precision::Bf16),
            _ => Err(Error::Config { field: "cpu precision".into(), msg: format!("`{s}` is not one of f32, bf16") }),
        }
    }
}
