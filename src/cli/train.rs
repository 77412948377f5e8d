//! `navagent-gpu train`: LoRA fine-tuning of the decision LLM on teacher-forced gold episodes
//! of the leak-free training instances, or of the landmark extractor (`--task landmarks`).
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use std::sync::Arc;

use navagent_gpu::agent::{NavAgent, NavAgentConfig};
use navagent_gpu::gpu::Gpu;
use navagent_gpu::model::llama::{Llama, LoadOptions};
use navagent_gpu::model::topo_encoder::TopoEncoder;
use navagent_gpu::nav::{
    run_episodes, AggregateMetrics, Dataset, DatasetName, Scenario, SchedulerConfig,
};
use navagent_gpu::train::loss_plot::plot_loss;
use navagent_gpu::train::{
    parse_targets, save_peft, ActionWeighting, AdapterSpec, MapOptions, StepLog, TrainOptions,
    Trainer,
};

use super::train_examples::{landmark_examples, navigation_examples, TrainTask};

const LOG_HEADER: &str =
    "step,epoch,loss,lr,grad_norm,tokens,tokens_per_s,elapsed_s,lm_loss,map_loss";

#[derive(clap::Args)]
pub struct TrainArgs {
    /// What to train: navigation (NavAgent's decisions) or landmarks (the landmark
    /// extractor's adapter, on --landmark-file).
    #[arg(long, default_value = "navigation")]
    pub task: TrainTask,
    /// The VELMA landmark file --task landmarks learns from; default
    /// DATA_DIR/landmarks/DATASET/5shot_unfiltered.json (GPT-3's lists).
    #[arg(long)]
    pub landmark_file: Option<PathBuf>,
    /// VELMA-layout datasets folder (e.g. ../shared/data).
    #[arg(long, env = "NAVAGENT_DATA_DIR")]
    pub data_dir: PathBuf,
    #[arg(long, default_value = "map2seq")]
    pub dataset: DatasetName,
    #[arg(long, default_value = "seen")]
    pub scenario: Scenario,
    /// Comma-separated splits to train on.
    #[arg(long, default_value = "dev,test")]
    pub split: String,
    /// Train on the first N kept instances only (counted after the leakage filter).
    #[arg(long)]
    pub limit: Option<usize>,
    /// Output folder: lora/ (PEFT adapter), log.csv, loss.png, checkpoint/, hidden/.
    #[arg(long)]
    pub out: PathBuf,
    /// The LLM (.gguf or Hugging Face folder); default SmolLM2-135M-Instruct Q4_1.
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// LoRA only in the top K layers; the layers below run once per sequence (cached).
    #[arg(long, default_value_t = 2)]
    pub train_layers: usize,
    #[arg(long, default_value_t = 8)]
    pub rank: usize,
    #[arg(long, default_value_t = 16.0)]
    pub alpha: f32,
    /// PEFT's lora_dropout: the probability of dropping each element of an adapter's input
    /// in training (0.05 to 0.1 are usual against overfitting a small data set).
    #[arg(long, default_value_t = 0.0)]
    pub lora_dropout: f32,
    /// Projections that get adapters: q,v (paper and VELMA), any of q,k,v,o,gate,up,down, or all.
    #[arg(long, default_value = "q,v")]
    pub targets: String,
    #[arg(long, default_value_t = 1)]
    pub epochs: usize,
    #[arg(long)]
    pub max_steps: Option<usize>,
    /// Sequences per optimizer step (gradients accumulated over them).
    #[arg(long, default_value_t = 4)]
    pub batch_size: usize,
    #[arg(long, default_value_t = 2e-4)]
    pub lr: f32,
    #[arg(long, default_value_t = 10)]
    pub warmup: usize,
    #[arg(long, default_value_t = 0.0)]
    pub weight_decay: f32,
    #[arg(long, default_value_t = 1.0)]
    pub max_grad_norm: f32,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Write a checkpoint every N optimizer steps (and at the end).
    #[arg(long, default_value_t = 25)]
    pub checkpoint_every: usize,
    /// Continue from OUT/checkpoint (same options), e.g. after a kill.
    #[arg(long)]
    pub resume: bool,
    /// Sequences longer than this many tokens are left out (the agent's KV rows per episode).
    #[arg(long, default_value_t = 1024)]
    pub max_context: usize,
    /// Validation: TC/SPD/KPA of the agent with the adapter so far on the first N instances of
    /// the validation split (0 = no validation); the best adapter is kept in OUT/best_lora.
    #[arg(long, default_value_t = 0)]
    pub val_limit: usize,
    /// Validate every K optimizer steps (and at the end).
    #[arg(long, default_value_t = 50)]
    pub val_every: usize,
    #[arg(long, default_value = "map2seq")]
    pub val_dataset: DatasetName,
    #[arg(long, default_value = "unseen")]
    pub val_scenario: Scenario,
    #[arg(long, default_value = "dev")]
    pub val_split: String,
    /// Train the topology-map encoder + projector with the adapters (paper: loss
    /// 0.5·map + 0.5·LM); written to OUT/map.safetensors for `run --map-weights`. The backward
    /// then runs through every layer (the map enters at the input), so it costs more per step.
    #[arg(long)]
    pub train_map: bool,
    /// Loss weight of each action word by its frequency in the training set: none (the
    /// paper's LM loss), sqrt (∝ frequency^-1/2) or inverse (∝ 1/frequency); mean weight 1.
    #[arg(long, default_value = "none")]
    pub action_weighting: ActionWeighting,
    /// No progress bar.
    #[arg(long)]
    pub quiet: bool,
    #[command(flatten)]
    pub synthetic: super::synth::SyntheticArgs,
    #[command(flatten)]
    pub adapter: super::info::AdapterArgs,
}

