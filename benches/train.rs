//! `cargo bench --bench train [-- --json]`: one LoRA optimizer step of SmolLM2-135M-Instruct
//! Q4_1 (weights/fetch_smollm2.sh) on a 384-token sequence against the prefill of the same
//! tokens, then each backward kernel beside its forward (src/bench/train.rs). Trains all
//! layers unless NAVAGENT_BENCH_TRAIN_LAYERS=K names the top K; NAVAGENT_BENCH_TRAIN_REPEATS
//! sets the timed steps (default 3, median reported).
use std::path::Path;

use navagent_gpu::bench::train::{self, TrainBenchOptions, TRAIN_LAYERS_ENV};
use navagent_gpu::gpu::{AdapterChoice, Gpu};
use navagent_gpu::model::llama::{Llama, LoadOptions};

fn env_usize(name: &str) -> Option<usize> {
    let v = std::env::var(name).ok()?;
    Some(
        v.trim()
            .parse()
            .unwrap_or_else(|_| panic!("{name}={v:?} is not a count")),
    )
}

fn main() {
    let json = std::env::args().any(|a| a == "--json");
    let path =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("weights/cache/SmolLM2-135M-Instruct-Q4_1.gguf");
    if !path.exists() {
        panic!(
            "{} is missing: run weights/fetch_smollm2.sh first",
            path.display()
        );
    }
    let gpu = Gpu::new(&AdapterChoice::from_env()).unwrap_or_else(|e| panic!("{e}"));
    let llm =
        Llama::load(gpu.clone(), &path, &LoadOptions::default()).unwrap_or_else(|e| panic!("{e}"));
    let mut opts = TrainBenchOptions {
        train_layers: env_usize(TRAIN_LAYERS_ENV),
        ..Default::default()
    };
    if let Some(n) = env_usize("NAVAGENT_BENCH_TRAIN_REPEATS") {
        opts.step_repeats = n.max(1);
    }
    if !json {
        println!(
            "adapter: {} ({:?}); train step: median of {} after 1 warm-up; kernel pairs: {} warm-up, median of {}",
            gpu.info.name, gpu.info.backend, opts.step_repeats, opts.kernels.warmup, opts.kernels.repeats
        );
    }
    train::run(&llm, &opts, |row| {
        println!("{}", if json { row.json() } else { row.line() })
    })
    .unwrap_or_else(|e| panic!("{e:#}"));
}
