//! BERT text encoder (Hugging Face `BertModel` layout; sentence-transformers pooling), e.g.
//! all-MiniLM-L6-v2 for the landmark phrases and instructions of NavAgent.
//!
//! A model directory holds `config.json`, `model.safetensors` (tensor names with or without
//! a `bert.` prefix) and `tokenizer.json`. [`BertEncoder::load`] checks every tensor against
//! the config; [`BertEncoder::encode`] runs a batch of texts of different lengths in one
//! forward and returns token features and L2-normalised mean-pooled sentence embeddings.
//!
//! ```text
//! let encoder = BertEncoder::load(gpu, Path::new("weights/cache/minilm"))?;
//! let out = encoder.encode(&["a green mailbox", "the traffic light"])?;  // BertOutput
//! let emb = encoder.embed(&["a yellow taxi"])?;  // Vec<Vec<f32>>, unit length, 384-d
//! ```
//! Below the tokenizer, [`BertModel::forward`] takes token id sequences directly.
use std::path::{Path, PathBuf};
use std::sync::Arc;

use crate::gpu::{Gpu, GpuError};

pub mod config;
pub mod encoder;
pub mod weights;

pub use config::BertConfig;
pub use encoder::{BertModel, BertOutput};
pub use weights::{BertWeights, SafetensorsFile};

/// What can go wrong loading or running a BERT encoder. Each names the file, tensor or phrase.
#[derive(Debug, thiserror::Error)]
pub enum BertError {
    #[error("cannot read {path}: {error}{hint}", hint = fetch_hint(path))]
    Io {
        path: PathBuf,
        error: std::io::Error,
    },

    #[error("{path}: not a usable BERT config: {message}")]
    Config { path: PathBuf, message: String },

    #[error("{path}: cannot load the tokenizer: {message}")]
    Tokenizer { path: PathBuf, message: String },

    #[error(
        "{path} is truncated or incomplete ({bytes} bytes: {message}); download it again{hint}",
        hint = fetch_hint(path)
    )]
    Truncated {
        path: PathBuf,
        bytes: usize,
        message: String,
    },

    #[error("{path} is not a valid safetensors file: {message}")]
    Safetensors { path: PathBuf, message: String },

    #[error(
        "{path} has no tensor {tensor:?} (also looked for a \"bert.\" prefix); is it a \
         Hugging Face BertModel checkpoint?"
    )]
    MissingTensor { path: PathBuf, tensor: String },

    #[error(
        "{path}: tensor {tensor:?} has shape {got:?} but config.json implies {expected:?}; \
         the weights and config.json disagree"
    )]
    TensorShape {
        path: PathBuf,
        tensor: String,
        expected: Vec<usize>,
        got: Vec<usize>,
    },

    #[error("{path}: tensor {tensor:?} has dtype {dtype}; only F32, F16 and BF16 are read")]
    TensorDtype {
        path: PathBuf,
        tensor: String,
        dtype: String,
    },

    #[error(
        "{path}: the tokenizer has {tokenizer} tokens but config.json says vocab_size = \
         {config}; they belong to different models"
    )]
    VocabMismatch {
        path: PathBuf,
        tokenizer: usize,
        config: usize,
    },

    #[error(
        "the phrase {shown} is {tokens} tokens long (with [CLS] and [SEP]) but the text \
         encoder reads at most {max} (max_position_embeddings); shorten or split it",
        shown = preview(phrase)
    )]
    PhraseTooLong {
        phrase: String,
        tokens: usize,
        max: usize,
    },

    #[error("token sequence {index} has {tokens} tokens but the encoder reads at most {max}")]
    SequenceTooLong {
        index: usize,
        tokens: usize,
        max: usize,
    },

    #[error("token sequence {index} is empty (it needs at least [CLS] and [SEP])")]
    EmptySequence { index: usize },

    #[error(transparent)]
    Gpu(#[from] GpuError),
}

/// The phrase quoted, cut to its first 80 characters when longer.
fn preview(phrase: &str) -> String {
    const SHOWN_CHARS: usize = 80;
    let n = phrase.chars().count();
    if n <= SHOWN_CHARS {
        format!("{phrase:?}")
    } else {
        let head: String = phrase.chars().take(SHOWN_CHARS).collect();
        format!("{head:?}... ({n} characters)")
    }
}

