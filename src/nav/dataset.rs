//! VELMA-layout datasets: `<data_dir>/<dataset>_<scenario>/graph/{nodes,links}.txt` and
//! `<data_dir>/<dataset>_<scenario>/data/<split>.json` (JSON Lines, one instance a line).
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::str::FromStr;

use super::error::{io_err, NavError, NavResult};
use super::graph::{closest_heading, in_range, PanoIdx, StreetGraph, MAX_ANGLE_DEG};

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum DatasetName {
    Touchdown,
    Map2seq,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Scenario {
    Seen,
    Unseen,
}

impl DatasetName {
    pub fn as_str(self) -> &'static str {
        match self {
            DatasetName::Touchdown => "touchdown",
            DatasetName::Map2seq => "map2seq",
        }
    }
}
impl Scenario {
    pub fn as_str(self) -> &'static str {
        match self {
            Scenario::Seen => "seen",
            Scenario::Unseen => "unseen",
        }
    }
}
impl FromStr for DatasetName {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s.to_ascii_lowercase().as_str() {
            "touchdown" => Ok(DatasetName::Touchdown),
            "map2seq" => Ok(DatasetName::Map2seq),
            _ => Err(format!("unknown dataset {s:?}: use touchdown or map2seq")),
        }
    }
}
impl FromStr for Scenario {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s.to_ascii_lowercase().as_str() {
            "seen" => Ok(Scenario::Seen),
            "unseen" => Ok(Scenario::Unseen),
            _ => Err(format!("unknown scenario {s:?}: use seen or unseen")),
        }
    }
}
impl std::fmt::Display for DatasetName {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}
impl std::fmt::Display for Scenario {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// One navigation instance.
#[derive(Clone, Debug)]
pub struct Instance {
    /// `id` (Map2seq) or `route_id` (Touchdown), as text.
    pub id: String,
    /// The gold path, start first.
    pub route: Vec<PanoIdx>,
    pub navigation_text: String,
    /// The episode's start heading: Touchdown's (random, 0.0 in the public files) snapped to
    /// the closest out-edge of the start like the reference's preprocessing; Map2seq's as given.
    pub start_heading_deg: f64,
    /// The heading as written in the file.
    pub file_start_heading_deg: f64,
    /// Line in the split file (from 1).
    pub line: usize,
}

pub struct Dataset {
    pub name: DatasetName,
    pub scenario: Scenario,
    pub split: String,
    pub graph: StreetGraph,
    pub instances: Vec<Instance>,
    /// The split file, for error messages.
    pub data_file: String,
    by_id: HashMap<String, usize>,
}

/// `<data_dir>/<dataset>_<scenario>`.
pub fn dataset_dir(data_dir: &Path, name: DatasetName, scenario: Scenario) -> PathBuf {
    data_dir.join(format!("{}_{}", name.as_str(), scenario.as_str()))
}

impl Dataset {
    pub fn load(
        data_dir: &Path,
        name: DatasetName,
        scenario: Scenario,
        split: &str,
    ) -> NavResult<Self> {
        let dir = dataset_dir(data_dir, name, scenario);
        if !dir.is_dir() {
            return Err(NavError::MissingDataset { path: dir });
        }
        let split_path = dir.join("data").join(format!("{split}.json"));
        if !split_path.is_file() {
            let mut present: Vec<String> = std::fs::read_dir(dir.join("data"))
                .map(|rd| {
                    rd.filter_map(|e| e.ok())
                        .filter_map(|e| {
                            e.file_name()
                                .to_str()?
                                .strip_suffix(".json")
                                .map(String::from)
                        })
                        .collect()
                })
                .unwrap_or_default();
            present.sort();
            return Err(NavError::MissingSplit {
                split: split.to_string(),
                path: split_path,
                present: if present.is_empty() {
                    "none".into()
                } else {
                    present.join(", ")
                },
            });
        }
        let graph = StreetGraph::load(&dir.join("graph"))?;
        let text = std::fs::read_to_string(&split_path).map_err(io_err(&split_path))?;
        Self::parse(
            name,
            scenario,
            split,
            graph,
            &split_path.display().to_string(),
            &text,
        )
    }

    /// Builds a dataset from a split file's text over an already loaded graph.
    pub fn parse(
        name: DatasetName,
        scenario: Scenario,
        split: &str,
        graph: StreetGraph,
        data_file: &str,
        text: &str,
    ) -> NavResult<Self> {
        let instances = parse_instances(name, &graph, data_file, text)?;
        let by_id = instances
            .iter()
            .enumerate()
            .map(|(i, inst)| (inst.id.clone(), i))
            .collect();
        Ok(Self {
            name,
            scenario,
            split: split.to_string(),
            graph,
            instances,
            data_file: data_file.to_string(),
            by_id,
        })
    }

