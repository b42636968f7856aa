//! Weight files: safetensors in, f32 tensors out. A model takes its tensors by name and shape through a
//! [`WeightReader`], which collects every problem (missing, mis-shaped, wrong dtype, unexpected) and reports them
//! all in one error naming the file, so a user fixes a checkpoint in one go.

use crate::error::{Error, Result};
use crate::tensor::Tensor;
use safetensors::{Dtype, SafeTensors};
use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

/// Every tensor of a safetensors file, upcast to f32 (f16 and bf16 checkpoints load as they are).
pub struct WeightFile {
    pub name: String,
    tensors: BTreeMap<String, std::result::Result<Tensor, String>>,
}

impl WeightFile {
    pub fn open(path: impl AsRef<Path>) -> Result<WeightFile> {
        let path = path.as_ref();
        let name = path.display().to_string();
        let bytes = std::fs::read(path)
            .map_err(|e| Error::Weights { file: name.clone(), problems: vec![format!("cannot read: {e}")] })?;
        Self::from_bytes(&bytes, &name)
    }

    pub fn from_bytes(bytes: &[u8], name: &str) -> Result<WeightFile> {
        let st = SafeTensors::deserialize(bytes).map_err(|e| Error::Weights {
            file: name.to_string(),
            problems: vec![format!("not a valid safetensors file: {e}")],
        })?;
        let mut tensors = BTreeMap::new();
        for (key, view) in st.tensors() {
            let data = view.data();
            let values: std::result::Result<Vec<f32>, String> = match view.dtype() {
                Dtype::F32 => Ok(data.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect()),
                Dtype::F16 => {
                    Ok(data.chunks_exact(2).map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32()).collect())
                }
                Dtype::BF16 => {
                    Ok(data.chunks_exact(2).map(|c| half::bf16::from_le_bytes([c[0], c[1]]).to_f32()).collect())
                }
                other => Err(format!("`{key}` has dtype {other:?}; only F32, F16 and BF16 are supported")),
            };
            let tensor =
                values.and_then(|v| Tensor::new(view.shape().to_vec(), v).map_err(|e| format!("`{key}`: {e}")));
            tensors.insert(key, tensor);
        }
        Ok(WeightFile { name: name.to_string(), tensors })
    }

    /// A tensor by its full key, if present and readable.
    pub fn get(&self, key: &str) -> Option<&Tensor> {
        self.tensors.get(key).and_then(|t| t.as_ref().ok())
    }

    pub fn keys(&self) -> impl Iterator<Item = &str> {
        self.tensors.keys().map(String::as_str)
    }

    /// A reader over the keys that start with `prefix` (for example `action_head.`).
    pub fn reader(&self, prefix: &str) -> WeightReader<'_> {
        WeightReader { file: self, prefix: prefix.to_string(), taken: BTreeSet::new(), problems: Vec::new() }
    }
}

pub struct WeightReader<'a> {
    file: &'a WeightFile,
    prefix: String,
    taken: BTreeSet<String>,
    problems: Vec<String>,
}

impl<'a> WeightReader<'a> {
    /// The tensor `prefix + name` with exactly `shape`; on a problem, records it and returns zeros so that the
    /// model can keep building and every other problem is found too.
    pub fn take(&mut self, name: &str, shape: &[usize]) -> Tensor {
        let key = format!("{}{name}", self.prefix);
        self.taken.insert(key.clone());
        match self.file.tensors.get(&key) {
            None => self.problems.push(format!("missing `{key}` (expected shape {shape:?})")),
            Some(Err(e)) => self.problems.push(e.clone()),
            Some(Ok(t)) if t.shape.dims() != shape => {
                self.problems.push(format!("`{key}` has shape {}, expected {shape:?}", t.shape))
            }
            Some(Ok(t)) => return t.clone(),
        }
        Tensor::zeros(shape.to_vec())
    }

    /// The tensor `prefix + name` as the file has it, whatever its shape (for layouts that need adapting, such as a
    /// positional embedding of another resolution); `take` must still be called to check and mark it.
    pub fn peek(&self, name: &str) -> Option<&'a Tensor> {
        self.file.get(&format!("{}{name}", self.prefix))
    }

    /// The first of several alternative names that exists (checkpoint layouts differ between library versions);
    /// a problem names the first alternative when none exists.
    pub fn take_either(&mut self, names: &[&str], shape: &[usize]) -> Tensor {
        let found = names.iter().find(|n| self.file.tensors.contains_key(&format!("{}{n}", self.prefix)));
        for n in names {
            self.taken.insert(format!("{}{n}", self.prefix));
        }
        self.take(found.unwrap_or(&names[0]), shape)
    }

    /// Accepts every key under `prefix + sub` without reading it (parts of a checkpoint the model does not use,
    /// such as a classifier head).
    pub fn skip(&mut self, sub: &str) {
        let start = format!("{}{sub}", self.prefix);
        let keys: Vec<String> = self.file.keys().filter(|k| k.starts_with(&start)).map(str::to_string).collect();
        self.taken.extend(keys);
    }

    /// A reader for the keys under `prefix + sub` that reports into this one: a sub-model's tensors, its problems
    /// and the keys it takes count here.
    pub fn sub(&mut self, sub: &str) -> SubReader<'_, 'a> {
        let inner = WeightReader {
            file: self.file,
            prefix: format!("{}{sub}", self.prefix),
            taken: BTreeSet::new(),
            problems: Vec::new(),
        };
        SubReader { parent: self, inner }
    }

    /// Fails with every problem found, plus every key under the prefix that no one took.
    pub fn finish(mut self) -> Result<()> {
        for key in self.file.keys() {
            if key.starts_with(&self.prefix) && !self.taken.contains(key) {
                self.problems.push(format!("unexpected `{key}`"));
            }
        }
        if self.problems.is_empty() {
            Ok(())
        } else {
            Err(Error::Weights { file: self.file.name.clone(), problems: self.problems })
        }
    }
}

/// See [`WeightReader::sub`]; merges back into its parent when dropped.
pub struct SubReader<'p, 'a> {
    parent: &'p mut WeightReader<'a>,
    inner: WeightReader<'a>,
}

impl<'a> std::ops::Deref for SubReader<'_, 'a> {
    type Target = WeightReader<'a>;
    fn deref(&self) -> &Self::Target {
        &self.inner
    }
}

impl std::ops::DerefMut for SubReader<'_, '_> {
    fn deref_mut(&mut self) -> &mut Self::Target {
        &mut self.inner
    }
}

impl Drop for SubReader<'_, '_> {
    fn drop(&mut self) {
        self.parent.taken.append(&mut self.inner.taken);
        self.parent.problems.append(&mut self.inner.problems);
    }
}
