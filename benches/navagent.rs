//! `cargo bench --bench navagent`: steps/s of the full agent (SmolLM2-135M Q4_1 decisions) on
//! the embedded Map2seq sample at batch 1 and batch 8, in one process on one adapter, with the
//! time per stage and device memory per live episode. Each batch size runs once untimed
//! first, so neither is charged for compiling the shader variants its steps need.
use std::time::Instant;

use navagent_gpu::agent::{NavAgent, NavAgentConfig};
use navagent_gpu::gpu::{DeviceConfig, Gpu};
use navagent_gpu::model::llama::{Llama, LoadOptions};
use navagent_gpu::nav::sample::map2seq_sample;
use navagent_gpu::nav::{run_episodes, Agent, SchedulerConfig};

fn main() {
    // First, before any thread: the Vulkan loader reads the variable it sets.
    navagent_gpu::gpu::quiet_headless_vulkan_layers();
    let model = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("weights/cache/SmolLM2-135M-Instruct-Q4_1.gguf");
    assert!(
        model.exists(),
        "{} is missing: run `bash weights/fetch_smollm2.sh`",
        model.display()
    );
    let gpu = Gpu::new(&DeviceConfig::default()).unwrap_or_else(|e| panic!("{e}"));
    let llm = Llama::load(gpu.clone(), &model, &LoadOptions::default()).unwrap();
    let episodes: usize = std::env::var("NAVAGENT_BENCH_EPISODES")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(8);
    println!(
        "adapter: {} ({:?}); {episodes} Map2seq sample episodes",
        gpu.info.name, gpu.info.backend
    );
    let mut rates = Vec::new();
    let mut data = map2seq_sample();
    data.truncate(episodes);
    let run = |batch: usize| {
        let config = NavAgentConfig {
            batch_capacity: batch,
            max_context: 1024,
            adapter: None,
        };
        let mut agent = NavAgent::new(&llm, config).unwrap();
        let t0 = Instant::now();
        let summary = run_episodes(
            &data,
            &mut agent,
            &SchedulerConfig {
                batch_size: batch,
                progress: false,
            },
        )
        .unwrap();
        (agent, summary, t0.elapsed().as_secs_f64())
    };
    for batch in [1usize, 8] {
        run(batch);
        let made_before = gpu.allocation_stats();
        let (agent, summary, secs) = run(batch);
        let made = gpu.allocation_stats().since(&made_before);
        let rate = summary.steps as f64 / secs;
        println!(
            "batch {batch}: {} steps in {secs:.1} s = {rate:.2} steps/s; TC {:.1}",
            summary.steps, summary.aggregate.tc
        );
        println!(
            "  device allocations: {} buffers and {} textures created, {:.1} and {:.1} per step",
            made.buffers_created,
            made.textures_created,
            made.buffers_created as f64 / summary.steps.max(1) as f64,
            made.textures_created as f64 / summary.steps.max(1) as f64
        );
        println!("{}", agent.report().unwrap_or_default());
        let t = &agent.times;
        let later = t.later_decisions as f64 / t.llm_later_steps.as_secs_f64().max(1e-9);
        println!(
            "  LLM decisions/s in steps where no episode started: {later:.2} ({} decisions)",
            t.later_decisions
        );
        rates.push((rate, later));
    }
    println!(
        "batch 8 / batch 1 = {:.2}x steps/s; {:.2}x LLM decisions/s in steps where no episode started",
        rates[1].0 / rates[0].0,
        rates[1].1 / rates[0].1
    );
}
