//! Weight files: safetensors in, f32 tensors out. A model takes its tensors by name and shape through a
//! [`WeightReader`], which collects every problem (missing, mis-shaped, wrong dtype, unexpected) and reports them
//! all in one error naming the file, so a user fixes a checkpoint in one go.
//!
//! Nothing is upcast or allocated before its name and shape are checked against the model: the file keeps its
//! bytes and header, a tensor is converted to f32 only when a model takes it with the right shape, and every size
//! is checked against the [`Budget`] first.

use crate::budget::{checked_numel, read_capped, Budget};
use crate::error::{Error, Result};
use crate::tensor::Tensor;
use safetensors::{Dtype, SafeTensors};
use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

/// Stand-in zeros for missing or mis-shaped weights let a model keep building so that every problem is found;
/// past this many elements of them the reader stops and reports what it has.
const PLACEHOLDER_ELEMENTS: u64 = 1 << 24;

/// One tensor's place in the file.
struct Entry {
    dtype: Dtype,
    shape: Vec<usize>,
    /// Byte range in `WeightFile::bytes`.
    range: std::ops::Range<usize>,
}

/// A safetensors file, checked (header, offsets, no duplicate names) but not yet converted.
pub struct WeightFile {
    pub name: String,
    bytes: Vec<u8>,
    entries: BTreeMap<String, Entry>,
    budget: Budget,
}

impl WeightFile {
    pub fn open(path: impl AsRef<Path>) -> Result<WeightFile> {
        Self::open_with(path, &Budget::default())
    }

    /// Opens a regular file of at most `budget.max_weights_file_bytes`.
    pub fn open_with(path: impl AsRef<Path>, budget: &Budget) -> Result<WeightFile> {
        let path = path.as_ref();
        let name = path.display().to_string();
        let bytes = read_capped(path, budget.max_weights_file_bytes)
            .map_err(|msg| Error::Weights { file: name.clone(), problems: vec![msg] })?;
        Self::from_vec(bytes, &name, budget)
    }

    pub fn from_bytes(bytes: &[u8], name: &str) -> Result<WeightFile> {
        Self::from_vec(bytes.to_vec(), name, &Budget::default())
    }

    fn from_vec(bytes: Vec<u8>, name: &str, budget: &Budget) -> Result<WeightFile> {
        let invalid = |msg: String| Error::Weights {
            file: name.to_string(),
            problems: vec![format!("not a valid safetensors file: {msg}")],
        };
        let (header_len, metadata) = SafeTensors::read_metadata(&bytes).map_err(|e| invalid(e.to_string()))?;
        // The header is a JSON object; a name given twice would otherwise silently keep the last.
        let header = std::str::from_utf8(&bytes[8..8 + header_len]).map_err(|e| invalid(e.to_string()))?;
        serde_json::from_str::<UniqueKeys>(header).map_err(|e| invalid(e.to_string()))?;
        let data_start = 8 + header_len;
        let entries = metadata
            .tensors()
            .into_iter()
            .map(|(key, info)| {
                let (s, e) = info.data_offsets;
                let entry =
                    Entry { dtype: info.dtype, shape: info.shape.clone(), range: data_start + s..data_start + e };
                (key, entry)
            })
            .collect();
        Ok(WeightFile { name: name.to_string(), bytes, entries, budget: budget.clone() })
    }

    pub fn keys(&self) -> impl Iterator<Item = &str> {
        self.entries.keys().map(String::as_str)
    }

    /// A tensor by its full key, converted to f32, if present and readable (fixtures read their data this way;
    /// models read through [`WeightFile::read`]).
    pub fn get(&self, key: &str) -> Option<Tensor> {
        self.entries.get(key).and_then(|e| self.convert(key, e).ok())
    }

    /// The shape the file gives `key`, if it has it.
    pub fn shape(&self, key: &str) -> Option<&[usize]> {
        self.entries.get(key).map(|e| e.shape.as_slice())
    }

    /// The tensor `key` as f32 (f16 and bf16 are upcast).
    fn convert(&self, key: &str, e: &Entry) -> std::result::Result<Tensor, String> {
        let data = &self.bytes[e.range.clone()];
        let values: Vec<f32> = match e.dtype {
            Dtype::F32 => data.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect(),
            Dtype::F16 => data.chunks_exact(2).map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32()).collect(),
            Dtype::BF16 => data.chunks_exact(2).map(|c| half::bf16::from_le_bytes([c[0], c[1]]).to_f32()).collect(),
            other => return Err(format!("`{key}` has dtype {other:?}; only F32, F16 and BF16 are supported")),
        };
        // A NaN in a network that is not run yet (a teacher beside its student) would surface only later.
        if let Some(i) = values.iter().position(|v| !v.is_finite()) {
            return Err(format!("`{key}` holds {} at element {i}; weights must be finite", values[i]));
        }
        Tensor::new(e.shape.clone(), values).map_err(|err| format!("`{key}`: {err}"))
    }

    /// Runs a model's `declare` over the keys that start with `prefix` (for example `action_head.`) and then checks
    /// that every key under the prefix was taken; fails with every problem found. This is the only way to read a
    /// model, so no builder can skip the final check.
    pub fn read<T>(&self, prefix: &str, declare: impl FnOnce(&mut WeightReader<'_>) -> Result<T>) -> Result<T> {
        let mut reader = WeightReader {
            file: self,
            prefix: prefix.to_string(),
            taken: BTreeSet::new(),
            problems: Vec::new(),
            elements: 0,
            placeholders: 0,
        };
        let result = declare(&mut reader);
        match result {
            // The weights' problems explain a failed build better than the build's own error.
            Err(_) if !reader.problems.is_empty() => Err(reader.into_error()),
            Err(e) => Err(e),
            Ok(model) => reader.finish().map(|()| model),
        }
    }
}

