//! Predictions to score (`eval`): JSON Lines of `{"id": ..., "actions": [...]}` (the actions
//! the agent was asked for, replayed from the episode start; for Map2seq without the automatic
//! first forward) or `{"id": ..., "path": [panoid, ...]}`.
//!
//! Only what an agent could have walked is scored: a path starts at the instance's start and
//! each panorama follows the one before it along a link of the graph; every action word is
//! one of the actions (with `lenient`, unknown words are read as forward, as VELMA's agent
//! does, and counted).
use std::path::Path;

use super::action::Action;
use super::dataset::{json_id, Dataset};
use super::episode::replay;
use super::error::{io_err, NavError, NavResult};
use super::graph::PanoIdx;
use super::metrics::{evaluate_path, InstanceMetrics};

#[derive(Clone, Debug, PartialEq)]
pub enum Prediction {
    Actions(Vec<Action>),
    Path(Vec<PanoIdx>),
}

#[derive(Clone, Debug)]
pub struct PredictionLine {
    /// Position of the instance in the dataset.
    pub episode: usize,
    pub line: usize,
    pub prediction: Prediction,
    /// Action words that are no action, read as forward (only with [`ParseOptions::lenient`]).
    pub unknown_actions: usize,
}

/// How strictly predictions are read.
#[derive(Clone, Copy, Debug, Default)]
pub struct ParseOptions {
    /// Read an action word that is no action as forward (VELMA's agent does) instead of
    /// refusing the line.
    pub lenient: bool,
}

/// Strict: unknown action words are refused.
pub fn read_predictions(dataset: &Dataset, path: &Path) -> NavResult<Vec<PredictionLine>> {
    read_predictions_with(dataset, path, ParseOptions::default())
}

pub fn read_predictions_with(
    dataset: &Dataset,
    path: &Path,
    options: ParseOptions,
) -> NavResult<Vec<PredictionLine>> {
    let text = std::fs::read_to_string(path).map_err(io_err(path))?;
    let file = path.display().to_string();
    let lines = parse_predictions_with(dataset, &file, &text, options)?;
    if lines.is_empty() {
        // Scoring nothing would print TC 0.00 and exit 0.
        return Err(NavError::Empty {
            file,
            what: "predictions",
            fix: "expected one JSON line per episode, {\"id\", \"actions\"} or {\"id\", \"path\"}",
        });
    }
    Ok(lines)
}

/// Strict: unknown action words are refused.
pub fn parse_predictions(
    dataset: &Dataset,
    file: &str,
    text: &str,
) -> NavResult<Vec<PredictionLine>> {
    parse_predictions_with(dataset, file, text, ParseOptions::default())
}

/// The action a word names, None for a word that is no action (`Action::parse` reads those
/// as forward, so a word is known when it parses to something else or says forward).
fn known_action(word: &str) -> Option<Action> {
    let a = Action::parse(word);
    (a != Action::Forward || word.trim().eq_ignore_ascii_case("forward")).then_some(a)
}

/// Where `path` stops being a walk from `start`: (position, why).
fn first_unwalkable(
    dataset: &Dataset,
    start: PanoIdx,
    path: &[PanoIdx],
) -> Option<(usize, String)> {
    let g = &dataset.graph;
    if path[0] != start {
        return Some((
            0,
            format!(
                "is {}, but the episode starts at {}",
                g.panoid(path[0]),
                g.panoid(start)
            ),
        ));
    }
    path.windows(2)
        .position(|w| g.heading_to(w[0], w[1]).is_none())
        .map(|i| {
            (
                i + 1,
                format!(
                    "{} is not linked from {} (path[{i}]): no edge of the graph joins them",
                    g.panoid(path[i + 1]),
                    g.panoid(path[i])
                ),
            )
        })
}

