//! Writers for trajectories (JSON Lines), per-instance scores and aggregate metrics (JSON).
use std::io::Write;
use std::path::Path;

use serde_json::json;

use super::dataset::Dataset;
use super::error::{NavError, NavResult};
use super::graph::PanoIdx;
use super::metrics::{AggregateMetrics, InstanceMetrics};
use super::scheduler::EpisodeResult;

fn panoids(dataset: &Dataset, path: &[PanoIdx]) -> Vec<String> {
    path.iter()
        .map(|&p| dataset.graph.panoid(p).to_string())
        .collect()
}

/// `{"id", "actions", "path", "stopped", "tc", "spd", "kpa", "ndtw", "sed"}` per line.
pub fn trajectory_line(dataset: &Dataset, r: &EpisodeResult) -> serde_json::Value {
    let m = &r.metrics;
    json!({
        "id": r.id,
        "actions": r.actions.iter().map(|a| a.as_str()).collect::<Vec<_>>(),
        "path": panoids(dataset, &r.path),
        "stopped": r.stopped,
        "tc": m.tc, "spd": m.spd, "kpa": m.kpa, "ndtw": m.ndtw, "sed": m.sed,
    })
}

/// `eval`'s per-instance line: `{"id", "path", "tc", "spd", "kpa"}`.
pub fn score_line(
    dataset: &Dataset,
    episode: usize,
    path: &[PanoIdx],
    m: &InstanceMetrics,
) -> serde_json::Value {
    json!({
        "id": dataset.instances[episode].id,
        "path": panoids(dataset, path),
        "tc": m.tc, "spd": m.spd, "kpa": m.kpa,
    })
}

pub fn aggregate_json(dataset: &Dataset, agent: &str, a: &AggregateMetrics) -> serde_json::Value {
    json!({
        "dataset": dataset.name.as_str(),
        "scenario": dataset.scenario.as_str(),
        "split": dataset.split,
        "agent": agent,
        "episodes": a.episodes,
        "correct": a.correct,
        "tc": a.tc, "spd": a.spd, "kpa": a.kpa, "ndtw": a.ndtw, "sed": a.sed,
    })
}

pub fn write_json_lines(
    path: &Path,
    lines: impl IntoIterator<Item = serde_json::Value>,
) -> NavResult<()> {
    let err = |e: std::io::Error| NavError::Output {
        path: path.to_path_buf(),
        why: e.to_string(),
    };
    let mut f = std::io::BufWriter::new(std::fs::File::create(path).map_err(err)?);
    for l in lines {
        writeln!(f, "{l}").map_err(err)?;
    }
    f.flush().map_err(err)
}

pub fn write_json(path: &Path, value: &serde_json::Value) -> NavResult<()> {
    let text = serde_json::to_string_pretty(value).expect("json values serialise");
    std::fs::write(path, text + "\n").map_err(|e| NavError::Output {
        path: path.to_path_buf(),
        why: e.to_string(),
    })
}
