//! Predictions to score (`eval`): JSON Lines of `{"id": ..., "actions": [...]}` (the actions
//! the agent was asked for, replayed from the episode start; for Map2seq without the automatic
//! first forward) or `{"id": ..., "path": [panoid, ...]}`.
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
}

pub fn read_predictions(dataset: &Dataset, path: &Path) -> NavResult<Vec<PredictionLine>> {
    let text = std::fs::read_to_string(path).map_err(io_err(path))?;
    parse_predictions(dataset, &path.display().to_string(), &text)
}

pub fn parse_predictions(
    dataset: &Dataset,
    file: &str,
    text: &str,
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
        let prediction =
            if let Some(actions) = strings("actions")? {
                Prediction::Actions(actions.iter().map(|a| Action::parse(a)).collect())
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
                Prediction::Path(p)
            } else {
                return Err(bad("neither \"actions\" nor \"path\"".into()));
            };
        out.push(PredictionLine {
            episode,
            line,
            prediction,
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