/// The validation slice and where its results go.
struct Validation {
    dataset: Dataset,
    log: std::fs::File,
    best: Option<(f64, f64)>,
}

impl Validation {
    fn open(args: &TrainArgs) -> anyhow::Result<Option<Validation>> {
        if args.val_limit == 0 {
            return Ok(None);
        }
        let mut dataset = Dataset::load(
            &args.data_dir,
            args.val_dataset,
            args.val_scenario,
            &args.val_split,
        )
        .with_context(|| format!("loading the validation split {}", args.val_split))?;
        dataset.truncate(args.val_limit);
        let path = args.out.join("val.csv");
        let fresh = !(args.resume && path.exists());
        let mut log = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
            .with_context(|| format!("opening {}", path.display()))?;
        let mut best = None;
        if fresh {
            log.set_len(0)?;
            writeln!(log, "step,episodes,tc,spd,kpa")?;
        } else {
            // The best of the validations before the kill, so best_lora is only replaced by a
            // better adapter.
            for line in std::fs::read_to_string(&path)?.lines().skip(1) {
                let f: Vec<f64> = line.split(',').filter_map(|v| v.parse().ok()).collect();
                if let [_, _, tc, spd, _] = f[..] {
                    if best.is_none_or(|(btc, bspd)| tc > btc || (tc == btc && spd < bspd)) {
                        best = Some((tc, spd));
                    }
                }
            }
        }
        Ok(Some(Validation { dataset, log, best }))
    }

    /// Runs the agent with the adapter in `lora` (loaded as `run --lora` loads it) and keeps it
    /// as OUT/best_lora when its TC is the best so far (ties: the lower SPD).
    fn run(
        &mut self,
        gpu: &Arc<Gpu>,
        model: &Path,
        lora: &Path,
        map: Option<&TopoEncoder>,
        step: usize,
        out: &Path,
    ) -> anyhow::Result<AggregateMetrics> {
        let opts = LoadOptions {
            adapters: vec![("val".into(), lora.to_path_buf())],
            merge_lora: false,
        };
        let llm = Llama::load(gpu.clone(), model, &opts)?;
        let config = NavAgentConfig {
            adapter: Some("val".into()),
            ..NavAgentConfig::default()
        };
        let batch = config.batch_capacity;
        let mut agent = NavAgent::new(&llm, config)?;
        if let Some(map) = map {
            agent = agent.with_map(map)?;
            map.save(gpu, &out.join("val_map.safetensors"))?;
        }
        let sched = SchedulerConfig {
            batch_size: batch,
            progress: false,
        };
        let m = run_episodes(&self.dataset, &mut agent, &sched)?.aggregate;
        writeln!(
            self.log,
            "{step},{},{:.2},{:.3},{:.2}",
            m.episodes, m.tc, m.spd, m.kpa
        )?;
        self.log.flush()?;
        let better = match self.best {
            None => true,
            Some((tc, spd)) => m.tc > tc || (m.tc == tc && m.spd < spd),
        };
        if better {
            self.best = Some((m.tc, m.spd));
            let best = out.join("best_lora");
            if best.exists() {
                std::fs::remove_dir_all(&best)?;
            }
            std::fs::create_dir_all(&best)?;
            for f in ["adapter_config.json", "adapter_model.safetensors"] {
                std::fs::copy(lora.join(f), best.join(f))?;
            }
            if map.is_some() {
                std::fs::copy(
                    out.join("val_map.safetensors"),
                    best.join("map.safetensors"),
                )?;
            }
        }
        Ok(m)
    }
}