pub fn parse_predictions_with(
    dataset: &Dataset,
    file: &str,
    text: &str,
    options: ParseOptions,
) -> NavResult<Vec<PredictionLine>> {
    let mut out = Vec::new();
    let mut seen = std::collections::HashSet::new();
    for (i, raw) in text.lines().enumerate() {
        let line = i + 1;
        if raw.trim().is_empty() {
            continue;
        }
        let bad = |why: String| NavError::Malformed {
            file: file.to_string(),
            line,
            why,
            expected: "{\"id\": ..., \"actions\": [...]} or {\"id\": ..., \"path\": [...]}",
        };
        let v: serde_json::Value =
            serde_json::from_str(raw).map_err(|e| bad(format!("invalid JSON: {e}")))?;
        let id = v
            .get("id")
            .and_then(json_id)
            .ok_or_else(|| bad("no \"id\"".into()))?;
        let episode = dataset
            .position(&id)
            .ok_or_else(|| NavError::UnknownInstance {
                file: file.to_string(),
                line,
                id: id.clone(),
                split: dataset.label(),
            })?;
        if !seen.insert(episode) {
            return Err(NavError::DuplicateInstance {
                file: file.to_string(),
                line,
                id,
            });
        }
        let strings = |key: &str| -> NavResult<Option<Vec<String>>> {
            match v.get(key) {
                None => Ok(None),
                Some(a) => a
                    .as_array()
                    .ok_or_else(|| bad(format!("\"{key}\" is not an array")))?
                    .iter()
                    .map(|x| {
                        x.as_str()
                            .map(String::from)
                            .ok_or_else(|| bad(format!("\"{key}\" holds a non-string")))
                    })
                    .collect::<NavResult<Vec<_>>>()
                    .map(Some),
            }
        };
        let mut unknown_actions = 0;
        let prediction =
            if let Some(words) = strings("actions")? {
                let mut actions = Vec::with_capacity(words.len());
                for (i, w) in words.iter().enumerate() {
                    match known_action(w) {
                        Some(a) => actions.push(a),
                        None if options.lenient => {
                            unknown_actions += 1;
                            actions.push(Action::Forward);
                        }
                        None => {
                            return Err(NavError::Malformed {
                                file: file.to_string(),
                                line,
                                why: format!(
                                    "instance {id}: actions[{i}] is {w:?}, which is no action \
                                     (eval --lenient reads unknown words as forward, as VELMA's \
                                     agent does)"
                                ),
                                expected: "action words forward, left, right, stop or \
                                           turn_around (turn_left, turn right, turn around and \
                                           the like are accepted too)",
                            })
                        }
                    }
                }
                Prediction::Actions(actions)
            } else if let Some(panoids) = strings("path")? {
                if panoids.is_empty() {
                    return Err(bad("\"path\" is empty".into()));
                }
                let mut p = Vec::with_capacity(panoids.len());
                for id in panoids {
                    p.push(dataset.graph.index_of(&id).ok_or_else(|| {
                        NavError::UnknownPanorama {
                            file: file.to_string(),
                            line,
                            panoid: id.clone(),
                            context: "in a predicted path",
                        }
                    })?);
                }
                let start = dataset.instances[episode].route[0];
                if let Some((i, why)) = first_unwalkable(dataset, start, &p) {
                    return Err(NavError::Malformed {
                        file: file.to_string(),
                        line,
                        why: format!("instance {id}: path[{i}] {why}"),
                        expected: "a path an agent walked: the instance's start panorama first, \
                                   then each panorama linked from the one before it",
                    });
                }
                Prediction::Path(p)
            } else {
                return Err(bad("neither \"actions\" nor \"path\"".into()));
            };
        out.push(PredictionLine {
            episode,
            line,
            prediction,
            unknown_actions,
        });
    }
    Ok(out)
}

/// The panorama path a prediction stands for.
pub fn prediction_path(dataset: &Dataset, p: &PredictionLine) -> Vec<PanoIdx> {
    match &p.prediction {
        Prediction::Path(path) => path.clone(),
        Prediction::Actions(actions) => {
            let inst = &dataset.instances[p.episode];
            replay(&dataset.graph, inst, dataset.name, actions)
                .nav
                .path()
                .to_vec()
        }
    }
}

/// Scores every prediction: (episode, path, metrics) in file order.
pub fn evaluate_predictions(
    dataset: &Dataset,
    predictions: &[PredictionLine],
) -> NavResult<Vec<(usize, Vec<PanoIdx>, InstanceMetrics)>> {
    predictions
        .iter()
        .map(|p| {
            let path = prediction_path(dataset, p);
            let m = evaluate_path(&dataset.graph, &dataset.instances[p.episode].route, &path)?;
            Ok((p.episode, path, m))
        })
        .collect()
}
