//! The one error type of the navigation layer (datasets, graph, navigator, writers, the merge
//! of sharded runs): every variant names the file, line, panorama or instance id that was
//! wrong, and how to fix it, so a user can fix the input without a debugger.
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

    // Joining the trajectories files of a sharded run (`navagent-gpu merge`, nav::merge).
    #[error("no parts to merge: name the shards' trajectories files after --out")]
    NoParts,
    #[error("{out} is also one of the parts: choose another --out, so no part is overwritten")]
    OutIsPart { out: PathBuf },
    #[error(
        "{part} has no {meta}, the record `navagent-gpu run` writes beside each trajectories file \
         (split, agent, model, shard); rerun that shard with the same flags and --resume to \
         write it (its finished episodes are kept)"
    )]
    NoMeta { part: PathBuf, meta: PathBuf },
    #[error("{part} was written without --shard; merge joins the shards of one sharded run")]
    NotAShard { part: PathBuf },
    #[error(
        "{part} does not belong with {first}: {what}; merge only the shards of one run (same \
         split, --limit, agent flags, model and weights)"
    )]
    PartDiffers {
        first: PathBuf,
        part: PathBuf,
        what: String,
    },
    #[error("{a} and {b} are both shard {shard}; name each shard's file once")]
    SameShard {
        shard: String,
        a: PathBuf,
        b: PathBuf,
    },
    #[error(
        "shard {missing} missing: the parts are shards {present} of {count}; run the missing \
         shards (`navagent-gpu run --shard K/{count} ...` with the same flags) and name every file"
    )]
    MissingShards {
        missing: String,
        present: String,
        count: usize,
    },
    #[error(
        "the parts were made on a split of {want} instances (ids digest {want_digest}), but \
         {label} here has {got} ({got_digest}); point --data-dir at the data the shards ran on"
    )]
    OtherData {
        label: String,
        want: usize,
        want_digest: String,
        got: usize,
        got_digest: String,
    },
    #[error(
        "{part} ends in a line cut off while it was written: shard {shard} was interrupted; \
         finish it with `navagent-gpu run --shard {shard} --resume --out {part}` (same flags)"
    )]
    TornPart { part: PathBuf, shard: String },
    #[error("instance {id} appears twice: {a} line {a_line} and {b} line {b_line}")]
    DuplicateAcrossParts {
        id: String,
        a: PathBuf,
        a_line: usize,
        b: PathBuf,
        b_line: usize,
    },
    #[error(
        "{part} line {line}: instance {id} is number {number} of the split, which is {why}; \
         was this file written by another run?"
    )]
    NotCovered {
        part: PathBuf,
        line: usize,
        id: String,
        number: usize,
        why: String,
    },
    #[error(
        "{count} instances of {label} have no trajectory: {ids}; finish those shards with \
         `navagent-gpu run --shard K/N --resume --out FILE` (same flags) and merge again"
    )]
    MissingTrajectories {
        count: usize,
        label: String,
        ids: String,
    },
}

pub type NavResult<T> = Result<T, NavError>;

pub(crate) fn io_err(path: &std::path::Path) -> impl FnOnce(std::io::Error) -> NavError + '_ {
    move |source| NavError::Io {
        path: path.to_path_buf(),
        source,
    }
}