fn options(args: &TrainArgs, n_layers: usize) -> anyhow::Result<TrainOptions> {
    let targets = parse_targets(&args.targets).map_err(anyhow::Error::msg)?;
    anyhow::ensure!(
        (1..=n_layers).contains(&args.train_layers),
        "--train-layers {} is not in 1..={n_layers} (the model's layers)",
        args.train_layers
    );
    Ok(TrainOptions {
        adapter: AdapterSpec {
            rank: args.rank,
            alpha: args.alpha,
            dropout: args.lora_dropout,
            targets,
            layers: n_layers - args.train_layers..n_layers,
        },
        lr: args.lr,
        min_lr: 0.0,
        warmup_steps: args.warmup,
        epochs: args.epochs,
        max_steps: args.max_steps,
        batch_size: args.batch_size,
        weight_decay: args.weight_decay,
        max_grad_norm: args.max_grad_norm,
        seed: args.seed,
        map: args.train_map.then(|| MapOptions {
            seed: args.seed,
            ..MapOptions::default()
        }),
        action_weighting: args.action_weighting,
    })
}

pub fn train(args: &TrainArgs) -> anyhow::Result<()> {
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating the output folder {}", args.out.display()))?;
    let state = args.out.join("checkpoint").join("state.json");
    anyhow::ensure!(
        !args.resume || navagent_gpu::train::checkpoint::resumable(&args.out.join("checkpoint")).is_some(),
        "--resume: {} does not exist (no checkpoint was written in --out {}); run without --resume to start",
        state.display(),
        args.out.display()
    );
    let model_path = match &args.model {
        Some(p) => p.clone(),
        None => super::navagent::default_model()?,
    };
    let gpu = Gpu::new(&args.adapter.config())?;
    let llm = Llama::load(gpu, &model_path, &LoadOptions::default())
        .with_context(|| format!("loading {}", model_path.display()))?;
    let opts = options(args, llm.config.n_layers)?;
    opts.adapter
        .check(&llm.config)
        .map_err(|e| anyhow::anyhow!("{e}"))?;

    let (examples, data_summary) = match args.task {
        TrainTask::Navigation => navigation_examples(args, &llm, &opts)?,
        TrainTask::Landmarks => landmark_examples(args, &llm)?,
    };
    std::fs::write(args.out.join("data.txt"), data_summary.join("\n") + "\n")
        .with_context(|| format!("writing {}", args.out.join("data.txt").display()))?;
    anyhow::ensure!(!examples.is_empty(), "no training sequences are left");

    let hidden_dir = args.out.join("hidden");
    std::fs::create_dir_all(&hidden_dir)?;
    let mut trainer = Trainer::new(&llm, opts, examples.len(), Some(hidden_dir))?;
    let checkpoint = args.out.join("checkpoint");
    let log_path = args.out.join("log.csv");
    let mut losses = Vec::new();
    if args.resume {
        trainer
            .resume(&checkpoint)
            .with_context(|| format!("resuming from {}", checkpoint.display()))?;
        losses = kept_log_rows(&log_path, trainer.step)?;
        eprintln!("resumed at step {}", trainer.step);
    } else {
        std::fs::write(&log_path, format!("{LOG_HEADER}\n"))
            .with_context(|| format!("writing {}", log_path.display()))?;
    }
    let mut log = std::fs::OpenOptions::new().append(true).open(&log_path)?;
    let mut validation = Validation::open(args)?;
    let total = trainer.total_steps();
    let bar = step_bar(total as u64, args.quiet);
    let plain_log = !args.quiet && bar.is_hidden();
    bar.set_position(trainer.step as u64);
    let t0 = Instant::now();
    let mut done_tokens = 0usize;
    while !trainer.finished() {
        let s: StepLog = trainer.train_step(&examples)?;
        done_tokens += s.tokens;
        let elapsed = t0.elapsed().as_secs_f64();
        let tps = done_tokens as f64 / elapsed.max(1e-9);
        writeln!(
            log,
            "{},{},{:.6},{:.6e},{:.6},{},{:.1},{:.1},{:.6},{:.6}",
            s.step,
            s.epoch,
            s.loss,
            s.lr,
            s.grad_norm,
            s.tokens,
            tps,
            elapsed,
            s.lm_loss,
            s.map_loss
        )?;
        log.flush()?;
        losses.push(s.loss);
        bar.set_message(format!("loss {:.4}  {tps:.0} tok/s", s.loss));
        bar.set_position(s.step as u64);
        if plain_log {
            // Not a terminal (nohup, CI): one line a step instead of a bar.
            eprintln!(
                "step {}/{total} loss {:.4} lr {:.2e} {tps:.0} tok/s",
                s.step, s.loss, s.lr
            );
        }
        if s.step.is_multiple_of(args.checkpoint_every.max(1)) || trainer.finished() {
            trainer.save_checkpoint(&checkpoint)?;
            plot_loss(&losses, &args.out.join("loss.png"))?;
        }
        if let Some(v) = validation.as_mut() {
            if s.step.is_multiple_of(args.val_every.max(1)) || trainer.finished() {
                let dir = args.out.join("val_lora");
                save_peft(
                    &llm.gpu,
                    &llm.config,
                    &trainer.params,
                    &dir,
                    &model_path.display().to_string(),
                )?;
                let map = trainer.map.as_ref().map(|m| &m.encoder);
                let m = v.run(&llm.gpu, &model_path, &dir, map, s.step, &args.out)?;
                bar.println(format!(
                    "step {}: validation on {} episodes TC {:.1} SPD {:.2} KPA {:.1}",
                    s.step, m.episodes, m.tc, m.spd, m.kpa
                ));
                if plain_log {
                    eprintln!(
                        "step {}: validation TC {:.1} SPD {:.2} KPA {:.1}",
                        s.step, m.tc, m.spd, m.kpa
                    );
                }
            }
        }
    }
    bar.finish_and_clear();
    if llm.gpu.is_profiling() {
        eprintln!(
            "{}",
            navagent_gpu::gpu::format_kernel_times(&llm.gpu.kernel_times(false))
        );
    }
    let lora_dir = args.out.join("lora");
    save_peft(
        &llm.gpu,
        &llm.config,
        &trainer.params,
        &lora_dir,
        &model_path.display().to_string(),
    )?;
    if let Some(m) = &trainer.map {
        let path = args.out.join("map.safetensors");
        m.encoder.save(&llm.gpu, &path)?;
        println!("map encoder + projector in {}", path.display());
    }
    println!(
        "{} steps; last loss {:.4}; adapter in {}, log in {}",
        trainer.step,
        losses.last().copied().unwrap_or(f64::NAN),
        lora_dir.display(),
        log_path.display()
    );
    Ok(())
}

