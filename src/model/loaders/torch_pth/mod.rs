//! PyTorch checkpoints (`torch.save` of a state dict) read without torch: the legacy format
//! (before torch 1.6: pickles for magic, protocol, system info, the object and the storage
//! keys, then each storage as a little-endian i64 element count and raw bytes) and the zip
//! format (`archive/data.pkl` plus `archive/data/<key>`, stored uncompressed).
//!
//! The pickle machine below knows only what a state dict uses: containers, numbers, strings,
//! `collections.OrderedDict`, `torch._utils._rebuild_tensor_v2` and persistent storage ids.
//! Tensors come back contiguous row-major f32 in their logical shape: strides are applied here,
//! which matters because some checkpoints (EfficientNet-Lite0's, converted from TensorFlow)
//! store conv weights with channels-last strides.
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use crate::model::error::{io_err, ModelError, ModelResult};

mod formats;
mod pickle;
mod tensors;

use formats::{read_legacy_format, read_zip_format};

const FORMAT: &str = "PyTorch checkpoint";

/// One tensor of the checkpoint: logical shape, contiguous row-major values.
#[derive(Clone, Debug)]
pub struct TorchTensor {
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

#[derive(Debug)]
pub struct TorchCheckpoint {
    pub path: PathBuf,
    tensors: BTreeMap<String, TorchTensor>,
}

impl TorchCheckpoint {
    pub fn open(path: &Path) -> ModelResult<Self> {
        let bytes = std::fs::read(path).map_err(io_err(path))?;
        Self::from_bytes(&bytes, path)
    }

    /// Parse checkpoint bytes; `path` only names the file in errors.
    pub fn from_bytes(bytes: &[u8], path: &Path) -> ModelResult<Self> {
        let fail = |message: String| ModelError::Format {
            path: path.to_path_buf(),
            format: FORMAT,
            message,
        };
        let tensors = if bytes.starts_with(b"PK\x03\x04") {
            read_zip_format(bytes).map_err(fail)?
        } else {
            read_legacy_format(bytes).map_err(fail)?
        };
        Ok(Self {
            path: path.to_path_buf(),
            tensors,
        })
    }

    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.tensors.keys().map(|s| s.as_str())
    }

    pub fn len(&self) -> usize {
        self.tensors.len()
    }

    pub fn is_empty(&self) -> bool {
        self.tensors.is_empty()
    }

    pub fn get(&self, name: &str) -> ModelResult<&TorchTensor> {
        self.tensors
            .get(name)
            .ok_or_else(|| ModelError::MissingTensor {
                path: self.path.clone(),
                tensor: name.to_string(),
                fix: "is it the checkpoint of the architecture and variant this model is?",
            })
    }

    /// The tensor `name`, checked to have exactly shape `want`.
    pub fn get_shaped(&self, name: &str, want: &[usize]) -> ModelResult<&TorchTensor> {
        let t = self.get(name)?;
        if t.shape != want {
            return Err(ModelError::ShapeMismatch {
                path: self.path.clone(),
                tensor: name.to_string(),
                got: t.shape.clone(),
                want: want.to_vec(),
            });
        }
        Ok(t)
    }

    /// Insert or replace a tensor (tests build broken checkpoints this way).
    pub fn insert(&mut self, name: &str, tensor: TorchTensor) {
        self.tensors.insert(name.to_string(), tensor);
    }

    pub fn remove(&mut self, name: &str) -> Option<TorchTensor> {
        self.tensors.remove(name)
    }
}
