//! The run report: one self-contained HTML file (inline CSS, JS and SVG; nothing fetched) that
//! shows a trajectories file against its split. It holds the aggregate metrics (as `eval`
//! computes them), a breakdown of the episodes by [`failure::Outcome`] (each a filter), a table
//! of episodes sortable by metric, and per episode, drawn when it is opened: the street graph
//! around it with the gold and agent paths, the instruction with its landmark phrases marked,
//! and each step's decision (the observation the agent was shown, its choice, its most likely
//! options) when the file recorded them.
//!
//! The page embeds compact data, not drawings: one table of the panoramas near any episode
//! (metres, shared by all episodes) and their links, and per episode its paths as indices into
//! that table, so 800 episodes stay a few MB and the page draws only what is opened.
pub mod data;
pub mod failure;

use std::collections::HashMap;
use std::path::Path;

use super::action::Action;
use super::agent::DecisionRecord;
use super::dataset::Dataset;
use super::episode::replay;
use super::error::{io_err, NavError, NavResult};
use super::graph::PanoIdx;
use super::metrics::InstanceMetrics;
use super::output::{parse_decisions, write_atomic};
use super::predictions::{evaluate_predictions, parse_predictions, Prediction};
pub use failure::{classify, Outcome};

/// One episode of a trajectories file, scored and classified.
#[derive(Clone, Debug)]
pub struct ReportEpisode {
    /// Position of the instance in the split.
    pub position: usize,
    pub id: String,
    /// The panorama path (replayed from the actions when the line has them, as `eval` does).
    pub path: Vec<PanoIdx>,
    /// The agent's actions, when the line has them (an `eval` input may hold only a path).
    pub actions: Option<Vec<Action>>,
    /// Ended by stop: the line's `"stopped"`, else the replay's; a path-only line counts as
    /// stopped (nothing says otherwise).
    pub stopped: bool,
    pub metrics: InstanceMetrics,
    /// The decisions the agent recorded, when the file has them.
    pub decisions: Option<Vec<DecisionRecord>>,
    pub outcome: Outcome,
}

/// What the page says about where the file came from.
#[derive(Clone, Debug, Default)]
pub struct ReportOptions {
    /// The page's heading, e.g. the trajectories file's name.
    pub title: String,
    /// Landmark phrases per instance id, marked in the instructions (none: nothing marked).
    pub landmarks: HashMap<String, Vec<String>>,
}

/// Reads a trajectories file (a run's, merged shards, or an `eval` input) for a report.
pub fn read_trajectories(dataset: &Dataset, path: &Path) -> NavResult<Vec<ReportEpisode>> {
    let text = std::fs::read_to_string(path).map_err(io_err(path))?;
    episodes_from_text(dataset, &path.display().to_string(), &text)
}

/// [`read_trajectories`] on the text of `file`.
pub fn episodes_from_text(
    dataset: &Dataset,
    file: &str,
    text: &str,
) -> NavResult<Vec<ReportEpisode>> {
    let preds = parse_predictions(dataset, file, text)?;
    if preds.is_empty() {
        return Err(NavError::Empty {
            file: file.to_string(),
            what: "trajectories",
            fix: "expected one JSON line per episode, as `run --out` or `merge` writes them",
        });
    }
    let scored = evaluate_predictions(dataset, &preds)?;
    let lines: Vec<&str> = text.lines().collect();
    let mut out = Vec::with_capacity(preds.len());
    for (p, (position, path, metrics)) in preds.iter().zip(scored) {
        // parse_predictions has read this line as JSON already.
        let value: serde_json::Value =
            serde_json::from_str(lines[p.line - 1]).expect("a parsed line is JSON");
        let decisions = parse_decisions(&value).map_err(|why| NavError::Malformed {
            file: file.to_string(),
            line: p.line,
            why,
            expected: "\"decisions\" as `run` writes them: [{\"step\", \"observation\", \
                       \"chosen\", \"top\": [[token, probability], ...]}, ...]",
        })?;
        let instance = &dataset.instances[position];
        let actions = match &p.prediction {
            Prediction::Actions(a) => Some(a.clone()),
            Prediction::Path(_) => None,
        };
        let stopped = match (value.get("stopped").and_then(|s| s.as_bool()), &actions) {
            (Some(s), _) => s,
            (None, Some(a)) => replay(&dataset.graph, instance, dataset.name, a).stopped(),
            (None, None) => true,
        };
        let outcome = classify(&dataset.graph, instance, &path, stopped);
        out.push(ReportEpisode {
            position,
            id: instance.id.clone(),
            path,
            actions,
            stopped,
            metrics,
            decisions,
            outcome,
        });
    }
    out.sort_by_key(|e| e.position);
    Ok(out)
}

const PAGE_CSS: &str = include_str!("page.css");
const PAGE_JS: &str = include_str!("page.js");

/// The whole page.
pub fn render_html(
    dataset: &Dataset,
    episodes: &[ReportEpisode],
    options: &ReportOptions,
) -> String {
    let data = data::report_data(dataset, episodes, options);
    // Inside <script>, "</script" would end the element and "<!--" can change how it is
    // parsed; JSON has '<' only inside strings, where "\u003c" is the same character.
    let json = data.to_string().replace('<', "\\u003c");
    let title = html_escape(&options.title);
    format!(
        "<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n\
         <title>{title}</title>\n<style>\n{PAGE_CSS}</style>\n</head>\n<body>\n\
         <header><h1>{title}</h1><p id=\"subtitle\"></p></header>\n\
         <section id=\"aggregate\"></section>\n<section id=\"breakdown\"></section>\n\
         <main><section id=\"episodes\"></section><section id=\"detail\"></section></main>\n\
         <script type=\"application/json\" id=\"report-data\">{json}</script>\n\
         <script>\n{PAGE_JS}</script>\n</body>\n</html>\n"
    )
}

/// Renders and writes the page through a temporary file (see [`write_atomic`]).
pub fn write_report(
    dataset: &Dataset,
    episodes: &[ReportEpisode],
    options: &ReportOptions,
    out: &Path,
) -> NavResult<()> {
    write_atomic(out, render_html(dataset, episodes, options).as_bytes())
}

fn html_escape(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}
