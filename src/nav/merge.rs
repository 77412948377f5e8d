//! Joining the trajectories files of one sharded run (`navagent-gpu merge`): every part must
//! come from the same split, agent, model and weights (their `FILE.meta.json` records), the
//! shards must all be there once, and every instance the run covers must appear exactly once.
//! Everything is checked before anything is written; the merged lines are the parts' lines
//! byte for byte, in split order.
use std::collections::HashMap;
use std::path::{Path, PathBuf};

use super::dataset::Dataset;
use super::error::{NavError, NavResult};
use super::output::{read_kept, KeptEpisodes};
use super::shard::{covered_positions, meta_path, RunMeta};

/// A part to merge: its path and its sidecar record.
pub struct Part {
    pub path: PathBuf,
    pub meta: RunMeta,
}

/// Reads each part's record and checks they are the shards of one run, all there once.
/// Returns the parts ordered by shard index and the record of the merged file.
pub fn read_parts(out: &Path, paths: &[PathBuf]) -> NavResult<(Vec<Part>, RunMeta)> {
    if paths.is_empty() {
        return Err(NavError::NoParts);
    }
    let same_file = |a: &Path, b: &Path| match (a.canonicalize(), b.canonicalize()) {
        (Ok(a), Ok(b)) => a == b,
        _ => a == b,
    };
    if paths.iter().any(|p| same_file(p, out)) {
        return Err(NavError::OutIsPart { out: out.into() });
    }
    let mut parts = Vec::with_capacity(paths.len());
    for p in paths {
        let meta = RunMeta::read(p)?.ok_or_else(|| NavError::NoMeta {
            part: p.clone(),
            meta: meta_path(p),
        })?;
        if meta.shard.is_none() {
            return Err(NavError::NotAShard { part: p.clone() });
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
        let differs = |what: String| NavError::PartDiffers {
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
            return Err(NavError::SameShard {
                shard: shard.to_string(),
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
        return Err(NavError::MissingShards {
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
pub fn merge_lines(dataset: &Dataset, parts: &[Part]) -> NavResult<Vec<(usize, String)>> {
    let meta = &parts[0].meta;
    let here = RunMeta::for_split(dataset, None);
    if here.split_instances != meta.split_instances || here.split_digest != meta.split_digest {
        return Err(NavError::OtherData {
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
            return Err(NavError::TornPart {
                part: part.path.clone(),
                shard: shard.to_string(),
            });
        }
        for kl in &kept.lines {
            let (pos, line) = (kl.position, kl.line);
            if let Some((a, a_line)) = found.insert(pos, (k, line)) {
                return Err(NavError::DuplicateAcrossParts {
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
                return Err(NavError::NotCovered {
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
        return Err(NavError::MissingTrajectories {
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
