//! What one policy may ask of the machine. Every size that comes from user data (a config, a weight file, an
//! observation) is checked against these limits, with checked arithmetic, before anything of that size is
//! allocated; going past one is a typed error naming the field and the limit, never an abort. The defaults are
//! generous for real policies (the paper's real-world preset is about 0.3 G parameters and 2.5 GB of activations)
//! and can be raised through [`crate::Policy::load_with`].

/// Resource limits of one policy; see the module documentation.
#[derive(Clone, Debug, PartialEq)]
pub struct Budget {
    /// Size of `config.json` and of an observation JSON.
    pub max_config_bytes: u64,
    /// Size of `model.safetensors`.
    pub max_weights_file_bytes: u64,
    /// Elements of any one tensor: a weight, an input or an intermediate.
    pub max_tensor_elements: u64,
    /// Weight elements of the whole model (all its networks together).
    pub max_parameters: u64,
    /// Bytes of one graph's intermediates after the planner's reuse (its arena).
    pub max_activation_bytes: u64,
    /// Sampler steps, and the training schedule's length of DDPM and DDIM.
    pub max_sampler_steps: usize,
    /// Pixels of one camera frame or mask as given (before the policy resizes it), and of the policy's own inputs.
    pub max_frame_pixels: u64,
    /// Task-object masks per camera.
    pub max_masks: usize,
    /// Layers or blocks of any one network (ViT layers, ConvNeXt stages and depths, DiT depth, injection blocks).
    pub max_layers: usize,
}

impl Default for Budget {
    fn default() -> Budget {
        Budget {
            max_config_bytes: 16 << 20,
            max_weights_file_bytes: 32 << 30,
            max_tensor_elements: 1 << 32,
            max_parameters: 4 << 30,
            max_activation_bytes: 64 << 30,
            max_sampler_steps: 10_000,
            max_frame_pixels: 1 << 26,
            max_masks: 64,
            max_layers: 1024,
        }
    }
}

/// The product of `dims`, or `None` when it overflows.
pub fn checked_numel(dims: &[usize]) -> Option<usize> {
    dims.iter().try_fold(1usize, |acc, &d| acc.checked_mul(d))
}

/// Reads a regular file of at most `limit` bytes: a directory, a FIFO, a device such as /dev/zero (or a link to
/// one) or a larger file is refused before anything is read, and the read itself stops at the limit in case the
/// file grows meanwhile.
pub fn read_capped(path: &std::path::Path, limit: u64) -> std::result::Result<Vec<u8>, String> {
    use std::io::Read;
    let meta = std::fs::metadata(path).map_err(|e| format!("cannot read: {e}"))?;
    if !meta.is_file() {
        return Err("is not a regular file".into());
    }
    if meta.len() > limit {
        return Err(format!("is {} bytes, more than the limit of {limit} bytes (Budget)", meta.len()));
    }
    let file = std::fs::File::open(path).map_err(|e| format!("cannot read: {e}"))?;
    let mut bytes = Vec::with_capacity(meta.len() as usize);
    file.take(limit + 1).read_to_end(&mut bytes).map_err(|e| format!("cannot read: {e}"))?;
    if bytes.len() as u64 > limit {
        return Err(format!("grew past the limit of {limit} bytes (Budget) while being read"));
    }
    Ok(bytes)
}
