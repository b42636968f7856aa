//! One error type for the whole crate. Every fallible public call returns it, and every variant names its culprit
//! (the op, tensor, limit or input) so that a user can act on the message without reading the source.

use std::fmt;

#[derive(Debug, Clone, PartialEq)]
pub enum Error {
    /// An op was given inputs whose shapes do not fit together (raised while the graph is built).
    Shape { op: String, msg: String },
    /// An op parameter the runtime does not support (raised while the graph is built).
    Unsupported { op: String, msg: String },
    /// The planner could not place a tensor (raised at load time, never at run time).
    Plan { tensor: String, msg: String },
    /// No adapter matched the request.
    NoAdapter(String),
    /// The adapter offers less of a limit than the runtime needs.
    AdapterLimit { adapter: String, limit: &'static str, needed: u64, available: u64 },
    /// The adapter lacks a feature the runtime needs.
    AdapterFeature { adapter: String, feature: String },
    /// The device failed or was lost; the executable must be loaded again.
    Device(String),
    /// A run was given inputs that do not match the graph's declared inputs.
    Input { name: String, msg: String },
    /// A weight file that is unreadable or does not match the model: every problem at once.
    Weights { file: String, problems: Vec<String> },
    /// A configuration value out of range, naming the field and what to change.
    Config { field: String, msg: String },
    /// A policy directory whose config cannot be used: every problem at once, each naming its field.
    Policy { path: String, problems: Vec<String> },
    /// A stage produced NaN or infinity (weights that overflow, for instance); no action is returned.
    NonFinite { stage: String, index: usize, value: f32 },
    /// Debug mode: the first op whose GPU output departs from the CPU reference.
    Divergence { op: String, nmse: f64, threshold: f64 },
}

pub type Result<T> = std::result::Result<T, Error>;

impl fmt::Display for Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Error::Shape { op, msg } => write!(f, "shape error in op `{op}`: {msg}"),
            Error::Unsupported { op, msg } => write!(f, "unsupported parameters for op `{op}`: {msg}"),
            Error::Plan { tensor, msg } => write!(f, "cannot place tensor `{tensor}`: {msg}"),
            Error::NoAdapter(msg) => write!(f, "no GPU adapter: {msg}"),
            Error::AdapterLimit { adapter, limit, needed, available } => write!(
                f,
                "adapter `{adapter}` offers {limit} = {available}, but the runtime needs at least {needed}"
            ),
            Error::AdapterFeature { adapter, feature } => {
                write!(f, "adapter `{adapter}` lacks the feature {feature}")
            }
            Error::Device(msg) => write!(f, "GPU device error: {msg}"),
            Error::Input { name, msg } => write!(f, "bad input `{name}`: {msg}"),
            Error::Weights { file, problems } => {
                write!(f, "weights `{file}` do not fit the model ({} problems):", problems.len())?;
                for p in problems {
                    write!(f, "\n  - {p}")?;
                }
                Ok(())
            }
            Error::Config { field, msg } => write!(f, "invalid config `{field}`: {msg}"),
            Error::Policy { path, problems } => {
                write!(f, "policy config `{path}` cannot be used ({} problems):", problems.len())?;
                for p in problems {
                    write!(f, "\n  - {p}")?;
                }
                Ok(())
            }
            Error::NonFinite { stage, index, value } => {
                write!(f, "the {stage} stage produced {value} at element {index}; no actions were returned")
            }
            Error::Divergence { op, nmse, threshold } => write!(
                f,
                "op `{op}` is the first whose GPU output departs from the CPU reference: NMSE {nmse:.3e} > {threshold:.1e}"
            ),
        }
    }
}

impl std::error::Error for Error {}

/// Shorthand used by the graph builder.
pub(crate) fn shape_err<T>(op: &str, msg: impl Into<String>) -> Result<T> {
    Err(Error::Shape { op: op.to_string(), msg: msg.into() })
}

pub(crate) fn unsupported<T>(op: &str, msg: impl Into<String>) -> Result<T> {
    Err(Error::Unsupported { op: op.to_string(), msg: msg.into() })
}