fn fetch_hint(path: &Path) -> &'static str {
    if path.to_string_lossy().contains("minilm") {
        " (weights/fetch_minilm.sh fetches all-MiniLM-L6-v2)"
    } else {
        ""
    }
}

/// The model's own tokenizer.json (WordPiece for BERT), with its truncation and padding
/// switched off: a too-long phrase is an error, never silently cut, and the encoder pads.
pub struct BertTokenizer {
    inner: tokenizers::Tokenizer,
    path: PathBuf,
}

impl BertTokenizer {
    pub fn from_file(path: &Path) -> Result<BertTokenizer, BertError> {
        let err = |message: String| BertError::Tokenizer {
            path: path.to_path_buf(),
            message,
        };
        if !path.exists() {
            return Err(BertError::Io {
                path: path.to_path_buf(),
                error: std::io::ErrorKind::NotFound.into(),
            });
        }
        let mut inner = tokenizers::Tokenizer::from_file(path).map_err(|e| err(e.to_string()))?;
        inner
            .with_truncation(None)
            .map_err(|e| err(e.to_string()))?;
        inner.with_padding(None);
        Ok(BertTokenizer {
            inner,
            path: path.to_path_buf(),
        })
    }

    pub fn vocab_size(&self) -> usize {
        self.inner.get_vocab_size(true)
    }

    /// Token ids with the special tokens ([CLS] text [SEP]).
    pub fn encode(&self, text: &str) -> Result<Vec<u32>, BertError> {
        let enc = self
            .inner
            .encode(text, true)
            .map_err(|e| BertError::Tokenizer {
                path: self.path.clone(),
                message: format!("encoding {text:?}: {e}"),
            })?;
        Ok(enc.get_ids().to_vec())
    }
}

/// Tokenizer + model: texts in, token features and sentence embeddings out.
pub struct BertEncoder {
    pub model: BertModel,
    pub tokenizer: BertTokenizer,
}

impl BertEncoder {
    /// Load `dir/config.json`, `dir/model.safetensors` and `dir/tokenizer.json`.
    pub fn load(gpu: Arc<Gpu>, dir: &Path) -> Result<BertEncoder, BertError> {
        let config = BertConfig::from_file(&dir.join("config.json"))?;
        let tokenizer_path = dir.join("tokenizer.json");
        let tokenizer = BertTokenizer::from_file(&tokenizer_path)?;
        if tokenizer.vocab_size() > config.vocab_size {
            return Err(BertError::VocabMismatch {
                path: tokenizer_path,
                tokenizer: tokenizer.vocab_size(),
                config: config.vocab_size,
            });
        }
        let weights = BertWeights::load(&gpu, &config, &dir.join("model.safetensors"))?;
        let model = BertModel::new(gpu, config, weights)?;
        Ok(BertEncoder { model, tokenizer })
    }

    pub fn hidden_size(&self) -> usize {
        self.model.config.hidden_size
    }

    /// Token ids of `text`, refused when longer than the model's context.
    pub fn tokenize(&self, text: &str) -> Result<Vec<u32>, BertError> {
        let ids = self.tokenizer.encode(text)?;
        let max = self.model.config.max_position_embeddings;
        if ids.len() > max {
            return Err(BertError::PhraseTooLong {
                phrase: text.to_string(),
                tokens: ids.len(),
                max,
            });
        }
        Ok(ids)
    }

    /// Token features and sentence embeddings of every text, in one batched forward.
    pub fn encode(&self, texts: &[&str]) -> Result<BertOutput, BertError> {
        let ids = self.tokenize_all(texts)?;
        self.model.forward(&ids, true)
    }

    /// The L2-normalised sentence embeddings only (nothing else is read back).
    pub fn embed(&self, texts: &[&str]) -> Result<Vec<Vec<f32>>, BertError> {
        let ids = self.tokenize_all(texts)?;
        Ok(self.model.forward(&ids, false)?.embeddings)
    }

    fn tokenize_all(&self, texts: &[&str]) -> Result<Vec<Vec<u32>>, BertError> {
        texts.iter().map(|t| self.tokenize(t)).collect()
    }
}