/// Steps done, loss, tokens/s and ETA on stderr when it is a terminal.
fn step_bar(total: u64, quiet: bool) -> indicatif::ProgressBar {
    use std::io::IsTerminal;
    let target = if !quiet && std::io::stderr().is_terminal() {
        indicatif::ProgressDrawTarget::stderr()
    } else {
        indicatif::ProgressDrawTarget::hidden()
    };
    let bar = indicatif::ProgressBar::with_draw_target(Some(total), target);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{bar:30} {pos}/{len} steps {msg} ETA {eta}")
            .expect("static template"),
    );
    bar
}

/// Rows of an earlier run's log up to `step` (rewritten without the rows after it, which the
/// resumed run repeats); returns their losses.
fn kept_log_rows(path: &Path, step: usize) -> anyhow::Result<Vec<f64>> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("reading {} to resume", path.display()))?;
    let mut kept = vec![LOG_HEADER.to_string()];
    let mut losses = Vec::new();
    for line in text.lines().skip(1) {
        let mut f = line.split(',');
        let (Some(s), _, Some(l)) = (f.next(), f.next(), f.next()) else {
            continue;
        };
        match (s.parse::<usize>(), l.parse::<f64>()) {
            (Ok(s), Ok(l)) if s <= step => {
                kept.push(line.to_string());
                losses.push(l);
            }
            _ => {}
        }
    }
    let tmp = path.with_extension("partial");
    std::fs::write(&tmp, kept.join("\n") + "\n")?;
    std::fs::rename(&tmp, path)?;
    Ok(losses)
}
