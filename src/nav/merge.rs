//! Joining the trajectories files of one sharded run (`navagent-gpu merge`): every part must
//! come from the same split, agent, model and weights (their `FILE.meta.json` records), the
//! shards must all be there once, and every instance the run covers must appear exactly once.
//! Everything is checked before anything is written; the merged lines are the parts' lines
//! byte for byte, in split order.
use std::collections::HashMap;
use std::path::{Path, PathBuf};

use super::dataset::Dataset;
use super::error::NavError;
use super::output::{read_kept, KeptEpisodes};
use super::shard::{covered_positions, meta_path, RunMeta, Shard};

#[derive(Debug, thiserror::Error)]
pub enum MergeError {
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
    Differs {
        first: PathBuf,
        part: PathBuf,
        what: String,
    },
    #[error("{a} and {b} are both shard {shard}; name each shard's file once")]
    SameShard {
        shard: Shard,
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
    #[error(transparent)]
    Read(#[from] NavError),
    #[error(
        "{part} ends in a line cut off while it was written: shard {shard} was interrupted; \
         finish it with `navagent-gpu run --shard {shard} --resume --out {part}` (same flags)"
    )]
    Torn { part: PathBuf, shard: Shard },
    #[error("instance {id} appears twice: {a} line {a_line} and {b} line {b_line}")]
    Duplicate {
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
    Missing {
        count: usize,
        label: String,
        ids: String,
    },
}

/// A part to merge: its path and its sidecar record.
pub struct Part {
    pub path: PathBuf,
    pub meta: RunMeta,
}

/// Reads each part's record and checks they are the shards of one run, all there once.
/// Returns the parts ordered by shard index and the record of the merged file.
pub fn read_parts(out: &Path, paths: &[PathBuf]) -> Result<(Vec<Part>, RunMeta), MergeError> {
    if paths.is_empty() {
        return Err(MergeError::NoParts);
    }
    let same_file = |a: &Path, b: &Path| match (a.canonicalize(), b.canonicalize()) {
        (Ok(a), Ok(b)) => a == b,
        _ => a == b,
    };
    if paths.iter().any(|p| same_file(p, out)) {
        return Err(MergeError::OutIsPart { out: out.into() });
    }
    let mut parts = Vec::with_capacity(paths.len());
    for p in paths {
        let meta = RunMeta::read(p)?.ok_or_else(|| MergeError::NoMeta {
            part: p.clone(),
            meta: meta_path(p),
        })?;
        if meta.shard.is_none() {
            return Err(MergeError::NotAShard { part: p.clone() });
        }
        parts.push(Part {
            path: p.clone(),
            meta,
        });
    }
    let first = &parts[0];
    let count = first.meta.shard.map_or(1, |s| s.count);
    let mut by_index: HashMap<usize, &Path> = HashMap::new();
    for part in &parts {
        let differs = |what: String| MergeError::Differs {
            first: first.path.clone(),
            part: part.path.clone(),
            what,
        };
        if let Some(what) = first.meta.difference(&part.meta) {
            return Err(differs(what));
        }
        if part.meta.limit != first.meta.limit {
            return Err(differs(format!(
                "--limit {:?} vs {:?}",
                first.meta.limit, part.meta.limit
            )));
        }
        let shard = part.meta.shard.expect("checked above");
        if shard.count != count {
            return Err(differs(format!("--shard K/{count} vs {shard}")));
        }
        if let Some(a) = by_index.insert(shard.index, &part.path) {
            return Err(MergeError::SameShard {
                shard,
                a: a.into(),
                b: part.path.clone(),
            });
        }
    }
    let missing: Vec<String> = (0..count)
        .filter(|k| !by_index.contains_key(k))
        .map(|k| format!("{k}/{count}"))
        .collect();
    if !missing.is_empty() {
        let mut present: Vec<usize> = by_index.keys().copied().collect();
        present.sort();
        return Err(MergeError::MissingShards {
            missing: if missing.len() == 1 {
                format!("{} is", missing[0])
            } else {
                format!("{} are", missing.join(", "))
            },
            present: present
                .iter()
                .map(|k| k.to_string())
                .collect::<Vec<_>>()
                .join(", "),
            count,
        });
    }
    let mut merged = first.meta.clone();
    merged.shard = None;
    drop(by_index);
    parts.sort_by_key(|p| p.meta.shard.map(|s| s.index));
    Ok((parts, merged))
}

/// Joins the parts' lines over `dataset` (the split they ran on): (position, line) in split
/// order, each line byte for byte as in its part.
pub fn merge_lines(dataset: &Dataset, parts: &[Part]) -> Result<Vec<(usize, String)>, MergeError> {
    let meta = &parts[0].meta;
    let here = RunMeta::for_split(dataset, None);
    if here.split_instances != meta.split_instances || here.split_digest != meta.split_digest {
        return Err(MergeError::OtherData {
            label: dataset.label(),
            want: meta.split_instances,
            want_digest: short(&meta.split_digest),
            got: here.split_instances,
            got_digest: short(&here.split_digest),
        });
    }
    let read: Vec<KeptEpisodes> = parts
        .iter()
        .map(|p| read_kept(dataset, &p.path))
        .collect::<Result<_, _>>()?;
    // Where each instance was found: (part, line in its file).
    let mut found: HashMap<usize, (usize, usize)> = HashMap::new();
    for (k, (part, kept)) in parts.iter().zip(&read).enumerate() {
        let shard = part.meta.shard.expect("read_parts keeps shards only");
        if kept.torn_bytes > 0 {
            return Err(MergeError::Torn {
                part: part.path.clone(),
                shard,
            });
        }
        for kl in &kept.lines {
            let (pos, line) = (kl.position, kl.line);
            if let Some((a, a_line)) = found.insert(pos, (k, line)) {
                return Err(MergeError::Duplicate {
                    id: dataset.instances[pos].id.clone(),
                    a: parts[a].path.clone(),
                    a_line,
                    b: part.path.clone(),
                    b_line: line,
                });
            }
            let why = if meta.limit.is_some_and(|n| pos >= n) {
                Some(format!(
                    "beyond the run's --limit {}",
                    meta.limit.unwrap_or(0)
                ))
            } else if !shard.holds(pos) {
                Some(format!(
                    "in shard {}/{}, not {shard}",
                    pos % shard.count,
                    shard.count
                ))
            } else {
                None
            };
            if let Some(why) = why {
                return Err(MergeError::NotCovered {
                    part: part.path.clone(),
                    line,
                    id: dataset.instances[pos].id.clone(),
                    number: pos + 1,
                    why,
                });
            }
        }
    }
    let covered = covered_positions(dataset.instances.len(), meta.limit, None);
    let missing: Vec<usize> = covered
        .iter()
        .copied()
        .filter(|p| !found.contains_key(p))
        .collect();
    if !missing.is_empty() {
        const SHOWN: usize = 8;
        let count = parts.len();
        let mut ids: Vec<String> = missing
            .iter()
            .take(SHOWN)
            .map(|&p| {
                let k = p % count;
                format!(
                    "{} (shard {k}/{count}, {})",
                    dataset.instances[p].id,
                    parts[k].path.display()
                )
            })
            .collect();
        if missing.len() > SHOWN {
            ids.push(format!("and {} more", missing.len() - SHOWN));
        }
        return Err(MergeError::Missing {
            count: missing.len(),
            label: dataset.label(),
            ids: ids.join(", "),
        });
    }
    let mut lines: Vec<(usize, String)> = read
        .into_iter()
        .flat_map(|k| k.lines)
        .map(|l| (l.position, l.text))
        .collect();
    lines.sort_by_key(|(p, _)| *p);
    Ok(lines)
}

fn short(digest: &str) -> String {
    digest.chars().take(12).collect()
}
