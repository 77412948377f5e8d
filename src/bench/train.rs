//! The training benchmark (`cargo bench --bench train`, `navagent-gpu bench train`).
//!
//! 1. Throughput: one full LoRA optimizer step of SmolLM2 (what `Trainer::train_step` does:
//!    forward and backward through the trained layers, the LM head and loss on the last rows,
//!    the global gradient norm and AdamW over every adapter tensor) on one 384-token sequence,
//!    against the engine's own prefill of the same tokens through `Llama::forward` in the same
//!    run. `ratio` = train tokens/s ÷ prefill tokens/s (LoRA training costs about two
//!    forwards plus the attention recompute, so the goal is ≥ 0.4).
//! 2. Backward kernels beside their forwards, on the shapes that training dispatches (T = 384)
//!    (`bench::train_pairs`).
use std::ops::Range;
use std::time::Instant;

use super::train_pairs::{
    attention_flops, linear_pair, pair_cases, time_pair, LOSS_ROWS, RANK, SEQ_LEN,
};
use super::{median, BenchOptions, BenchResult};
use crate::agent::teacher_forcing::TeacherSequence;
use crate::gpu::DType;
use crate::model::llama::training::Projection;
use crate::model::llama::{Llama, LlamaConfig, LogitRows, SeqInput};
use crate::train::{AdapterSpec, Example, TrainOptions, Trainer};

/// Top layers to train in `cargo bench --bench train` (default: all of them).
pub const TRAIN_LAYERS_ENV: &str = "NAVAGENT_BENCH_TRAIN_LAYERS";
const ALPHA: f32 = 16.0;
const TARGETS: [Projection; 2] = [Projection::Q, Projection::V];
/// The text benches/llm.rs builds its prompt from, so the two benches see the same tokens.
const TEXT: &str = "Go straight to the intersection with the red awning, turn left, pass two \
    blocks of brownstones and stop at the corner where a blue mailbox stands beside the bakery. ";

#[derive(Clone, Debug)]
pub struct TrainBenchOptions {
    /// Train the top K layers (None: all).
    pub train_layers: Option<usize>,
    /// Timed optimizer steps (and prefills), after warm-up; the median is reported.
    pub step_repeats: usize,
    /// Warm-up and repeats of the kernel pairs.
    pub kernels: BenchOptions,
}

impl Default for TrainBenchOptions {
    fn default() -> Self {
        Self {
            train_layers: None,
            step_repeats: 3,
            // Fewer than the kernel table's 7: the whole bench should stay near 5 minutes here.
            kernels: BenchOptions {
                repeats: 3,
                ..Default::default()
            },
        }
    }
}

/// The throughput row: a BenchResult (train step vs prefill) plus the per-token figures.
#[derive(Clone, Debug)]
pub struct TrainThroughput {
    /// Its shape names the trained layers and the tokens: "smollm2 L30 r8 q,v T384".
    pub row: BenchResult,
    pub repeats: usize,
    pub train_tokens_per_s: f64,
    pub prefill_tokens_per_s: f64,
    /// Process CPU seconds (device workers included, core-keeper spinners left out): steadier
    /// than wall time on a shared machine.
    pub train_cpu_seconds: f64,
    pub prefill_cpu_seconds: f64,
    pub final_loss: f64,
    /// Device buffers and textures created per timed optimizer step (see gpu::buffer_pool).
    pub buffers_per_step: f64,
    pub textures_per_step: f64,
}

impl TrainThroughput {
    pub fn json(&self) -> String {
        let mut v: serde_json::Value = serde_json::from_str(&self.row.json()).expect("own JSON");
        let extra = serde_json::json!({
            "repeats": self.repeats,
            "train_tokens_per_s": self.train_tokens_per_s,
            "prefill_tokens_per_s": self.prefill_tokens_per_s,
            "train_cpu_seconds": self.train_cpu_seconds,
            "prefill_cpu_seconds": self.prefill_cpu_seconds,
            "loss": self.final_loss,
            "buffers_per_step": self.buffers_per_step,
            "textures_per_step": self.textures_per_step,
        });
        if let (Some(o), serde_json::Value::Object(e)) = (v.as_object_mut(), extra) {
            o.extend(e);
        }
        v.to_string()
    }

