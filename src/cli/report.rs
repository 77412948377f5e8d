//! `navagent-gpu report`: the HTML run report of a trajectories file (a run's, merged shards,
//! or an `eval` input), and the report `run` writes beside its trajectories.
use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::Context;
use navagent_gpu::nav::report::{self, ReportOptions};
use navagent_gpu::nav::{Dataset, DatasetName, NavError};

#[derive(clap::Args)]
pub struct ReportArgs {
    #[command(flatten)]
    pub source: super::eval::SplitArgs,
    /// JSON Lines of {"id", "actions": [...]} or {"id", "path": [...]}, as `run`, `merge` and
    /// `eval` read them; the decision records `run` adds are shown when present.
    #[arg(long)]
    pub trajectories: PathBuf,
    /// The HTML file to write; beside the trajectories when left out (see `run`'s name).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Landmark phrases to mark in the instructions (VELMA format); by default
    /// DATA_DIR/landmarks/DATASET/5shot_unfiltered.json when it exists.
    #[arg(long)]
    pub landmarks: Option<PathBuf>,
}

pub fn report(args: &ReportArgs) -> anyhow::Result<()> {
    let dataset = args.source.load()?;
    let landmarks = landmark_phrases(
        args.source.data_dir.as_deref(),
        args.source.dataset,
        args.landmarks.as_deref(),
    )?;
    let out = args
        .out
        .clone()
        .unwrap_or_else(|| report_path_beside(&args.trajectories));
    let written = write_report(&dataset, &args.trajectories, landmarks, &out);
    match written {
        Err(e) if args.source.data_dir.is_none() && names_unknown_instance(&e) => Err(e.context(
            "the embedded sample holds only the first instances of each split (30 Map2seq, 10 \
             Touchdown); give --data-dir for the file's whole split",
        )),
        other => other,
    }
}

fn names_unknown_instance(e: &anyhow::Error) -> bool {
    e.chain().any(|c| {
        matches!(
            c.downcast_ref::<NavError>(),
            Some(NavError::UnknownInstance { .. })
        )
    })
}

/// Where `run` puts the report of `trajectories`: `report.html` beside the default
/// `trajectories.jsonl`, else `<name>.report.html` beside it, so the shards of one run in one
/// folder each keep their own.
pub fn report_path_beside(trajectories: &Path) -> PathBuf {
    let stem = trajectories
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    let name = if stem == "trajectories" || stem.is_empty() {
        "report.html".to_string()
    } else {
        format!("{stem}.report.html")
    };
    trajectories.with_file_name(name)
}

/// The landmark phrases to mark: `explicit` when given (an unreadable file is an error), else
/// the data folder's VELMA list for the dataset when there is one, else none.
pub fn landmark_phrases(
    data_dir: Option<&Path>,
    dataset: DatasetName,
    explicit: Option<&Path>,
) -> anyhow::Result<HashMap<String, Vec<String>>> {
    let path = match explicit {
        Some(p) => p.to_path_buf(),
        None => match data_dir.map(|d| {
            d.join("landmarks")
                .join(dataset.as_str())
                .join("5shot_unfiltered.json")
        }) {
            Some(p) if p.is_file() => p,
            _ => return Ok(HashMap::new()),
        },
    };
    navagent_gpu::agent::landmarks::read_landmarks(&path)
        .with_context(|| format!("reading the landmark phrases {}", path.display()))
}

/// Reads `trajectories`, renders the report and writes it to `out`; prints where.
pub fn write_report(
    dataset: &Dataset,
    trajectories: &Path,
    landmarks: HashMap<String, Vec<String>>,
    out: &Path,
) -> anyhow::Result<()> {
    let episodes = report::read_trajectories(dataset, trajectories)
        .with_context(|| format!("reading trajectories {}", trajectories.display()))?;
    let options = ReportOptions {
        title: format!(
            "{} on {}",
            trajectories
                .file_name()
                .map_or("trajectories".into(), |n| n.to_string_lossy()),
            dataset.label()
        ),
        landmarks,
    };
    report::write_report(dataset, &episodes, &options, out)
        .with_context(|| format!("writing the report {}", out.display()))?;
    println!("report: {} ({} episodes)", out.display(), episodes.len());
    Ok(())
}
