//! Hugging Face layout: `model.safetensors` or shards named by `model.safetensors.index.json`
//! (also PEFT's `adapter_model.safetensors`); f32, f16 and bf16 tensors, converted to f32 on load.
//! A tensor of another dtype (BERT checkpoints carry an I64 `position_ids` buffer) is refused
//! when it is asked for, not when the file is opened.
//! The one safetensors reader of the crate: every model (LLaMA, BERT, the topology-map
//! encoder, the recognizer's fusion module, LoRA adapters, training checkpoints) reads through
//! it, so a truncated file, a bad header or a tensor whose shape and dtype disagree with its
//! data is reported the same way everywhere, naming the file and the tensor.
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use safetensors::{Dtype, SafeTensorError, SafeTensors};

use crate::model::error::{io_err, ModelError, ModelResult};

/// The format's limit on the JSON header (safetensors' `MAX_HEADER_SIZE`, 100 MB).
const MAX_HEADER_BYTES: u64 = 100_000_000;
/// The little-endian u64 header length every file starts with.
const LENGTH_FIELD_BYTES: u64 = 8;

/// The dtypes read (as f32).
const SUPPORTED: &str = "F32, F16, BF16";

/// What a missing tensor of a Hugging Face checkpoint most likely means.
const MISSING_FIX: &str = "is this a checkpoint of the model its config describes?";

/// A host tensor: row-major f32 values with their shape.
#[derive(Clone, Debug)]
pub struct HostTensor {
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

/// Every tensor of one checkpoint, by name, and the file each came from (for errors).
pub struct SafetensorsFiles {
    pub tensors: BTreeMap<String, HostTensor>,
    /// The tensors in a dtype this reader does not convert: name to (file, dtype).
    unread: BTreeMap<String, (PathBuf, String)>,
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
                return Err(ModelError::Format {
                    path: path.to_path_buf(),
                    format: "Hugging Face model folder",
                    message: "it holds neither model.safetensors nor \
                              model.safetensors.index.json (sharded); point at the folder a \
                              checkpoint was saved to, or at the .safetensors file itself"
                        .into(),
                });
            }
        } else {
            files.push(path.to_path_buf());
        }
        let mut out = SafetensorsFiles {
            tensors: BTreeMap::new(),
            unread: BTreeMap::new(),
            source: path.to_path_buf(),
        };
        for file in &files {
            read_file(file, &mut out)?;
        }
        Ok(out)
    }

    /// Every tensor name, those this reader does not convert included.
    pub fn names(&self) -> impl Iterator<Item = &str> {
        let mut all: Vec<&str> = self
            .tensors
            .keys()
            .chain(self.unread.keys())
            .map(|s| s.as_str())
            .collect();
        all.sort_unstable();
        all.into_iter()
    }

    pub fn get(&self, name: &str) -> ModelResult<&HostTensor> {
        self.find(&[name], MISSING_FIX).map(|(_, t)| t)
    }

    /// The tensor, checked against the shape the config implies.
    pub fn get_shaped(&self, name: &str, want: &[usize]) -> ModelResult<&HostTensor> {
        self.find_shaped(&[name], want, MISSING_FIX)
    }

    /// The first of `names` (one tensor's spellings in different checkpoints) that the files
    /// hold, checked against `want`. When none is there the error names `names[0]` and `fix`;
    /// a shape error names the spelling found.
    pub fn find_shaped<N: AsRef<str>>(
        &self,
        names: &[N],
        want: &[usize],
        fix: &'static str,
    ) -> ModelResult<&HostTensor> {
        let (name, t) = self.find(names, fix)?;
        if t.shape != want {
            return Err(ModelError::ShapeMismatch {
                path: self.source.clone(),
                tensor: name.clone(),
                got: t.shape.clone(),
                want: want.to_vec(),
            });
        }
        Ok(t)
    }

    /// The first of `names` the files hold, with the name it was found under.
    fn find<N: AsRef<str>>(
        &self,
        names: &[N],
        fix: &'static str,
    ) -> ModelResult<(&String, &HostTensor)> {
        for n in names {
            if let Some(found) = self.tensors.get_key_value(n.as_ref()) {
                return Ok(found);
            }
            if let Some((file, dtype)) = self.unread.get(n.as_ref()) {
                return Err(ModelError::UnknownDType {
                    path: file.clone(),
                    tensor: n.as_ref().to_string(),
                    dtype: dtype.clone(),
                    supported: SUPPORTED,
                });
            }
        }
        Err(ModelError::MissingTensor {
            path: self.source.clone(),
            tensor: names.first().map_or("", |n| n.as_ref()).to_string(),
            fix,
        })
    }
}

