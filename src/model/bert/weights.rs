//! BertModel weights from a Hugging Face safetensors file onto the device, every tensor's
//! presence and shape checked against the config first.
use std::path::{Path, PathBuf};

use safetensors::{Dtype, SafeTensorError, SafeTensors};

use super::{BertConfig, BertError};
use crate::gpu::{Gpu, Tensor};

/// A Linear layer: weight as PyTorch stores it [out, in], bias [out], and on adapters whose
/// matmul runs the register variant also the weight transposed to [in, out].
pub struct Linear {
    pub weight: Tensor,
    pub bias: Tensor,
}

pub struct Norm {
    pub weight: Tensor,
    pub bias: Tensor,
}

pub struct BertLayerWeights {
    /// query, key and value stacked: weight [3·hidden, hidden] (query rows first), so one
    /// product computes all three; the row gather that pads them for attention splits them.
    pub qkv: Linear,
    pub attention_output: Linear,
    pub attention_norm: Norm,
    pub intermediate: Linear,
    pub output: Linear,
    pub output_norm: Norm,
}

pub struct BertWeights {
    /// [vocab_size, hidden].
    pub word_embeddings: Tensor,
    /// [max_position_embeddings, hidden]: the position table with token type 0's row folded
    /// in at load (every sequence here is a single segment), which saves one add per forward.
    pub position_and_type0: Tensor,
    pub embedding_norm: Norm,
    pub layers: Vec<BertLayerWeights>,
}

/// The named tensors of one safetensors file, read on the host.
pub struct SafetensorsFile {
    path: PathBuf,
    bytes: Vec<u8>,
}

impl SafetensorsFile {
    pub fn read(path: &Path) -> Result<SafetensorsFile, BertError> {
        let bytes = std::fs::read(path).map_err(|error| BertError::Io {
            path: path.to_path_buf(),
            error,
        })?;
        let file = SafetensorsFile {
            path: path.to_path_buf(),
            bytes,
        };
        file.parse()?;
        Ok(file)
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    fn parse(&self) -> Result<SafeTensors<'_>, BertError> {
        SafeTensors::deserialize(&self.bytes).map_err(|e| match e {
            SafeTensorError::MetadataIncompleteBuffer
            | SafeTensorError::HeaderTooSmall
            | SafeTensorError::InvalidHeaderLength => BertError::Truncated {
                path: self.path.clone(),
                bytes: self.bytes.len(),
                message: e.to_string(),
            },
            other => BertError::Safetensors {
                path: self.path.clone(),
                message: other.to_string(),
            },
        })
    }

    /// The BERT tensor names are looked up as written and with the `bert.` prefix that
    /// `BertFor*` checkpoints carry; old checkpoints name LayerNorm parameters gamma/beta.
    fn candidates(name: &str) -> Vec<String> {
        let mut bases = vec![name.to_string()];
        if let Some(stem) = name.strip_suffix("LayerNorm.weight") {
            bases.push(format!("{stem}LayerNorm.gamma"));
        }
        if let Some(stem) = name.strip_suffix("LayerNorm.bias") {
            bases.push(format!("{stem}LayerNorm.beta"));
        }
        let mut all = bases.clone();
        all.extend(bases.iter().map(|b| format!("bert.{b}")));
        all
    }

    /// Tensor `name` as f32, refused unless its shape is `expected`.
    pub fn f32_tensor(&self, name: &str, expected: &[usize]) -> Result<Vec<f32>, BertError> {
        let st = self.parse()?;
        let view = Self::candidates(name)
            .iter()
            .find_map(|n| st.tensor(n).ok())
            .ok_or_else(|| BertError::MissingTensor {
                path: self.path.clone(),
                tensor: name.to_string(),
            })?;
        if view.shape() != expected {
            return Err(BertError::TensorShape {
                path: self.path.clone(),
                tensor: name.to_string(),
                expected: expected.to_vec(),
                got: view.shape().to_vec(),
            });
        }
        let data = view.data();
        let values = match view.dtype() {
            Dtype::F32 => data
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect(),
            Dtype::F16 => data
                .chunks_exact(2)
                .map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32())
                .collect(),
            Dtype::BF16 => data
                .chunks_exact(2)
                .map(|c| half::bf16::from_le_bytes([c[0], c[1]]).to_f32())
                .collect(),
            other => {
                return Err(BertError::TensorDtype {
                    path: self.path.clone(),
                    tensor: name.to_string(),
                    dtype: format!("{other:?}"),
                })
            }
        };
        Ok(values)
    }
}

