//! A `--max-context` too small for the prompt's fixed header is refused when the agent is
//! made, naming the flag, the header's length and what fits (issue 18, item 5: it stopped in
//! the middle of the first step with an internal KV-cache copy message).
mod common;

use std::path::Path;

use navagent_gpu::agent::{NavAgent, NavAgentConfig};
use navagent_gpu::gpu::Variant;
use navagent_gpu::model::llama::{Llama, LoadOptions};
use navagent_gpu::nav::sample::map2seq_sample;
use navagent_gpu::nav::{run_episodes, SchedulerConfig};

fn tiny_llama() -> Llama {
    let gpu = common::gpu_with(Variant::Register);
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tiny_llama");
    Llama::load(gpu, &dir, &LoadOptions::default()).unwrap()
}

fn config(max_context: usize) -> NavAgentConfig {
    NavAgentConfig {
        batch_capacity: 1,
        max_context,
        adapter: None,
    }
}

#[test]
fn a_max_context_below_the_header_is_refused_up_front() {
    let llm = tiny_llama();
    let msg = match NavAgent::new(&llm, config(16)) {
        Ok(_) => panic!("a 16-row context holds no episode header"),
        Err(e) => e.to_string(),
    };
    assert!(msg.contains("--max-context 16"), "{msg}");
    assert!(msg.contains("header"), "{msg}");
    assert!(msg.contains("at least"), "says what fits: {msg}");
}

#[test]
fn the_smallest_accepted_max_context_runs_an_episode_without_an_internal_error() {
    let llm = tiny_llama();
    let smallest = (8..4096)
        .find(|&n| NavAgent::new(&llm, config(n)).is_ok())
        .expect("some context fits the header");
    let mut agent = NavAgent::new(&llm, config(smallest)).unwrap();
    let mut data = map2seq_sample();
    data.truncate(1);
    let scheduler = SchedulerConfig {
        batch_size: 1,
        progress: false,
    };
    // The episode may stop at once for want of context; it must not fail.
    let summary = run_episodes(&data, &mut agent, &scheduler)
        .unwrap_or_else(|e| panic!("--max-context {smallest}: {e}"));
    assert_eq!(summary.results.len(), 1);
}