fn read_file(file: &Path, out: &mut SafetensorsFiles) -> ModelResult<()> {
    let bytes = std::fs::read(file).map_err(io_err(file))?;
    check_layout(file, &bytes)?;
    let format = |message: String| ModelError::Format {
        path: file.to_path_buf(),
        format: "safetensors",
        message,
    };
    let st = SafeTensors::deserialize(&bytes).map_err(|e| match e {
        SafeTensorError::MetadataIncompleteBuffer => format(
            "the tensors' data_offsets do not cover the data after the header exactly \
             (a gap, or bytes after the last tensor)"
                .into(),
        ),
        SafeTensorError::InvalidOffset(name) => format(format!(
            "tensor {name:?}: its data_offsets do not start where the previous tensor's data \
             ends, or end before they start"
        )),
        other => format(other.to_string()),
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
                out.unread
                    .insert(name, (file.to_path_buf(), format!("{other:?}")));
                continue;
            }
        };
        out.tensors.insert(
            name,
            HostTensor {
                shape: view.shape().to_vec(),
                data,
            },
        );
    }
    Ok(())
}

/// The checks that tell a cut-off file from a malformed one, made before parsing so a short
/// file says how many bytes it needs, and a tensor whose shape and dtype disagree with its
/// data_offsets is named. What these do not catch, `SafeTensors::deserialize` refuses.
fn check_layout(file: &Path, bytes: &[u8]) -> ModelResult<()> {
    let len = bytes.len() as u64;
    let truncated = |what: String, needed: u64| ModelError::Truncated {
        path: file.to_path_buf(),
        what,
        needed,
        len,
    };
    let format = |message: String| ModelError::Format {
        path: file.to_path_buf(),
        format: "safetensors",
        message,
    };
    let Some(length_field) = bytes.get(..LENGTH_FIELD_BYTES as usize) else {
        return Err(truncated(
            "the 8-byte header length".into(),
            LENGTH_FIELD_BYTES,
        ));
    };
    let header_len = u64::from_le_bytes(length_field.try_into().expect("8 bytes"));
    if header_len > MAX_HEADER_BYTES {
        return Err(format(format!(
            "its first 8 bytes give a header of {header_len} bytes, over the format's limit of \
             {MAX_HEADER_BYTES}; the file is damaged or not safetensors"
        )));
    }
    let header_end = LENGTH_FIELD_BYTES + header_len;
    if header_end > len {
        return Err(truncated(
            format!("the {header_len}-byte JSON header"),
            header_end,
        ));
    }
    // A header that is not a JSON object is left to the parser, which says what is wrong.
    let Ok(header) = serde_json::from_slice::<serde_json::Map<String, serde_json::Value>>(
        &bytes[LENGTH_FIELD_BYTES as usize..header_end as usize],
    ) else {
        return Ok(());
    };
    let mut data_end = 0u64;
    for (name, info) in header.iter().filter(|(k, _)| *k != "__metadata__") {
        let offsets = info["data_offsets"].as_array();
        let (Some(start), Some(end)) = (
            offsets.and_then(|o| o.first()).and_then(|v| v.as_u64()),
            offsets.and_then(|o| o.get(1)).and_then(|v| v.as_u64()),
        ) else {
            continue;
        };
        data_end = data_end.max(end);
        let dtype = serde_json::from_value::<Dtype>(info["dtype"].clone());
        let shape = serde_json::from_value::<Vec<u64>>(info["shape"].clone());
        let (Ok(dtype), Ok(shape)) = (dtype, shape) else {
            continue;
        };
        let bits = shape
            .iter()
            .try_fold(dtype.bitsize() as u64, |acc, &d| acc.checked_mul(d));
        let span_bits = end.checked_sub(start).and_then(|s| s.checked_mul(8));
        if bits.is_none() || span_bits.is_some_and(|s| Some(s) != bits) {
            let needs = bits.map_or("more than 2^64 bits".to_string(), |b| {
                format!("{} bytes", b.div_ceil(8))
            });
            return Err(format(format!(
                "tensor {name:?}: shape {shape:?} of {dtype:?} needs {needs}, but its \
                 data_offsets [{start}, {end}] hold {} bytes",
                end.saturating_sub(start)
            )));
        }
    }
    let needed = header_end.saturating_add(data_end);
    if needed > len {
        return Err(truncated(
            format!("the tensor data ({data_end} bytes after the header)"),
            needed,
        ));
    }
    Ok(())
}
