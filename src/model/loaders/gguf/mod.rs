//! GGUF (v2 and v3) reader: metadata, tensor infos, alignment, and the tensors' bytes.
//!
//! Layout (ggml's gguf.md): magic "GGUF", version u32, tensor count u64, metadata count u64,
//! metadata key/value pairs, tensor infos (name, dims innermost first, ggml type, offset),
//! padding to `general.alignment` (default 32), then the tensor data. All little-endian.
//! A tensor's `dims` are ggml's `ne` order: `dims[0]` is the contiguous one, so a Linear
//! weight `[out, in]` row-major is stored with `dims = [in, out]`.
//!
//! `header` parses the bytes into a [`GgufFile`]; `types` holds the value and tensor types;
//! `dequant` is ggml's reference dequantization; this file is the access to a parsed file.
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use crate::model::error::{io_err, ModelError, ModelResult};

mod dequant;
mod header;
mod types;

pub use dequant::{dequantize_ggml, BLOCK};
pub use types::{GgmlType, GgufTensorInfo, GgufValue, MAX_ARRAY_DEPTH};

pub struct GgufFile {
    pub path: PathBuf,
    pub version: u32,
    pub metadata: BTreeMap<String, GgufValue>,
    pub tensors: Vec<GgufTensorInfo>,
    pub alignment: u64,
    data_offset: usize,
    bytes: Vec<u8>,
}

impl GgufFile {
    pub fn open(path: impl AsRef<Path>) -> ModelResult<GgufFile> {
        let path = path.as_ref();
        let bytes = std::fs::read(path).map_err(io_err(path))?;
        Self::parse(path, bytes)
    }

    pub fn get(&self, key: &str) -> Option<&GgufValue> {
        self.metadata.get(key)
    }

    fn meta_err(&self, key: &str, message: &str) -> ModelError {
        ModelError::Metadata {
            path: self.path.clone(),
            key: key.to_string(),
            message: message.to_string(),
        }
    }

    pub fn get_u64(&self, key: &str) -> ModelResult<u64> {
        self.get(key)
            .ok_or_else(|| self.meta_err(key, "absent"))?
            .as_u64()
            .ok_or_else(|| self.meta_err(key, "not a non-negative integer"))
    }

    pub fn get_f64(&self, key: &str) -> ModelResult<f64> {
        self.get(key)
            .ok_or_else(|| self.meta_err(key, "absent"))?
            .as_f64()
            .ok_or_else(|| self.meta_err(key, "not a number"))
    }

    pub fn get_str(&self, key: &str) -> ModelResult<&str> {
        self.get(key)
            .ok_or_else(|| self.meta_err(key, "absent"))?
            .as_str()
            .ok_or_else(|| self.meta_err(key, "not a string"))
    }

    /// A string array (tokens, merges).
    pub fn get_strings(&self, key: &str) -> ModelResult<Vec<&str>> {
        let arr = self
            .get(key)
            .ok_or_else(|| self.meta_err(key, "absent"))?
            .as_array()
            .ok_or_else(|| self.meta_err(key, "not an array"))?;
        arr.iter()
            .map(|v| {
                v.as_str()
                    .ok_or_else(|| self.meta_err(key, "not all strings"))
            })
            .collect()
    }

    pub fn tensor_info(&self, name: &str) -> ModelResult<&GgufTensorInfo> {
        self.tensors
            .iter()
            .find(|t| t.name == name)
            .ok_or_else(|| ModelError::MissingTensor {
                path: self.path.clone(),
                tensor: name.to_string(),
                fix: "is it a complete llama-architecture GGUF (every layer's tensors)?",
            })
    }

    /// The tensor's bytes as stored.
    pub fn tensor_bytes(&self, info: &GgufTensorInfo) -> &[u8] {
        let start = self.data_offset + info.offset as usize;
        &self.bytes[start..start + info.byte_len()]
    }

    /// The tensor's values as f32 (dequantized on the host, exactly as ggml does in f32).
    pub fn dequantize(&self, name: &str) -> ModelResult<Vec<f32>> {
        let info = self.tensor_info(name)?;
        Ok(dequantize_ggml(info.ggml_type, self.tensor_bytes(info)))
    }
}
