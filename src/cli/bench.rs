//! `navagent-gpu bench [KERNEL...] [--json]`: kernel throughput against a CPU baseline.
//! The name `train` runs the training benchmark instead (src/bench/train.rs: a LoRA optimizer
//! step of the LLM against its prefill, then backward kernels beside their forwards).
use std::path::PathBuf;

use anyhow::Context;

use navagent_gpu::bench::train::{self, TrainBenchOptions, TRAIN_LAYERS_ENV};
use navagent_gpu::bench::{self, BenchOptions};
use navagent_gpu::gpu::Gpu;
use navagent_gpu::model::llama::{Llama, LoadOptions};

use super::info::AdapterArgs;

/// The positional name that selects the training benchmark.
const TRAIN: &str = "train";

#[derive(clap::Args, Debug)]
pub struct BenchArgs {
    /// Kernels to time (all when none): matmul, gemv, ...; `train` for the training benchmark.
    pub kernels: Vec<String>,
    /// One JSON object per line instead of a table.
    #[arg(long)]
    pub json: bool,
    /// Timed samples per case (the median is reported).
    #[arg(long, default_value_t = 7)]
    pub repeats: usize,
    /// `train`: LoRA on the top K layers (default all).
    #[arg(long, env = TRAIN_LAYERS_ENV)]
    pub train_layers: Option<usize>,
    /// `train`: timed optimizer steps (and prefills), after one warm-up each.
    #[arg(long, default_value_t = 3)]
    pub train_repeats: usize,
    /// `train`: the LLM (.gguf or Hugging Face folder); default SmolLM2-135M-Instruct Q4_1.
    #[arg(long)]
    pub model: Option<PathBuf>,
    #[command(flatten)]
    pub adapter: AdapterArgs,
}

pub fn bench(args: &BenchArgs) -> anyhow::Result<()> {
    let gpu = Gpu::new(&args.adapter.config())?;
    if !args.json {
        println!(
            "adapter: {} ({:?}), kernel profile {:?}",
            gpu.info.name,
            gpu.info.backend,
            gpu.profile()
        );
    }
    let opts = BenchOptions {
        repeats: args.repeats.max(1),
        ..Default::default()
    };
    let want_train = args.kernels.iter().any(|k| k == TRAIN);
    let kernels: Vec<String> = args
        .kernels
        .iter()
        .filter(|k| *k != TRAIN)
        .cloned()
        .collect();
    // With only `train` named, the kernel table is skipped (an empty filter means all of it).
    if !want_train || !kernels.is_empty() {
        bench::run(&gpu, &kernels, &opts, |r| {
            if args.json {
                println!("{}", r.json());
            } else {
                println!("{}", r.line());
            }
        })?;
    }
    if want_train {
        let path = match &args.model {
            Some(p) => p.clone(),
            None => super::navagent::default_model()?,
        };
        let llm = Llama::load(gpu.clone(), &path, &LoadOptions::default())
            .with_context(|| format!("loading the LLM {}", path.display()))?;
        let train_opts = TrainBenchOptions {
            train_layers: args.train_layers,
            step_repeats: args.train_repeats.max(1),
            kernels: opts,
        };
        train::run(&llm, &train_opts, args.json, |row| println!("{row}"))?;
    }
    Ok(())
}
