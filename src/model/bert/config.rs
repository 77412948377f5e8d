//! A Hugging Face `BertConfig` (config.json): the sizes the weights are checked against.
use std::path::Path;

use crate::gpu::kernels::Activation;
use crate::model::error::{io_err, ModelError, ModelResult};

/// How a config.json that does not describe a usable BERT is named in errors.
const BERT_CONFIG: &str = "BERT config (config.json)";

#[derive(Clone, Debug, PartialEq, serde::Deserialize)]
pub struct BertConfig {
    pub vocab_size: usize,
    pub hidden_size: usize,
    pub num_hidden_layers: usize,
    pub num_attention_heads: usize,
    pub intermediate_size: usize,
    #[serde(default = "default_max_positions")]
    pub max_position_embeddings: usize,
    #[serde(default = "default_type_vocab")]
    pub type_vocab_size: usize,
    #[serde(default = "default_eps")]
    pub layer_norm_eps: f64,
    #[serde(default = "default_act")]
    pub hidden_act: String,
    #[serde(default = "default_position_type")]
    pub position_embedding_type: String,
}

// Defaults are transformers' BertConfig defaults.
fn default_max_positions() -> usize {
    512
}
fn default_type_vocab() -> usize {
    2
}
fn default_eps() -> f64 {
    1e-12
}
fn default_act() -> String {
    "gelu".into()
}
fn default_position_type() -> String {
    "absolute".into()
}

impl BertConfig {
    pub fn from_file(path: &Path) -> ModelResult<BertConfig> {
        let text = std::fs::read_to_string(path).map_err(io_err(path))?;
        Self::from_json(&text, path)
    }

    /// Parse and check config.json text; `path` only names the file in errors.
    pub fn from_json(text: &str, path: &Path) -> ModelResult<BertConfig> {
        let config: BertConfig = serde_json::from_str(text).map_err(|e| ModelError::Format {
            path: path.to_path_buf(),
            format: BERT_CONFIG,
            message: e.to_string(),
        })?;
        config.validate(path)?;
        Ok(config)
    }

    fn validate(&self, path: &Path) -> ModelResult<()> {
        let bad = |message: String| {
            Err(ModelError::Format {
                path: path.to_path_buf(),
                format: BERT_CONFIG,
                message,
            })
        };
        if self.hidden_size == 0 || self.num_attention_heads == 0 {
            return bad("hidden_size and num_attention_heads must be positive".into());
        }
        if !self.hidden_size.is_multiple_of(self.num_attention_heads) {
            return bad(format!(
                "hidden_size = {} is not a multiple of num_attention_heads = {}",
                self.hidden_size, self.num_attention_heads
            ));
        }
        if self.type_vocab_size == 0 {
            return bad("type_vocab_size must be at least 1".into());
        }
        if self.position_embedding_type != "absolute" {
            return bad(format!(
                "position_embedding_type {:?} is not supported (only \"absolute\")",
                self.position_embedding_type
            ));
        }
        if let Err(e) = self.activation() {
            return bad(e);
        }
        Ok(())
    }

    pub fn head_dim(&self) -> usize {
        self.hidden_size / self.num_attention_heads
    }

    /// The intermediate activation as an engine epilogue. transformers' "gelu" is the exact
    /// (erf) form; "gelu_new" / "gelu_pytorch_tanh" the tanh approximation.
    pub fn activation(&self) -> Result<Activation, String> {
        match self.hidden_act.as_str() {
            "gelu" | "gelu_python" => Ok(Activation::GeluErf),
            "gelu_new" | "gelu_pytorch_tanh" | "gelu_fast" => Ok(Activation::GeluTanh),
            "relu" => Ok(Activation::Relu),
            "silu" | "swish" => Ok(Activation::Silu),
            other => Err(format!("hidden_act {other:?} is not supported")),
        }
    }
}
