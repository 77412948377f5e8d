//! LLaMA hyper-parameters from a Hugging Face config.json or GGUF metadata.
use std::path::Path;

use crate::gpu::kernels::rope::RopeLayout;
use crate::model::error::{io_err, ModelError, ModelResult};
use crate::model::loaders::gguf::GgufFile;

#[derive(Clone, Debug, PartialEq)]
pub struct LlamaConfig {
    pub vocab: usize,
    pub hidden: usize,
    pub intermediate: usize,
    pub n_layers: usize,
    pub n_heads: usize,
    pub n_kv_heads: usize,
    pub head_dim: usize,
    pub rms_eps: f32,
    pub rope_theta: f32,
    /// GGUF (llama.cpp's converter un-permutes q/k): interleaved pairs; HF checkpoints: half-split.
    pub rope_layout: RopeLayout,
    pub max_positions: usize,
    pub tie_embeddings: bool,
    pub bos: Option<u32>,
    pub eos: Vec<u32>,
}

fn usize_field(json: &serde_json::Value, path: &Path, key: &str) -> ModelResult<usize> {
    json[key]
        .as_u64()
        .map(|v| v as usize)
        .ok_or_else(|| ModelError::Metadata {
            path: path.to_path_buf(),
            key: key.into(),
            message: "absent or not a non-negative integer".into(),
        })
}

impl LlamaConfig {
    /// A Hugging Face `config.json` of a `LlamaForCausalLM`.
    pub fn from_hf_json(path: &Path) -> ModelResult<LlamaConfig> {
        let text = std::fs::read_to_string(path).map_err(io_err(path))?;
        let json: serde_json::Value =
            serde_json::from_str(&text).map_err(|e| ModelError::Format {
                path: path.to_path_buf(),
                format: "config.json",
                message: e.to_string(),
            })?;
        let model_type = json["model_type"].as_str().unwrap_or("llama");
        if !matches!(model_type, "llama" | "mistral") {
            return Err(ModelError::UnknownArchitecture {
                path: path.to_path_buf(),
                arch: model_type.to_string(),
                supported: "llama (LlamaForCausalLM), mistral",
            });
        }
        let hidden = usize_field(&json, path, "hidden_size")?;
        let n_heads = usize_field(&json, path, "num_attention_heads")?;
        let eos = match &json["eos_token_id"] {
            serde_json::Value::Array(a) => a
                .iter()
                .filter_map(|v| v.as_u64())
                .map(|v| v as u32)
                .collect(),
            v => v.as_u64().map(|v| vec![v as u32]).unwrap_or_default(),
        };
        Ok(LlamaConfig {
            vocab: usize_field(&json, path, "vocab_size")?,
            hidden,
            intermediate: usize_field(&json, path, "intermediate_size")?,
            n_layers: usize_field(&json, path, "num_hidden_layers")?,
            n_heads,
            n_kv_heads: json["num_key_value_heads"]
                .as_u64()
                .map_or(n_heads, |v| v as usize),
            head_dim: json["head_dim"]
                .as_u64()
                .map_or(hidden / n_heads.max(1), |v| v as usize),
            rms_eps: json["rms_norm_eps"].as_f64().unwrap_or(1e-6) as f32,
            rope_theta: json["rope_theta"].as_f64().unwrap_or(10000.0) as f32,
            rope_layout: RopeLayout::HalfSplit,
            max_positions: json["max_position_embeddings"].as_u64().unwrap_or(2048) as usize,
            tie_embeddings: json["tie_word_embeddings"].as_bool().unwrap_or(false),
            bos: json["bos_token_id"].as_u64().map(|v| v as u32),
            eos,
        })
    }

    /// GGUF metadata of the `llama` architecture.
    pub fn from_gguf(f: &GgufFile) -> ModelResult<LlamaConfig> {
        let arch = f.get_str("general.architecture")?;
        if arch != "llama" {
            return Err(ModelError::UnknownArchitecture {
                path: f.path.clone(),
                arch: arch.to_string(),
                supported: "llama",
            });
        }
        let key = |k: &str| format!("llama.{k}");
        let hidden = f.get_u64(&key("embedding_length"))? as usize;
        let n_heads = f.get_u64(&key("attention.head_count"))? as usize;
        let n_kv_heads = f
            .get_u64(&key("attention.head_count_kv"))
            .unwrap_or(n_heads as u64) as usize;
        let vocab = match f.get_u64(&key("vocab_size")) {
            Ok(v) => v as usize,
            Err(_) => f.get_strings("tokenizer.ggml.tokens")?.len(),
        };
        let has_output = f.tensor_info("output.weight").is_ok();
        Ok(LlamaConfig {
            vocab,
            hidden,
            intermediate: f.get_u64(&key("feed_forward_length"))? as usize,
            n_layers: f.get_u64(&key("block_count"))? as usize,
            n_heads,
            n_kv_heads,
            head_dim: hidden / n_heads.max(1),
            rms_eps: f.get_f64(&key("attention.layer_norm_rms_epsilon"))? as f32,
            rope_theta: f.get_f64(&key("rope.freq_base")).unwrap_or(10000.0) as f32,
            rope_layout: RopeLayout::Interleaved,
            max_positions: f.get_u64(&key("context_length")).unwrap_or(2048) as usize,
            tie_embeddings: !has_output,
            bos: f
                .get_u64("tokenizer.ggml.bos_token_id")
                .ok()
                .map(|v| v as u32),
            eos: f
                .get_u64("tokenizer.ggml.eos_token_id")
                .ok()
                .map(|v| vec![v as u32])
                .unwrap_or_default(),
        })
    }

    pub fn q_dim(&self) -> usize {
        self.n_heads * self.head_dim
    }
    pub fn kv_dim(&self) -> usize {
        self.n_kv_heads * self.head_dim
    }
}
