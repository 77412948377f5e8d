//! Writers for trajectories (JSON Lines), per-instance scores and aggregate metrics (JSON):
//! whole files through a temporary file and a rename, trajectories one flushed line per
//! finished episode; and the reader of a trajectories file that a run resumes.
use std::io::Write;
use std::path::{Path, PathBuf};

use serde_json::json;

use super::action::Action;
use super::agent::DecisionRecord;
use super::dataset::Dataset;
use super::error::{io_err, NavError, NavResult};
use super::graph::PanoIdx;
use super::metrics::{AggregateMetrics, InstanceMetrics};
use super::predictions::{evaluate_predictions, parse_predictions};
use super::scheduler::EpisodeResult;

fn panoids(dataset: &Dataset, path: &[PanoIdx]) -> Vec<String> {
    path.iter()
        .map(|&p| dataset.graph.panoid(p).to_string())
        .collect()
}

/// `{"id", "actions", "path", "stopped", "tc", "spd", "kpa", "ndtw", "sed"}` per line, plus
/// `"decisions"` when the agent recorded them (see [`decision_json`]).
pub fn trajectory_line(dataset: &Dataset, r: &EpisodeResult) -> serde_json::Value {
    let m = &r.metrics;
    let mut line = json!({
        "id": r.id,
        "actions": r.actions.iter().map(|a| a.as_str()).collect::<Vec<_>>(),
        "path": panoids(dataset, &r.path),
        "stopped": r.stopped,
        "tc": m.tc, "spd": m.spd, "kpa": m.kpa, "ndtw": m.ndtw, "sed": m.sed,
    });
    if !r.decisions.is_empty() {
        line["decisions"] = r.decisions.iter().map(decision_json).collect();
    }
    line
}

/// One recorded decision: `{"step", "observation": [line, ...], "chosen": action,
/// "top": [[token, probability], ...]}` (probabilities rounded to 4 decimals: the report shows
/// percentages, and 800 episodes stay a few MB).
pub fn decision_json(d: &DecisionRecord) -> serde_json::Value {
    json!({
        "step": d.step,
        "observation": d.observation,
        "chosen": d.chosen.as_str(),
        "top": d.candidates.iter()
            .map(|(t, p)| json!([t, (*p as f64 * 1e4).round() / 1e4]))
            .collect::<Vec<_>>(),
    })
}

/// The `"decisions"` of a trajectories line, read back; None when the line has none (older
/// files, agents that keep no record, `eval` inputs) or when they are not in
/// [`decision_json`]'s shape, which `what` then says.
pub fn parse_decisions(line: &serde_json::Value) -> Result<Option<Vec<DecisionRecord>>, String> {
    let Some(list) = line.get("decisions") else {
        return Ok(None);
    };
    let list = list.as_array().ok_or("\"decisions\" is not an array")?;
    let mut out = Vec::with_capacity(list.len());
    for (i, d) in list.iter().enumerate() {
        let bad = |what: &str| format!("decisions[{i}]: {what}");
        let step = d
            .get("step")
            .and_then(|v| v.as_u64())
            .ok_or_else(|| bad("no \"step\" number"))?;
        let chosen = d
            .get("chosen")
            .and_then(|v| v.as_str())
            .ok_or_else(|| bad("no \"chosen\" action"))?;
        let observation = match d.get("observation") {
            None => Vec::new(),
            Some(v) => v
                .as_array()
                .ok_or_else(|| bad("\"observation\" is not an array"))?
                .iter()
                .map(|l| {
                    l.as_str()
                        .map(String::from)
                        .ok_or_else(|| bad("an observation line is not text"))
                })
                .collect::<Result<_, _>>()?,
        };
        let mut candidates = Vec::new();
        for c in d
            .get("top")
            .and_then(|v| v.as_array())
            .into_iter()
            .flatten()
        {
            match (
                c.get(0).and_then(|t| t.as_str()),
                c.get(1).and_then(|p| p.as_f64()),
            ) {
                (Some(t), Some(p)) => candidates.push((t.to_string(), p as f32)),
                _ => return Err(bad("a \"top\" entry is not [token, probability]")),
            }
        }
        out.push(DecisionRecord {
            step: step as usize,
            observation,
            chosen: Action::parse(chosen),
            candidates,
        });
    }
    Ok(Some(out))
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

/// Writes `bytes` to `path` through a temporary file beside it, synced and then renamed over
/// it: a crash, a kill or a full disk leaves either the old file whole or the new one, never a
/// mix (a rewrite in place could leave neither).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> NavResult<()> {
    let err = |e: std::io::Error| NavError::Output {
        path: path.to_path_buf(),
        why: e.to_string(),
    };
    let name = path.file_name().ok_or_else(|| NavError::Output {
        path: path.to_path_buf(),
        why: "not a file name".into(),
    })?;
    let tmp = path.with_file_name(format!(
        ".{}.tmp-{}",
        name.to_string_lossy(),
        std::process::id()
    ));
    let written = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if let Err(e) = written {
        std::fs::remove_file(&tmp).ok();
        return Err(err(e));
    }
    Ok(())
}

