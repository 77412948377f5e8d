//! BertModel weights from a Hugging Face safetensors file onto the device, read by the shared
//! loader (`model::loaders::safetensors`), every tensor's presence and shape checked against
//! the config first.
use std::path::Path;

use super::BertConfig;
use crate::gpu::{Gpu, Tensor};
use crate::model::error::{ModelError, ModelResult};
use crate::model::loaders::safetensors::SafetensorsFiles;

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

/// Where a tensor the config implies was looked for, when it is in none of its spellings.
const MISSING_FIX: &str = "also looked for a \"bert.\" prefix and LayerNorm gamma/beta names; \
                           is it a Hugging Face BertModel checkpoint?";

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

/// Tensor `name` (in any of its spellings) as f32, refused unless its shape is `expected`.
pub fn f32_tensor(
    file: &SafetensorsFiles,
    name: &str,
    expected: &[usize],
) -> ModelResult<Vec<f32>> {
    Ok(file
        .find_shaped(&candidates(name), expected, MISSING_FIX)?
        .data
        .clone())
}

impl BertWeights {
    /// Read `path` (a .safetensors file, or a folder of shards), check every tensor the config
    /// implies, upload them.
    pub fn load(gpu: &Gpu, config: &BertConfig, path: &Path) -> ModelResult<BertWeights> {
        let file = SafetensorsFiles::open(path)?;
        Self::from_file(gpu, config, &file)
    }

    pub fn from_file(
        gpu: &Gpu,
        config: &BertConfig,
        file: &SafetensorsFiles,
    ) -> ModelResult<BertWeights> {
        let h = config.hidden_size;
        let upload = |name: &str, shape: &[usize]| -> ModelResult<Tensor> {
            let data = f32_tensor(file, name, shape)?;
            Ok(Tensor::from_f32(gpu, shape, &data)?)
        };
        let to_device = |w: Vec<f32>, b: Vec<f32>, out: usize, inp: usize| {
            Ok::<_, ModelError>(Linear {
                weight: Tensor::from_f32(gpu, &[out, inp], &w)?.into_weight(gpu),
                bias: Tensor::from_f32(gpu, &[out], &b)?,
            })
        };
        let read_linear = |name: &str, out: usize, inp: usize| {
            let w = f32_tensor(file, &format!("{name}.weight"), &[out, inp])?;
            let b = f32_tensor(file, &format!("{name}.bias"), &[out])?;
            Ok::<_, ModelError>((w, b))
        };
        let linear = |name: &str, out: usize, inp: usize| -> ModelResult<Linear> {
            let (w, b) = read_linear(name, out, inp)?;
            to_device(w, b, out, inp)
        };
        let qkv = |prefix: &str| -> ModelResult<Linear> {
            let (mut w, mut b) = (Vec::new(), Vec::new());
            for part in ["query", "key", "value"] {
                let (pw, pb) = read_linear(&format!("{prefix}.{part}"), h, h)?;
                w.extend(pw);
                b.extend(pb);
            }
            to_device(w, b, 3 * h, h)
        };
        let norm = |name: &str| -> ModelResult<Norm> {
            Ok(Norm {
                weight: upload(&format!("{name}.weight"), &[h])?,
                bias: upload(&format!("{name}.bias"), &[h])?,
            })
        };

        let word_embeddings = upload("embeddings.word_embeddings.weight", &[config.vocab_size, h])?;
        let positions = config.max_position_embeddings;
        let mut position = f32_tensor(
            file,
            "embeddings.position_embeddings.weight",
            &[positions, h],
        )?;
        let types = f32_tensor(
            file,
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
            .collect::<ModelResult<Vec<_>>>()?;
        Ok(BertWeights {
            word_embeddings,
            position_and_type0,
            embedding_norm,
            layers,
        })
    }
}
