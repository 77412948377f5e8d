//! Shared by the training tests: the tiny LLaMA fixture and the shortest gold episodes of the
//! embedded Map2seq sample as training examples (bytes are tokens in the tiny model).
use std::path::PathBuf;

use navagent_gpu::agent::teacher_forcing::TeacherForcing;
use navagent_gpu::gpu::Variant;
use navagent_gpu::model::llama::{Llama, LoadOptions};
use navagent_gpu::nav::sample::map2seq_sample;
use navagent_gpu::nav::Dataset;
use navagent_gpu::train::{gold_step_maps, Example};

pub fn tiny_llama(variant: Variant) -> Llama {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tiny_llama");
    Llama::load(super::gpu_with(variant), &dir, &LoadOptions::default()).unwrap()
}

/// The `n` shortest gold episodes, laid out with `map_tokens` placeholder rows per step (and
/// their maps when that is nonzero).
pub fn sample_episodes(m: &Llama, n: usize, map_tokens: usize) -> (Dataset, Vec<Example>) {
    let ds = map2seq_sample();
    let teacher = TeacherForcing::new(m.tokenizer.as_ref().unwrap()).unwrap();
    let mut all: Vec<Example> = ds
        .instances
        .iter()
        .map(|inst| Example {
            id: inst.id.clone(),
            sequence: teacher
                .sequence(&ds.graph, inst, ds.name, map_tokens)
                .unwrap(),
            maps: if map_tokens > 0 {
                gold_step_maps(&ds.graph, inst, ds.name)
            } else {
                Vec::new()
            },
            target_weights: Vec::new(),
        })
        .collect();
    all.sort_by_key(|e| e.sequence.tokens.len());
    all.truncate(n);
    (ds, all)
}
