//! Checkpoints: the adapters (and the map encoder when it trains), both Adam moments and the step (the data order is a function of
//! the seed and the step), in one folder written beside the old one and renamed over it, so a
//! kill leaves the previous checkpoint or the new one. `state.json` records the options the
//! run was started with; resuming with other options is refused, naming the difference.
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use crate::gpu::Tensor;
use crate::model::error::{io_err, write_err, ModelError, ModelResult};
use crate::model::llama::training::LoraSet;
use crate::model::named_weights;

use super::adapter::peft_key;
use super::trainer::Trainer;

const STATE: &str = "state.json";
const TENSORS: &str = "state.safetensors";

fn named<'s>(prefix: &str, set: &'s LoraSet, out: &mut BTreeMap<String, &'s Tensor>) {
    for (&(l, p), pair) in &set.pairs {
        out.insert(format!("{prefix}/{}", peft_key(l, p, "A")), &pair.a);
        out.insert(format!("{prefix}/{}", peft_key(l, p, "B")), &pair.b);
    }
}

fn all_named<'s>(t: &'s Trainer) -> BTreeMap<String, &'s Tensor> {
    let mut out = BTreeMap::new();
    named("param", &t.params, &mut out);
    named("adam_m", &t.adam_m, &mut out);
    named("adam_v", &t.adam_v, &mut out);
    if let Some(m) = &t.map {
        out.extend(m.checkpoint_tensors());
    }
    out
}

fn options_text(t: &Trainer) -> String {
    format!("{:?}", t.opts)
}

impl Trainer<'_> {
    /// Write everything the next step depends on to `dir` (replaced whole, via a rename).
    pub fn save_checkpoint(&self, dir: &Path) -> ModelResult<()> {
        save(self, dir)
    }

    /// Continue from a checkpoint written by a run with the same options.
    pub fn resume(&mut self, dir: &Path) -> ModelResult<()> {
        load(self, dir)
    }
}

fn save(t: &Trainer, dir: &Path) -> ModelResult<()> {
    let gpu = &t.llm().gpu;
    let tmp = dir.with_extension("partial");
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(write_err(&tmp))?;
    }
    std::fs::create_dir_all(&tmp).map_err(write_err(&tmp))?;
    let tensors: BTreeMap<String, Tensor> = all_named(t)
        .into_iter()
        .map(|(k, v)| (k, v.clone()))
        .collect();
    named_weights::save(gpu, &tensors, HashMap::new(), &tmp.join(TENSORS))?;
    let state = serde_json::json!({
        "step": t.step,
        "options": options_text(t),
    });
    let state_path = tmp.join(STATE);
    std::fs::write(&state_path, serde_json::to_string_pretty(&state).unwrap())
        .map_err(write_err(&state_path))?;
    // Swap without a moment with no complete checkpoint on disk: the old one is moved aside
    // (and found by `resumable` if the process dies here), the new one moved in, then the old
    // one deleted.
    let old = dir.with_extension("old");
    if old.exists() {
        std::fs::remove_dir_all(&old).map_err(write_err(&old))?;
    }
    if dir.exists() {
        std::fs::rename(dir, &old).map_err(write_err(dir))?;
    }
    std::fs::rename(&tmp, dir).map_err(write_err(dir))?;
    if old.exists() {
        std::fs::remove_dir_all(&old).map_err(write_err(&old))?;
    }
    Ok(())
}

/// The complete checkpoint to resume from for the checkpoint folder `dir`: `dir` itself, or,
/// when a run was killed while replacing it, the previous one moved aside beside it.
pub fn resumable(dir: &Path) -> Option<std::path::PathBuf> {
    [dir.to_path_buf(), dir.with_extension("old")]
        .into_iter()
        .find(|d| d.join(STATE).is_file())
}

fn load(t: &mut Trainer, dir: &Path) -> ModelResult<()> {
    let dir = &resumable(dir).unwrap_or_else(|| dir.to_path_buf());
    let state_path = dir.join(STATE);
    let text = std::fs::read_to_string(&state_path).map_err(io_err(&state_path))?;
    let bad = |message: String| ModelError::Format {
        path: state_path.clone(),
        format: "checkpoint state",
        message,
    };
    let state: serde_json::Value = serde_json::from_str(&text).map_err(|e| bad(e.to_string()))?;
    let step = state["step"]
        .as_u64()
        .ok_or_else(|| bad("no step".into()))? as usize;
    let saved_opts = state["options"].as_str().unwrap_or_default();
    if saved_opts != options_text(t) {
        return Err(bad(format!(
            "the checkpoint was written by a run with other options:\n  checkpoint: {saved_opts}\n  this run:   {}\nresume with the same options, or start without --resume",
            options_text(t)
        )));
    }
    let names = all_named(t);
    let shapes: Vec<(String, Vec<usize>)> = names
        .iter()
        .map(|(k, v)| (k.clone(), v.shape().to_vec()))
        .collect();
    let host = named_weights::read(&dir.join(TENSORS), &shapes)?;
    let gpu = &t.llm().gpu;
    for (name, tensor) in &names {
        tensor.write_f32(gpu, 0, &host[name])?;
    }
    t.step = step;
    Ok(())
}