/// Deserialises a JSON object only to refuse a key given twice.
struct UniqueKeys;

impl<'de> serde::Deserialize<'de> for UniqueKeys {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<UniqueKeys, D::Error> {
        struct Visitor;
        impl<'de> serde::de::Visitor<'de> for Visitor {
            type Value = UniqueKeys;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("a JSON object")
            }
            fn visit_map<A: serde::de::MapAccess<'de>>(self, mut map: A) -> std::result::Result<UniqueKeys, A::Error> {
                let mut seen = std::collections::HashSet::new();
                while let Some(key) = map.next_key::<String>()? {
                    map.next_value::<serde::de::IgnoredAny>()?;
                    if !seen.insert(key.clone()) {
                        return Err(serde::de::Error::custom(format!("tensor `{key}` is given twice")));
                    }
                }
                Ok(UniqueKeys)
            }
        }
        d.deserialize_map(Visitor)
    }
}

pub struct WeightReader<'a> {
    file: &'a WeightFile,
    prefix: String,
    taken: BTreeSet<String>,
    problems: Vec<String>,
    /// Weight elements taken so far (against `Budget::max_parameters`).
    elements: u64,
    /// Elements of stand-in zeros handed out so far.
    placeholders: u64,
}

impl<'a> WeightReader<'a> {
    /// The tensor `prefix + name` with exactly `shape`. On a problem it records it and returns zeros, so that the
    /// model keeps building and every other problem is found too; it fails at once when `shape` is past the
    /// budget, or when too many problems have been found to go on.
    pub fn take(&mut self, name: &str, shape: &[usize]) -> Result<Tensor> {
        let key = format!("{}{name}", self.prefix);
        let budget = &self.file.budget;
        let numel = checked_numel(shape).map(|n| n as u64).filter(|&n| n <= budget.max_tensor_elements);
        let Some(numel) = numel else {
            return Err(Error::Config {
                field: key,
                msg: format!(
                    "the config asks for a weight of shape {shape:?}, more than max_tensor_elements {} (Budget)",
                    budget.max_tensor_elements
                ),
            });
        };
        self.elements = self.elements.saturating_add(numel);
        if self.elements > budget.max_parameters {
            return Err(Error::Config {
                field: key,
                msg: format!(
                    "the config asks for more than max_parameters {} weights (Budget); this one alone has shape {shape:?}",
                    budget.max_parameters
                ),
            });
        }
        self.taken.insert(key.clone());
        match self.file.entries.get(&key) {
            None => self.problems.push(format!("missing `{key}` (expected shape {shape:?})")),
            Some(e) if e.shape != shape => {
                self.problems.push(format!("`{key}` has shape {:?}, expected {shape:?}", e.shape))
            }
            Some(e) => match self.file.convert(&key, e) {
                Ok(t) => return Ok(t),
                Err(msg) => self.problems.push(msg),
            },
        }
        self.placeholders += numel;
        if self.placeholders > PLACEHOLDER_ELEMENTS {
            self.problems.push("(and more: the checkpoint does not fit the model; stopped looking)".into());
            return Err(self.take_error());
        }
        Ok(Tensor::zeros(shape.to_vec()))
    }

    /// The shape the file gives `prefix + name` (for layouts that need adapting, such as a positional embedding
    /// of another resolution); `take` reads it.
    pub fn shape(&self, name: &str) -> Option<&'a [usize]> {
        self.file.shape(&format!("{}{name}", self.prefix))
    }

    /// The first of several alternative names that exists (checkpoint layouts differ between library versions);
    /// a problem names the first alternative when none exists.
    pub fn take_either(&mut self, names: &[&str], shape: &[usize]) -> Result<Tensor> {
        let found = names.iter().find(|n| self.file.entries.contains_key(&format!("{}{n}", self.prefix)));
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
            elements: self.elements,
            placeholders: self.placeholders,
        };
        SubReader { parent: self, inner }
    }

    fn take_error(&mut self) -> Error {
        Error::Weights { file: self.file.name.clone(), problems: std::mem::take(&mut self.problems) }
    }

    fn into_error(mut self) -> Error {
        self.take_error()
    }

    /// Fails with every problem found, plus every key under the prefix that no one took.
    fn finish(mut self) -> Result<()> {
        for key in self.file.keys() {
            if key.starts_with(&self.prefix) && !self.taken.contains(key) {
                self.problems.push(format!("unexpected `{key}`"));
            }
        }
        if self.problems.is_empty() {
            Ok(())
        } else {
            Err(self.take_error())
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
        self.parent.elements = self.inner.elements;
        self.parent.placeholders = self.inner.placeholders;
    }
}
