//! The model layer's one error type: loaders, configs, tokenizers and networks.
use std::path::PathBuf;

use crate::gpu::GpuError;

#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    #[error("reading {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },

    #[error("{path}: file is truncated: {what} needs bytes up to {needed} but the file has {len}; re-download it")]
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

    #[error("{path}: missing tensor {tensor:?}")]
    MissingTensor { path: PathBuf, tensor: String },

    #[error("{path}: tensor {tensor:?} has shape {got:?} but the config implies {want:?}")]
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

    #[error("{0}")]
    Invalid(String),

    #[error(transparent)]
    Gpu(#[from] GpuError),
}

pub type ModelResult<T> = Result<T, ModelError>;

pub(crate) fn io_err(path: &std::path::Path) -> impl FnOnce(std::io::Error) -> ModelError + '_ {
    move |source| ModelError::Io {
        path: path.to_path_buf(),
        source,
    }
}
