//! The one error type of the navigation layer: every variant names the file, line, panorama
//! or instance id that was wrong, so a user can fix the input without a debugger.
use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum NavError {
    #[error("cannot read {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{file}:{line}: malformed line ({why}); expected {expected}")]
    Malformed {
        file: String,
        line: usize,
        why: String,
        expected: &'static str,
    },
    #[error("{file}:{line}: unknown panorama id {panoid:?} ({context}); is this the graph of the same dataset?")]
    UnknownPanorama {
        file: String,
        line: usize,
        panoid: String,
        context: &'static str,
    },
    #[error("split {split:?} not found: {path} does not exist (splits present: {present})")]
    MissingSplit {
        split: String,
        path: PathBuf,
        present: String,
    },
    #[error("dataset folder {path} not found; --data-dir must hold <dataset>_<scenario>/graph and data folders")]
    MissingDataset { path: PathBuf },
    #[error("{file}:{line}: instance id {id} is not in the split {split}")]
    UnknownInstance {
        file: String,
        line: usize,
        id: String,
        split: String,
    },
    #[error("{file}:{line}: instance id {id} appears twice")]
    DuplicateInstance {
        file: String,
        line: usize,
        id: String,
    },
    #[error("{file}:{line}: route of instance {id} is empty")]
    EmptyRoute {
        file: String,
        line: usize,
        id: String,
    },
    #[error("{file}: no {what} ({fix})")]
    Empty {
        file: String,
        what: &'static str,
        fix: &'static str,
    },
    #[error("no path in the street graph from {from} to {to}")]
    Unreachable { from: String, to: String },
    #[error("agent {agent} returned {got} actions for a batch of {expected}")]
    BatchSize {
        agent: String,
        expected: usize,
        got: usize,
    },
    #[error("agent failed: {0}")]
    // No #[source]: the message already carries the cause, which anyhow would print twice.
    Agent(Box<dyn std::error::Error + Send + Sync>),
    #[error("synthetic episodes: {why} ({fix})")]
    Synthetic { why: String, fix: &'static str },
    #[error("cannot write {path}: {why}")]
    Output { path: PathBuf, why: String },
}

pub type NavResult<T> = Result<T, NavError>;

pub(crate) fn io_err(path: &std::path::Path) -> impl FnOnce(std::io::Error) -> NavError + '_ {
    move |source| NavError::Io {
        path: path.to_path_buf(),
        source,
    }
}
