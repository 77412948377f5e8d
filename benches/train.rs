//! `cargo bench --bench train [-- --json]`: one LoRA optimizer step of SmolLM2-135M-Instruct
//! Q4_1 (weights/fetch_smollm2.sh) on a 384-token sequence against the prefill of the same
//! tokens, then each backward kernel beside its forward (src/bench/train.rs). Trains all
//! layers unless NAVAGENT_BENCH_TRAIN_LAYERS=K names the top K; NAVAGENT_BENCH_TRAIN_REPEATS
//! sets the timed steps (default 3, median reported).
use navagent_gpu::bench::load_bench_smollm2;
use navagent_gpu::bench::train::{self, TrainBenchOptions, TRAIN_LAYERS_ENV};

fn env_usize(name: &str) -> Option<usize> {
    let v = std::env::var(name).ok()?;
    Some(
        v.trim()
            .parse()
            .unwrap_or_else(|_| panic!("{name}={v:?} is not a count")),
    )
}

fn main() {
    // First, before any thread: the Vulkan loader reads the variable it sets.
    navagent_gpu::gpu::quiet_headless_vulkan_layers();
    let json = std::env::args().any(|a| a == "--json");
    let (gpu, llm) = load_bench_smollm2();
    let mut opts = TrainBenchOptions {
        train_layers: env_usize(TRAIN_LAYERS_ENV),
        ..Default::default()
    };
    if let Some(n) = env_usize("NAVAGENT_BENCH_TRAIN_REPEATS") {
        opts.step_repeats = n.max(1);
    }
    if !json {
        println!(
            "adapter: {} ({:?}); train step and prefill: median of {} after warm-up; \
             kernel pairs: {} warm-up, median of {}",
            gpu.info.name,
            gpu.info.backend,
            opts.step_repeats,
            opts.kernels.warmup,
            opts.kernels.repeats
        );
    }
    train::run(&llm, &opts, json, |row| println!("{row}")).unwrap_or_else(|e| panic!("{e:#}"));
}
