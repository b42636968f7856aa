//! The storage precision of a graph on the GPU (f32, or f16 on adapters with SHADER_F16), and the process-wide
//! override of the policies' configured one.

use crate::error::{Error, Result};

/// How tensors are stored on the device. Kernels compute and accumulate in f32 either way; `F16` halves the bytes
/// every weight and activation takes and moves, on adapters with SHADER_F16.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    #[default]
    F32 = 0,
    F16 = 1,
}

impl Precision {
    /// Bytes of one stored element.
    pub fn bytes(self) -> u64 {
        match self {
            Precision::F32 => 4,
            Precision::F16 => 2,
        }
    }

    /// The WGSL that names the storage type: kernels declare tensors as `array<S>` (or `array<vec4<S>>`), convert
    /// what they read with `f32(...)` and what they write with `S(...)`.
    pub(super) fn header(self) -> &'static str {
        match self {
            Precision::F32 => "alias S = f32;\n",
            Precision::F16 => "enable f16;\nalias S = f16;\n",
        }
    }
}

/// Environment variable that overrides the policy config's `gpu_precision`: `f32` or `f16`.
pub const PRECISION_ENV: &str = "IMITDIFF_GPU_PRECISION";

static FORCED: crate::backend::Override = crate::backend::Override::new(PRECISION_ENV);

impl Precision {
    /// The precision forced on every policy loaded from now on ([`Precision::force`], else `IMITDIFF_GPU_PRECISION`),
    /// or None to take each policy's config. A bad variable is an error naming it.
    pub fn forced() -> Result<Option<Precision>> {
        let forced = FORCED.get(|value| value.parse::<Precision>().map(|p| p as u8))?;
        Ok(forced.map(|i| if i == Precision::F16 as u8 { Precision::F16 } else { Precision::F32 }))
    }

    /// Overrides every policy config's `gpu_precision` from now on (as the benchmark does to compare the two).
    pub fn force(self) {
        FORCED.force(self as u8);
    }
}

impl std::fmt::Display for Precision {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Precision::F32 => "f32",
            Precision::F16 => "f16",
        })
    }
}

impl std::str::FromStr for Precision {
    type Err = Error;
    fn from_str(s: &str) -> Result<Precision> {
        match s {
            "f32" => Ok(Precision::F32),
            "f16" => Ok(Precision::F16),
            _ => Err(Error::Config { field: "precision".into(), msg: format!("`{s}` is not one of f32, f16") }),
        }
    }
}
