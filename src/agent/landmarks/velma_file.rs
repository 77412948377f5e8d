//! The VELMA landmark file (`landmarks/map2seq/5shot_unfiltered.json`), read and written.
//! Errors are the agent layer's [`ModelError`], naming the file and the instance.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use crate::model::error::{io_err, write_err, ModelError, ModelResult};

/// How the file is named in errors ("{path}: not a valid VELMA landmark file: ...").
const VELMA_FILE: &str = "VELMA landmark";

/// One instance of a VELMA landmark file.
#[derive(Clone, Debug, PartialEq)]
pub struct LandmarkRecord {
    /// The instance id (Map2seq `id`, the key of `instances`).
    pub id: String,
    /// Map2seq's `instructions_id` when known.
    pub instructions_id: Option<serde_json::Value>,
    pub instructions: String,
    /// The extracted phrases (VELMA's `unfiltered`).
    pub unfiltered: Vec<String>,
}

/// A VELMA landmark file: `{model, prompt_template, max_tokens, instances: {id: record}}`.
/// The `instances` keys are the dataset's instance ids (for Map2seq its `id` field, not
/// `instructions_id`: checked against the real file, every map2seq_unseen dev id is a key and
/// its `instructions` equal the instance's `navigation_text`).
#[derive(Clone, Debug, PartialEq)]
pub struct LandmarkFile {
    pub model: serde_json::Value,
    pub prompt_template: String,
    pub max_tokens: usize,
    pub instances: BTreeMap<String, LandmarkRecord>,
}

impl LandmarkFile {
    /// Phrases per instance id, what [`super::NavAgent::with_landmarks`] takes.
    pub fn phrases(&self) -> HashMap<String, Vec<String>> {
        self.instances
            .iter()
            .map(|(k, r)| (k.clone(), r.unfiltered.clone()))
            .collect()
    }

    pub fn read(path: &Path) -> ModelResult<LandmarkFile> {
        let text = std::fs::read_to_string(path).map_err(io_err(path))?;
        Self::parse(path, &text)
    }

    /// Parse `text`; `path` is for error messages.
    pub fn parse(path: &Path, text: &str) -> ModelResult<LandmarkFile> {
        let invalid = |message: String| ModelError::Format {
            path: path.into(),
            format: VELMA_FILE,
            message,
        };
        let v: serde_json::Value = serde_json::from_str(text)
            .map_err(|e| invalid(format!("it is not valid JSON: {e}")))?;
        let obj = v
            .get("instances")
            .and_then(|i| i.as_object())
            .ok_or_else(|| {
                invalid(
                    "it has no `instances` object (VELMA format: {model, prompt_template, \
                     max_tokens, instances: {id: {id, instructions_id, instructions, \
                     unfiltered: [...]}}})"
                        .into(),
                )
            })?;
        let bad = |key: &str, message: String| invalid(format!("instance {key:?}: {message}"));
        let mut instances = BTreeMap::new();
        for (key, rec) in obj {
            let list = rec
                .get("unfiltered")
                .and_then(|u| u.as_array())
                .ok_or_else(|| bad(key, "no `unfiltered` list".into()))?;
            let unfiltered = list
                .iter()
                .map(|p| {
                    p.as_str()
                        .map(str::to_string)
                        .ok_or_else(|| bad(key, format!("landmark {p} is not a string")))
                })
                .collect::<Result<Vec<_>, _>>()?;
            if let Some(inner) = rec.get("id").and_then(crate::nav::dataset::json_id) {
                if inner != *key {
                    return Err(bad(key, format!("its `id` is {inner}, not the key")));
                }
            }
            instances.insert(
                key.clone(),
                LandmarkRecord {
                    id: key.clone(),
                    instructions_id: rec.get("instructions_id").cloned(),
                    instructions: rec
                        .get("instructions")
                        .and_then(|s| s.as_str())
                        .unwrap_or("")
                        .to_string(),
                    unfiltered,
                },
            );
        }
        Ok(LandmarkFile {
            model: v.get("model").cloned().unwrap_or(serde_json::Value::Null),
            prompt_template: v
                .get("prompt_template")
                .and_then(|s| s.as_str())
                .unwrap_or("")
                .to_string(),
            max_tokens: v.get("max_tokens").and_then(|m| m.as_u64()).unwrap_or(0) as usize,
            instances,
        })
    }

    /// The JSON value (ids that are integers written as numbers, like VELMA's file).
    pub fn to_json(&self) -> serde_json::Value {
        let num_or_str = |s: &str| match s.parse::<u64>() {
            Ok(n) => serde_json::Value::from(n),
            Err(_) => serde_json::Value::from(s),
        };
        let instances: serde_json::Map<String, serde_json::Value> = self
            .instances
            .iter()
            .map(|(k, r)| {
                (
                    k.clone(),
                    serde_json::json!({
                        "id": num_or_str(&r.id),
                        "instructions_id": r.instructions_id.clone().unwrap_or(serde_json::Value::Null),
                        "instructions": r.instructions,
                        "unfiltered": r.unfiltered,
                    }),
                )
            })
            .collect();
        serde_json::json!({
            "model": self.model,
            "prompt_template": self.prompt_template,
            "max_tokens": self.max_tokens,
            "instances": instances,
        })
    }

    pub fn write(&self, path: &Path) -> ModelResult<()> {
        let text = serde_json::to_string_pretty(&self.to_json()).expect("json");
        std::fs::write(path, text + "\n").map_err(write_err(path))
    }
}

/// Read a VELMA landmark file into phrases per instance id.
pub fn read_landmarks(path: &Path) -> ModelResult<HashMap<String, Vec<String>>> {
    Ok(LandmarkFile::read(path)?.phrases())
}