pub fn write_json_lines(
    path: &Path,
    lines: impl IntoIterator<Item = serde_json::Value>,
) -> NavResult<()> {
    let mut text = String::new();
    for l in lines {
        text.push_str(&l.to_string());
        text.push('\n');
    }
    write_atomic(path, text.as_bytes())
}

pub fn write_json(path: &Path, value: &serde_json::Value) -> NavResult<()> {
    let text = serde_json::to_string_pretty(value).expect("json values serialise");
    write_atomic(path, (text + "\n").as_bytes())
}

/// A trajectories file that grows by one flushed line per finished episode, so a killed run
/// leaves every episode that ended for `--resume`.
pub struct TrajectoryWriter {
    path: PathBuf,
    file: std::fs::File,
}

impl TrajectoryWriter {
    /// Opens `path` for appending (creating it and its folders), leaving what it holds as it
    /// is: a run calls this before any work, so an unwritable `--out` stops it at once.
    pub fn open(path: &Path) -> NavResult<Self> {
        let fail = |why: String| NavError::Output {
            path: path.to_path_buf(),
            why,
        };
        if path.is_dir() {
            return Err(fail(
                "it is a folder; give a file name such as DIR/trajectories.jsonl".into(),
            ));
        }
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(|e| {
                fail(format!(
                    "cannot create its folder {} ({e}); choose another --out",
                    dir.display()
                ))
            })?;
        }
        let file = std::fs::OpenOptions::new()
            .append(true)
            .create(true)
            .open(path)
            .map_err(|e| fail(format!("{e}; choose a writable --out")))?;
        Ok(Self {
            path: path.to_path_buf(),
            file,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Empties the file (a fresh run over an old file).
    pub fn truncate(&mut self) -> NavResult<()> {
        self.file.set_len(0).map_err(|e| NavError::Output {
            path: self.path.clone(),
            why: e.to_string(),
        })
    }

    /// Appends one line and its newline in a single write, handed to the OS at once.
    pub fn append(&mut self, line: &str) -> NavResult<()> {
        let mut bytes = Vec::with_capacity(line.len() + 1);
        bytes.extend_from_slice(line.as_bytes());
        bytes.push(b'\n');
        self.file
            .write_all(&bytes)
            .and_then(|()| self.file.flush())
            .map_err(|e| NavError::Output {
                path: self.path.clone(),
                why: e.to_string(),
            })
    }
}

/// One finished episode's line of a trajectories file.
#[derive(Clone, Debug)]
pub struct KeptLine {
    /// Position of the instance in the split.
    pub position: usize,
    /// Line number in the file (from 1).
    pub line: usize,
    /// The line exactly as it is in the file, without its newline.
    pub text: String,
}

/// The finished episodes of a trajectories file, for `run --resume` and `merge`.
#[derive(Default)]
pub struct KeptEpisodes {
    /// In file order.
    pub lines: Vec<KeptLine>,
    /// Their scores, recomputed from the lines as `eval` does.
    pub metrics: Vec<InstanceMetrics>,
    /// Bytes of a last line cut off by a kill while it was written (0 when none); that
    /// episode had not been saved and runs again.
    pub torn_bytes: usize,
}

/// Reads a trajectories file to resume. A last line without its newline that is not valid
/// JSON is the episode a kill interrupted while it was written: it is left out (and counted);
/// anything else malformed is an error naming the line.
pub fn read_kept(dataset: &Dataset, path: &Path) -> NavResult<KeptEpisodes> {
    let text = std::fs::read_to_string(path).map_err(io_err(path))?;
    let (good, torn_bytes) = match text.rfind('\n') {
        _ if text.ends_with('\n') || text.is_empty() => (text.as_str(), 0),
        cut => {
            let start = cut.map_or(0, |i| i + 1);
            let tail = &text[start..];
            if tail.trim().is_empty() || serde_json::from_str::<serde_json::Value>(tail).is_ok() {
                (text.as_str(), 0)
            } else {
                (&text[..start], tail.len())
            }
        }
    };
    let preds = parse_predictions(dataset, &path.display().to_string(), good)?;
    let scored = evaluate_predictions(dataset, &preds)?;
    // Split on \n only, so a line keeps every byte it had (a \r included).
    let raw: Vec<&str> = good.split('\n').collect();
    Ok(KeptEpisodes {
        lines: preds
            .iter()
            .map(|p| KeptLine {
                position: p.episode,
                line: p.line,
                text: raw[p.line - 1].to_string(),
            })
            .collect(),
        metrics: scored.into_iter().map(|s| s.2).collect(),
        torn_bytes,
    })
}