impl BertWeights {
    /// Read `path`, check every tensor the config implies, upload them.
    pub fn load(gpu: &Gpu, config: &BertConfig, path: &Path) -> Result<BertWeights, BertError> {
        let file = SafetensorsFile::read(path)?;
        Self::from_file(gpu, config, &file)
    }

    pub fn from_file(
        gpu: &Gpu,
        config: &BertConfig,
        file: &SafetensorsFile,
    ) -> Result<BertWeights, BertError> {
        let h = config.hidden_size;
        let upload = |name: &str, shape: &[usize]| -> Result<Tensor, BertError> {
            let data = file.f32_tensor(name, shape)?;
            Ok(Tensor::from_f32(gpu, shape, &data)?)
        };
        let to_device = |w: Vec<f32>, b: Vec<f32>, out: usize, inp: usize| {
            Ok::<_, BertError>(Linear {
                weight: Tensor::from_f32(gpu, &[out, inp], &w)?.into_weight(gpu),
                bias: Tensor::from_f32(gpu, &[out], &b)?,
            })
        };
        let read_linear = |name: &str, out: usize, inp: usize| {
            let w = file.f32_tensor(&format!("{name}.weight"), &[out, inp])?;
            let b = file.f32_tensor(&format!("{name}.bias"), &[out])?;
            Ok::<_, BertError>((w, b))
        };
        let linear = |name: &str, out: usize, inp: usize| -> Result<Linear, BertError> {
            let (w, b) = read_linear(name, out, inp)?;
            to_device(w, b, out, inp)
        };
        let qkv = |prefix: &str| -> Result<Linear, BertError> {
            let (mut w, mut b) = (Vec::new(), Vec::new());
            for part in ["query", "key", "value"] {
                let (pw, pb) = read_linear(&format!("{prefix}.{part}"), h, h)?;
                w.extend(pw);
                b.extend(pb);
            }
            to_device(w, b, 3 * h, h)
        };
        let norm = |name: &str| -> Result<Norm, BertError> {
            Ok(Norm {
                weight: upload(&format!("{name}.weight"), &[h])?,
                bias: upload(&format!("{name}.bias"), &[h])?,
            })
        };

        let word_embeddings = upload("embeddings.word_embeddings.weight", &[config.vocab_size, h])?;
        let positions = config.max_position_embeddings;
        let mut position =
            file.f32_tensor("embeddings.position_embeddings.weight", &[positions, h])?;
        let types = file.f32_tensor(
            "embeddings.token_type_embeddings.weight",
            &[config.type_vocab_size, h],
        )?;
        for row in position.chunks_exact_mut(h) {
            for (p, t) in row.iter_mut().zip(&types[..h]) {
                *p += t;
            }
        }
        let position_and_type0 = Tensor::from_f32(gpu, &[positions, h], &position)?;
        let embedding_norm = norm("embeddings.LayerNorm")?;

        let i = config.intermediate_size;
        let layers = (0..config.num_hidden_layers)
            .map(|l| {
                let p = format!("encoder.layer.{l}");
                Ok(BertLayerWeights {
                    qkv: qkv(&format!("{p}.attention.self"))?,
                    attention_output: linear(&format!("{p}.attention.output.dense"), h, h)?,
                    attention_norm: norm(&format!("{p}.attention.output.LayerNorm"))?,
                    intermediate: linear(&format!("{p}.intermediate.dense"), i, h)?,
                    output: linear(&format!("{p}.output.dense"), h, i)?,
                    output_norm: norm(&format!("{p}.output.LayerNorm"))?,
                })
            })
            .collect::<Result<Vec<_>, BertError>>()?;
        Ok(BertWeights {
            word_embeddings,
            position_and_type0,
            embedding_norm,
            layers,
        })
    }
}
