//! Hugging Face layout: `model.safetensors` or shards named by `model.safetensors.index.json`
//! (also PEFT's `adapter_model.safetensors`); f32, f16 and bf16 tensors, converted to f32 on load.
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use safetensors::{Dtype, SafeTensors};

use crate::model::error::{io_err, ModelError, ModelResult};

/// A host tensor: row-major f32 values with their shape.
#[derive(Clone, Debug)]
pub struct HostTensor {
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

/// Every tensor of one checkpoint, by name, and the file each came from (for errors).
pub struct SafetensorsFiles {
    pub tensors: BTreeMap<String, HostTensor>,
    pub source: PathBuf,
}

impl SafetensorsFiles {
    /// `path` is a .safetensors file, or a directory holding `model.safetensors` or
    /// `model.safetensors.index.json` (sharded).
    pub fn open(path: impl AsRef<Path>) -> ModelResult<SafetensorsFiles> {
        let path = path.as_ref();
        let mut files = Vec::new();
        if path.is_dir() {
            let single = path.join("model.safetensors");
            let index = path.join("model.safetensors.index.json");
            if single.exists() {
                files.push(single);
            } else if index.exists() {
                let text = std::fs::read_to_string(&index).map_err(io_err(&index))?;
                let json: serde_json::Value =
                    serde_json::from_str(&text).map_err(|e| ModelError::Format {
                        path: index.clone(),
                        format: "safetensors index",
                        message: e.to_string(),
                    })?;
                let map = json["weight_map"]
                    .as_object()
                    .ok_or_else(|| ModelError::Format {
                        path: index.clone(),
                        format: "safetensors index",
                        message: "no \"weight_map\" object".into(),
                    })?;
                let mut shards: Vec<&str> = map.values().filter_map(|v| v.as_str()).collect();
                shards.sort();
                shards.dedup();
                files.extend(shards.into_iter().map(|s| path.join(s)));
            } else {
                return Err(ModelError::MissingTensor {
                    path: path.to_path_buf(),
                    tensor: "model.safetensors (or model.safetensors.index.json)".into(),
                });
            }
        } else {
            files.push(path.to_path_buf());
        }
        let mut tensors = BTreeMap::new();
        for file in &files {
            read_file(file, &mut tensors)?;
        }
        Ok(SafetensorsFiles {
            tensors,
            source: path.to_path_buf(),
        })
    }

    pub fn get(&self, name: &str) -> ModelResult<&HostTensor> {
        self.tensors
            .get(name)
            .ok_or_else(|| ModelError::MissingTensor {
                path: self.source.clone(),
                tensor: name.to_string(),
            })
    }

    /// The tensor, checked against the shape the config implies.
    pub fn get_shaped(&self, name: &str, want: &[usize]) -> ModelResult<&HostTensor> {
        let t = self.get(name)?;
        if t.shape != want {
            return Err(ModelError::ShapeMismatch {
                path: self.source.clone(),
                tensor: name.to_string(),
                got: t.shape.clone(),
                want: want.to_vec(),
            });
        }
        Ok(t)
    }
}

fn read_file(file: &Path, out: &mut BTreeMap<String, HostTensor>) -> ModelResult<()> {
    let bytes = std::fs::read(file).map_err(io_err(file))?;
    let st = SafeTensors::deserialize(&bytes).map_err(|e| match e {
        safetensors::SafeTensorError::InvalidHeaderLength
        | safetensors::SafeTensorError::HeaderTooSmall
        | safetensors::SafeTensorError::MetadataIncompleteBuffer => ModelError::Truncated {
            path: file.to_path_buf(),
            what: format!("safetensors header or data ({e})"),
            needed: 0,
            len: bytes.len() as u64,
        },
        other => ModelError::Format {
            path: file.to_path_buf(),
            format: "safetensors",
            message: other.to_string(),
        },
    })?;
    for (name, view) in st.tensors() {
        let raw = view.data();
        let data: Vec<f32> = match view.dtype() {
            Dtype::F32 => raw
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
                .collect(),
            Dtype::F16 => raw
                .chunks_exact(2)
                .map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32())
                .collect(),
            Dtype::BF16 => raw
                .chunks_exact(2)
                .map(|c| half::bf16::from_le_bytes([c[0], c[1]]).to_f32())
                .collect(),
            other => {
                return Err(ModelError::UnknownDType {
                    path: file.to_path_buf(),
                    tensor: name,
                    dtype: format!("{other:?}"),
                    supported: "F32, F16, BF16",
                })
            }
        };
        out.insert(
            name,
            HostTensor {
                shape: view.shape().to_vec(),
                data,
            },
        );
    }
    Ok(())
}
