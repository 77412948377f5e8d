//! The model layer's one error type: loaders, configs, tokenizers and networks (LLaMA, BERT,
//! EfficientNet, the recognizer, the topology-map encoder). Each names the file, tensor or
//! phrase that was wrong and, where there is one, the fix.
use std::path::{Path, PathBuf};

use crate::gpu::GpuError;

#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    #[error("reading {path}: {source}{hint}", hint = fetch_hint(path))]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },

    #[error(
        "cannot write {path}: {source} (does its folder exist, is it writable, is the disk full?)"
    )]
    Write {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },

    #[error(
        "{path}: file is truncated: {what} needs bytes up to {needed} but the file has {len}; \
         download it again{hint}",
        hint = fetch_hint(path)
    )]
    Truncated {
        path: PathBuf,
        what: String,
        needed: u64,
        len: u64,
    },

    #[error("{path}: not a valid {format} file: {message}")]
    Format {
        path: PathBuf,
        format: &'static str,
        message: String,
    },

    #[error("{path}: tensor {tensor:?} has dtype {dtype}, which this loader does not read (supported: {supported})")]
    UnknownDType {
        path: PathBuf,
        tensor: String,
        dtype: String,
        supported: &'static str,
    },

    #[error("{path}: architecture {arch:?} is not supported (supported: {supported})")]
    UnknownArchitecture {
        path: PathBuf,
        arch: String,
        supported: &'static str,
    },

    /// `fix` says what else was looked for and what the file probably is instead.
    #[error("{path}: missing tensor {tensor:?}; {fix}")]
    MissingTensor {
        path: PathBuf,
        tensor: String,
        fix: &'static str,
    },

    #[error(
        "{path}: tensor {tensor:?} has shape {got:?} but the config implies {want:?}; the \
         weights and the config disagree (are they from the same model?)"
    )]
    ShapeMismatch {
        path: PathBuf,
        tensor: String,
        got: Vec<usize>,
        want: Vec<usize>,
    },

    #[error("{path}: missing or invalid metadata {key:?}: {message}")]
    Metadata {
        path: PathBuf,
        key: String,
        message: String,
    },

    #[error("tokenizer: {0}")]
    Tokenizer(String),

    #[error(
        "{path}: the tokenizer has {tokenizer} tokens but the config says vocab_size = \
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

    #[error("{0}")]
    Invalid(String),

    #[error(transparent)]
    Gpu(#[from] GpuError),
}

pub type ModelResult<T> = Result<T, ModelError>;

pub(crate) fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> ModelError + '_ {
    move |source| ModelError::Io {
        path: path.to_path_buf(),
        source,
    }
}

pub(crate) fn write_err(path: &Path) -> impl FnOnce(std::io::Error) -> ModelError + '_ {
    move |source| ModelError::Write {
        path: path.to_path_buf(),
        source,
    }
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

/// The script that fetches a file of the weights cache again, for paths inside it.
fn fetch_hint(path: &Path) -> &'static str {
    let p = path.to_string_lossy().to_lowercase();
    if p.contains("minilm") {
        " (weights/fetch_minilm.sh fetches all-MiniLM-L6-v2)"
    } else if p.contains("smollm") {
        " (weights/fetch_smollm2.sh fetches SmolLM2)"
    } else if p.contains("efficientnet") {
        " (weights/fetch_efficientnet.sh fetches EfficientNet-Lite0)"
    } else {
        ""
    }
}
