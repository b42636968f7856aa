//! Backends: the CPU reference and the wgpu GPU backend execute the same [`Graph`] and plan.

pub mod cpu;
pub mod gpu;

use crate::error::{Error, Result};
use crate::graph::Graph;
use crate::tensor::Tensor;

/// A graph loaded onto a backend, ready to run many times.
pub trait Executable {
    /// Runs the graph on `inputs`, given in the order the graph declared them, and returns its outputs in the order
    /// they were marked.
    fn run(&mut self, inputs: &[Tensor]) -> Result<Vec<Tensor>>;
    /// Name of the backend, for logs and benchmark tables.
    fn backend_name(&self) -> String;
}

/// Checks run inputs against the graph's declared inputs: count, shapes, and NaN (which would silently poison every
/// output). Infinities pass: -inf is how an additive attention mask hides a key.
pub fn check_inputs(graph: &Graph, inputs: &[Tensor]) -> Result<()> {
    if inputs.len() != graph.inputs.len() {
        return Err(Error::Input {
            name: "<inputs>".into(),
            msg: format!("the graph takes {} inputs but {} were given", graph.inputs.len(), inputs.len()),
        });
    }
    for (&id, t) in graph.inputs.iter().zip(inputs) {
        let info = graph.info(id);
        if t.shape != info.shape || t.data.len() != info.shape.numel() {
            return Err(Error::Input {
                name: info.name.clone(),
                msg: format!("expected shape {}, got {} with {} values", info.shape, t.shape, t.data.len()),
            });
        }
        if let Some(i) = t.data.iter().position(|v| v.is_nan()) {
            return Err(Error::Input { name: info.name.clone(), msg: format!("element {i} is {}", t.data[i]) });
        }
    }
    Ok(())
}
