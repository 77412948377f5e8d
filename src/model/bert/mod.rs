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
//! Errors are the model layer's [`ModelError`]: a missing or misshapen tensor, a truncated
//! file, a phrase longer than the context each name the file, tensor or phrase.
use std::path::{Path, PathBuf};
use std::sync::Arc;

use crate::gpu::Gpu;
use crate::model::error::{ModelError, ModelResult};

pub mod config;
pub mod encoder;
pub mod weights;

pub use config::BertConfig;
pub use encoder::{BertModel, BertOutput};
pub use weights::BertWeights;

/// The model's own tokenizer.json (WordPiece for BERT), with its truncation and padding
/// switched off: a too-long phrase is an error, never silently cut, and the encoder pads.
pub struct BertTokenizer {
    inner: tokenizers::Tokenizer,
    path: PathBuf,
}

impl BertTokenizer {
    pub fn from_file(path: &Path) -> ModelResult<BertTokenizer> {
        let err = |message: String| {
            ModelError::Tokenizer(format!("{}: cannot load: {message}", path.display()))
        };
        if !path.exists() {
            return Err(ModelError::Io {
                path: path.to_path_buf(),
                source: std::io::ErrorKind::NotFound.into(),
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
    pub fn encode(&self, text: &str) -> ModelResult<Vec<u32>> {
        let enc = self.inner.encode(text, true).map_err(|e| {
            ModelError::Tokenizer(format!("{}: encoding {text:?}: {e}", self.path.display()))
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
    pub fn load(gpu: Arc<Gpu>, dir: &Path) -> ModelResult<BertEncoder> {
        let config = BertConfig::from_file(&dir.join("config.json"))?;
        let tokenizer_path = dir.join("tokenizer.json");
        let tokenizer = BertTokenizer::from_file(&tokenizer_path)?;
        if tokenizer.vocab_size() > config.vocab_size {
            return Err(ModelError::VocabMismatch {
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
    pub fn tokenize(&self, text: &str) -> ModelResult<Vec<u32>> {
        let ids = self.tokenizer.encode(text)?;
        let max = self.model.config.max_position_embeddings;
        if ids.len() > max {
            return Err(ModelError::PhraseTooLong {
                phrase: text.to_string(),
                tokens: ids.len(),
                max,
            });
        }
        Ok(ids)
    }

    /// Token features and sentence embeddings of every text, in one batched forward.
    pub fn encode(&self, texts: &[&str]) -> ModelResult<BertOutput> {
        let ids = self.tokenize_all(texts)?;
        self.model.forward(&ids, true)
    }

    /// The L2-normalised sentence embeddings only (nothing else is read back).
    pub fn embed(&self, texts: &[&str]) -> ModelResult<Vec<Vec<f32>>> {
        let ids = self.tokenize_all(texts)?;
        Ok(self.model.forward(&ids, false)?.embeddings)
    }

    fn tokenize_all(&self, texts: &[&str]) -> ModelResult<Vec<Vec<u32>>> {
        texts.iter().map(|t| self.tokenize(t)).collect()
    }
}