    pub fn line(&self) -> String {
        format!(
            "{} | train {:.1} tok/s, prefill {:.1} tok/s (median of {}); {:.1} buffers and {:.1} \
             textures created per step",
            self.row.line(),
            self.train_tokens_per_s,
            self.prefill_tokens_per_s,
            self.repeats,
            self.buffers_per_step,
            self.textures_per_step
        )
    }
}

/// Time only the kernel pairs (see [`run`]).
pub const PAIRS_ONLY_ENV: &str = "NAVAGENT_BENCH_PAIRS_ONLY";

/// Both parts, each row printed as it comes (JSON or a table line): the optimizer step first
/// (the headline figure), then the kernel pairs.
pub fn run(
    llm: &Llama,
    opts: &TrainBenchOptions,
    json: bool,
    mut print: impl FnMut(String),
) -> anyhow::Result<()> {
    // NAVAGENT_BENCH_PAIRS_ONLY skips the minute-long optimizer step to time kernel pairs
    // alone: "1" times them all, any other value only pairs whose backward kernel it names.
    let pairs_only = std::env::var(PAIRS_ONLY_ENV).ok().filter(|v| v != "0");
    if pairs_only.is_none() {
        let step = train_throughput(llm, opts)?;
        print(if json { step.json() } else { step.line() });
    }
    let wanted = pairs_only.filter(|v| v != "1");
    let mut cases = pair_cases();
    if wanted.is_some() {
        // The q|k|v shape in linear_input_grad's other dtypes, to compare them with qmatmul.
        let (t, h, qkv) = (SEQ_LEN, 576, 960);
        for dtype in [DType::Q4_0, DType::F16, DType::F32] {
            cases.push(linear_pair("q|k|v", dtype, t, qkv, h));
        }
    }
    for case in cases {
        if wanted.as_deref().is_some_and(|k| k != case.backward.name) {
            continue;
        }
        let r = time_pair(&llm.gpu, &case, &opts.kernels)?;
        print(if json { r.json() } else { r.line() });
    }
    Ok(())
}

/// The SEQ_LEN token ids of the benchmark sequence.
fn sequence_tokens(llm: &Llama) -> anyhow::Result<Vec<u32>> {
    let tok = llm.tokenizer.as_ref();
    let tok = tok.ok_or_else(|| anyhow::anyhow!("the training benchmark needs a tokenizer"))?;
    let mut ids = tok.encode(&TEXT.repeat(24))?;
    anyhow::ensure!(ids.len() >= SEQ_LEN, "{} tokens, want {SEQ_LEN}", ids.len());
    ids.truncate(SEQ_LEN);
    Ok(ids)
}

/// Median wall and CPU seconds of `step` over `repeats` calls (warm-up is the caller's).
fn time_steps(
    repeats: usize,
    mut step: impl FnMut() -> anyhow::Result<()>,
) -> anyhow::Result<(f64, f64)> {
    let (mut wall, mut cpu) = (Vec::new(), Vec::new());
    for _ in 0..repeats.max(1) {
        let (t, c) = (Instant::now(), super::process_cpu_secs());
        step()?;
        wall.push(t.elapsed().as_secs_f64());
        cpu.push(super::process_cpu_secs() - c);
    }
    Ok((median(wall), median(cpu)))
}