    pub fn get(&self, id: &str) -> Option<&Instance> {
        self.by_id.get(id).map(|&i| &self.instances[i])
    }
    pub fn position(&self, id: &str) -> Option<usize> {
        self.by_id.get(id).copied()
    }
    /// `touchdown_unseen/dev` and so on.
    pub fn label(&self) -> String {
        format!("{}_{}/{}", self.name, self.scenario, self.split)
    }
    /// Keeps the first `n` instances.
    pub fn truncate(&mut self, n: usize) {
        self.instances.truncate(n);
        self.by_id.retain(|_, &mut i| i < n);
    }
}

/// An instance id as text: numbers as written, strings as they are.
pub fn json_id(v: &serde_json::Value) -> Option<String> {
    match v {
        serde_json::Value::String(s) => Some(s.clone()),
        serde_json::Value::Number(n) => Some(n.to_string()),
        _ => None,
    }
}

fn json_f64(v: &serde_json::Value) -> Option<f64> {
    match v {
        serde_json::Value::Number(n) => n.as_f64(),
        serde_json::Value::String(s) => s.trim().parse().ok(),
        _ => None,
    }
}

/// The instances of a split file's text (JSON Lines) over `graph`; `data_file` labels errors.
pub fn parse_instances(
    name: DatasetName,
    graph: &StreetGraph,
    data_file: &str,
    text: &str,
) -> NavResult<Vec<Instance>> {
    let mut instances = Vec::new();
    let mut by_id = HashMap::new();
    for (i, raw) in text.lines().enumerate() {
        let line = i + 1;
        if raw.trim().is_empty() {
            continue;
        }
        let bad = |why: String| {
            NavError::Malformed {
            file: data_file.to_string(),
            line,
            why,
            expected: "one JSON object a line with id/route_id, route_panoids, navigation_text, start_heading",
        }
        };
        let v: serde_json::Value =
            serde_json::from_str(raw).map_err(|e| bad(format!("invalid JSON: {e}")))?;
        let id_key = match name {
            DatasetName::Touchdown => "route_id",
            DatasetName::Map2seq => "id",
        };
        let id = v
            .get(id_key)
            .and_then(json_id)
            .ok_or_else(|| bad(format!("no {id_key:?} field")))?;
        let panoids = v
            .get("route_panoids")
            .and_then(|r| r.as_array())
            .ok_or_else(|| bad("no \"route_panoids\" array".into()))?;
        let mut route = Vec::with_capacity(panoids.len());
        for p in panoids {
            let p = p
                .as_str()
                .ok_or_else(|| bad("a route panorama is not a string".into()))?;
            let idx = graph.index_of(p).ok_or_else(|| NavError::UnknownPanorama {
                file: data_file.to_string(),
                line,
                panoid: p.to_string(),
                context: "in route_panoids, not in the graph's nodes.txt",
            })?;
            route.push(idx);
        }
        if route.is_empty() {
            return Err(NavError::EmptyRoute {
                file: data_file.to_string(),
                line,
                id,
            });
        }
        // A gold route is a walk: metrics and the teacher step along its links.
        if let Some(i) = route
            .windows(2)
            .position(|w| graph.heading_to(w[0], w[1]).is_none())
        {
            return Err(bad(format!(
                "instance {id}: route_panoids[{}] {:?} is not linked from route_panoids[{i}] \
                 {:?}; no edge of the graph's links.txt joins them",
                i + 1,
                graph.panoid(route[i + 1]),
                graph.panoid(route[i])
            )));
        }
        let file_start_heading_deg = v
            .get("start_heading")
            .and_then(json_f64)
            .ok_or_else(|| bad("no numeric \"start_heading\"".into()))?;
        let file_start_heading_deg =
            in_range(file_start_heading_deg, MAX_ANGLE_DEG).ok_or_else(|| {
                bad(format!(
                    "start_heading {file_start_heading_deg} is not an angle between \
                     -{MAX_ANGLE_DEG} and {MAX_ANGLE_DEG} degrees"
                ))
            })?;
        let start_heading_deg = match name {
            DatasetName::Touchdown => closest_heading(
                file_start_heading_deg,
                graph.out_edges(route[0]).iter().map(|e| e.heading_deg),
            )
            .unwrap_or(file_start_heading_deg),
            DatasetName::Map2seq => file_start_heading_deg,
        };
        let navigation_text = v
            .get("navigation_text")
            .and_then(|t| t.as_str())
            .unwrap_or_default()
            .to_string();
        if by_id.insert(id.clone(), instances.len()).is_some() {
            return Err(NavError::DuplicateInstance {
                file: data_file.to_string(),
                line,
                id,
            });
        }
        instances.push(Instance {
            id,
            route,
            navigation_text,
            start_heading_deg,
            file_start_heading_deg,
            line,
        });
    }
    if instances.is_empty() {
        // Scoring nothing would print TC 0.00 and exit 0 as if a run had failed every episode.
        return Err(NavError::Empty {
            file: data_file.to_string(),
            what: "instances",
            fix: "the split file holds no JSON line; is it the right file, fully downloaded?",
        });
    }
    Ok(instances)
}
