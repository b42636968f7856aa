//! imitdiff: a portable runtime for the ImitDiff visuomotor diffusion policy, on any GPU that wgpu reaches
//! (hand-written WGSL kernels) and on a plain-Rust CPU backend.
//!
//! The core is a small graph IR with static shapes ([`graph`]), a planner that places intermediates into reused
//! buffers ([`graph::planner`]), and two backends that execute the same graph ([`backend`]).

pub mod backend;
pub mod budget;
pub mod diffusion;
pub mod error;
pub mod graph;
pub mod model;
pub mod policy;
pub mod segment;
pub mod tensor;

pub use backend::cpu::simd::Tier as CpuTier;
pub use backend::cpu::{CpuExecutable, Precision as CpuPrecision};
pub use backend::gpu::{Gpu, GpuExecutable, GpuOptions};
pub use backend::Executable;
pub use budget::Budget;
pub use error::{Error, Result};
pub use graph::{Activation, Graph, Op, TensorId};
/// The image crate of [`Observation`]'s frames and masks.
pub use image;
pub use policy::{ActionChunk, BackendChoice, CameraObservation, Masks, Observation, Policy, PolicyConfig};
pub use segment::Prompt;
pub use tensor::{Rng, Shape, Tensor};
/// The wgpu this crate was built with, for callers that pass limits or adapters in.
pub use wgpu;
