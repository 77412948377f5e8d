//! Which instances a run may train on. The public seen splits share 168 instances with
//! map2seq_unseen dev and 428 of their routes touch unseen-area panoramas, so training on them
//! as they are would leak the evaluation. Kept: routes wholly in the seen area (`nodes.txt`'s
//! partition column) whose ids are in none of the data dir's unseen splits.
use std::collections::HashSet;
use std::path::Path;

use crate::nav::dataset::dataset_dir;
use crate::nav::{Dataset, DatasetName, Instance, NavError, NavResult, Scenario, StreetGraph};

/// The instances kept for training and what was dropped, counted before any `--limit`.
pub struct TrainingSet {
    pub graph: StreetGraph,
    pub name: DatasetName,
    pub scenario: Scenario,
    /// The splits read, comma-joined.
    pub splits: String,
    pub kept: Vec<Instance>,
    pub read: usize,
    pub dropped_unseen_panorama: usize,
    pub dropped_in_unseen_split: usize,
    pub dropped_duplicate: usize,
}

impl TrainingSet {
    /// One line for the log: how many were read, kept and dropped, and why.
    pub fn summary(&self) -> String {
        format!(
            "{} instances read from {} {} ({}): kept {}, dropped {} whose route touches an unseen-area panorama, {} whose id is in an unseen split, {} repeated ids",
            self.read,
            self.name,
            self.scenario,
            self.splits,
            self.kept.len(),
            self.dropped_unseen_panorama,
            self.dropped_in_unseen_split,
            self.dropped_duplicate
        )
    }
}

/// Ids of every split file in `<data_dir>/<dataset>_unseen/data/` (none when the folder is
/// absent: a data dir with no unseen scenario has nothing to leak into).
pub fn unseen_split_ids(data_dir: &Path, name: DatasetName) -> NavResult<HashSet<String>> {
    Ok(unseen_instances(data_dir, name)?
        .into_iter()
        .map(|i| i.id)
        .collect())
}

/// Every instance of every split file in `<data_dir>/<dataset>_unseen/data/`, split files in
/// name order (none when the folder is absent).
pub fn unseen_instances(data_dir: &Path, name: DatasetName) -> NavResult<Vec<Instance>> {
    let dir = dataset_dir(data_dir, name, Scenario::Unseen);
    let mut out = Vec::new();
    if !dir.is_dir() {
        return Ok(out);
    }
    let data = dir.join("data");
    let entries = std::fs::read_dir(&data).map_err(|source| NavError::Io {
        path: data.clone(),
        source,
    })?;
    let mut splits: Vec<String> = entries
        .filter_map(|e| e.ok())
        .filter_map(|e| {
            e.file_name()
                .to_str()?
                .strip_suffix(".json")
                .map(String::from)
        })
        .collect();
    splits.sort();
    for split in splits {
        out.extend(Dataset::load(data_dir, name, Scenario::Unseen, &split)?.instances);
    }
    Ok(out)
}

/// The leak-free instances of `splits` (in order, first occurrence of an id kept).
pub fn leak_free_instances(
    data_dir: &Path,
    name: DatasetName,
    scenario: Scenario,
    splits: &[String],
) -> NavResult<TrainingSet> {
    let forbidden = unseen_split_ids(data_dir, name)?;
    let mut seen_ids = HashSet::new();
    let mut out: Option<TrainingSet> = None;
    for split in splits {
        let Dataset {
            graph, instances, ..
        } = Dataset::load(data_dir, name, scenario, split)?;
        let set = out.get_or_insert_with(|| TrainingSet {
            graph,
            name,
            scenario,
            splits: splits.join(","),
            kept: Vec::new(),
            read: 0,
            dropped_unseen_panorama: 0,
            dropped_in_unseen_split: 0,
            dropped_duplicate: 0,
        });
        for inst in instances {
            set.read += 1;
            if inst
                .route
                .iter()
                .any(|&p| set.graph.panorama(p).partition == "unseen")
            {
                set.dropped_unseen_panorama += 1;
            } else if forbidden.contains(&inst.id) {
                set.dropped_in_unseen_split += 1;
            } else if !seen_ids.insert(inst.id.clone()) {
                set.dropped_duplicate += 1;
            } else {
                set.kept.push(inst);
            }
        }
    }
    out.ok_or_else(|| NavError::MissingSplit {
        split: String::new(),
        path: dataset_dir(data_dir, name, scenario),
        present: "no split was named".into(),
    })
}