/// One optimizer step on the top `train_layers` layers vs a prefill of the same tokens.
pub fn train_throughput(llm: &Llama, opts: &TrainBenchOptions) -> anyhow::Result<TrainThroughput> {
    let (c, n) = (&llm.config, llm.config.n_layers);
    let k = opts.train_layers.unwrap_or(n);
    anyhow::ensure!(
        (1..=n).contains(&k),
        "train layers {k}: the model has {n} (give 1..={n})"
    );
    let ids = sequence_tokens(llm)?;
    let t = ids.len();
    // Row r predicts token r + 1: the last LOSS_ROWS rows that have a next token.
    let rows: Range<usize> = t - 1 - LOSS_ROWS..t - 1;
    let sequence = TeacherSequence {
        tokens: ids.clone(),
        loss_rows: rows.clone().map(|r| r as u32).collect(),
        targets: rows.map(|r| ids[r + 1]).collect(),
        actions: Vec::new(),
        map_slots: Vec::new(),
    };
    let examples = [Example {
        id: "bench".into(),
        sequence,
        maps: Vec::new(),
        target_weights: Vec::new(),
    }];
    let train_opts = |layers: Range<usize>| TrainOptions {
        adapter: AdapterSpec {
            rank: RANK,
            alpha: ALPHA,
            dropout: 0.0,
            targets: TARGETS.to_vec(),
            layers,
        },
        batch_size: 1,
        // One step per epoch: enough epochs that the schedule never runs past its end.
        epochs: opts.step_repeats + 2,
        ..TrainOptions::default()
    };
    // Warm-up: one step of a trainer on layer 0 alone compiles every pipeline a step
    // dispatches (all layers have the same shapes, and layer 0 needs no frozen forward),
    // for a fraction of a whole step's cost: a 30-layer step takes about a minute here.
    Trainer::new(llm, train_opts(0..1), 1, None)?.train_step(&examples)?;
    let mut trainer = Trainer::new(llm, train_opts(n - k..n), 1, None)?;
    if k < n {
        // The first step also runs the frozen layers below (once, then kept): untimed.
        trainer.train_step(&examples)?;
    }
    let mut loss = f64::NAN;
    let before = llm.gpu.allocation_stats();
    let (train_s, train_cpu) = time_steps(opts.step_repeats, || {
        loss = trainer.train_step(&examples)?.loss;
        Ok(())
    })?;
    let made = llm.gpu.allocation_stats().since(&before);
    let per_step = |n: u64| n as f64 / opts.step_repeats.max(1) as f64;
    drop(trainer);
    let prefill = || -> anyhow::Result<()> {
        let mut cache = llm.new_cache(1, t)?;
        llm.forward(&mut cache, &[SeqInput::tokens(&ids)], LogitRows::Last, None)?;
        Ok(())
    };
    // Warm-up first: the inference path's pipelines differ from the training blocks'.
    prefill()?;
    let (prefill_s, prefill_cpu) = time_steps(opts.step_repeats, prefill)?;
    let (train_flops, prefill_flops) = step_flops(c, k, t);
    let names = TARGETS.map(|p| p.peft_name().trim_end_matches("_proj"));
    let row = BenchResult {
        kernel: "train",
        shape: format!("smollm2 L{k} r{RANK} {} T{t}", names.join(",")),
        adapter: llm.gpu.info.name.clone(),
        seconds: train_s,
        gflops: train_flops / train_s / 1e9,
        gbps: 0.0, // not estimated for a whole step
        baseline: "prefill",
        baseline_seconds: prefill_s,
        baseline_gflops: prefill_flops / prefill_s / 1e9,
        // Same tokens on both sides, so the tokens/s ratio is the inverse time ratio.
        ratio: prefill_s / train_s,
    };
    Ok(TrainThroughput {
        row,
        repeats: opts.step_repeats,
        train_tokens_per_s: t as f64 / train_s,
        prefill_tokens_per_s: t as f64 / prefill_s,
        train_cpu_seconds: train_cpu,
        prefill_cpu_seconds: prefill_cpu,
        final_loss: loss,
        buffers_per_step: per_step(made.buffers_created),
        textures_per_step: per_step(made.textures_created),
    })
}

/// Matmul flops of one optimizer step on the top `k` layers and of a full prefill
/// (elementwise work left out). The frozen weights' backward is dX only (as many flops as
/// their forward); each adapter's backward is dA, dB, du and dX (twice its forward).
fn step_flops(c: &LlamaConfig, k: usize, t: usize) -> (f64, f64) {
    let (h, q, kv, inter) = (c.hidden, c.q_dim(), c.kv_dim(), c.intermediate);
    let linear = 2.0 * t as f64 * (h * (q + 2 * kv) + q * h + 2 * h * inter + inter * h) as f64;
    let (att_f, att_b) = attention_flops(t, c.n_heads, c.head_dim);
    let lora_shape = |p: &Projection| p.shape(c).0 + p.shape(c).1;
    let lora: f64 = TARGETS
        .iter()
        .map(|p| 2.0 * (t * RANK * lora_shape(p)) as f64)
        .sum();
    let head = 2.0 * (LOSS_ROWS * h * c.vocab) as f64;
    let train = k as f64 * (2.0 * linear + att_f + att_b + 3.0 * lora) + 2.0 * head;
    let prefill = c.n_layers as f64 * (linear + att_f) + 2.0 * (h * c.vocab) as f64;
    (train, prefill)
}
