//! The training benchmark (`cargo bench --bench train`, `navagent-gpu bench train`).
//!
//! 1. Throughput: one full LoRA optimizer step of SmolLM2 (what `Trainer::train_step` does:
//!    forward and backward through the trained layers, the LM head and loss on the last rows,
//!    the global gradient norm and AdamW over every adapter tensor) on one 384-token sequence,
//!    against the engine's own prefill of the same tokens through `Llama::forward` in the same
//!    run. `ratio` = train tokens/s ÷ prefill tokens/s (LoRA training costs about two
//!    forwards plus the attention recompute, so the goal is ≥ 0.4).
//! 2. Backward kernels beside their forwards, on the shapes that training dispatches (T = 384).
//!    Here `ratio` = backward seconds ÷ forward seconds (note: the inverse of the kernel
//!    table's speed-up ratio), and each side's GFLOP/s counts only the work it does.
use std::ops::Range;
use std::time::Instant;

use super::{median, time_device, BenchOptions, BenchResult, DeviceWork};
use crate::agent::teacher_forcing::TeacherSequence;
use crate::gpu::kernels::attention::{attention_with_lse, AttentionOptions};
use crate::gpu::kernels::attention_backward::attention_backward;
use crate::gpu::kernels::elementwise::{swiglu, swiglu_backward};
use crate::gpu::kernels::matmul::{matmul, MatmulOptions};
use crate::gpu::kernels::matmul_backward::{linear_input_grad, matmul_product, ProductOptions};
use crate::gpu::kernels::norm::{rms_norm, rms_norm_backward};
use crate::gpu::kernels::qmatmul::{qmatmul, QMatmulOptions};
use crate::gpu::kernels::softmax::{cross_entropy, softmax, SoftmaxOptions};
use crate::gpu::{core_keeper, DType, Gpu, GpuResult, Recorder, Tensor};
use crate::model::llama::training::Projection;
use crate::model::llama::{Llama, LlamaConfig, LogitRows, SeqInput};
use crate::rng::SplitMix64;
use crate::train::{AdapterSpec, Example, TrainOptions, Trainer};

/// Top layers to train in `cargo bench --bench train` (default: all of them).
pub const TRAIN_LAYERS_ENV: &str = "NAVAGENT_BENCH_TRAIN_LAYERS";
/// Sequence length of both the step and the prefill baseline (a long teacher-forced episode).
pub const SEQ_LEN: usize = 384;
/// Rows that carry loss: the action words at the end of an episode's prompt.
pub const LOSS_ROWS: usize = 32;
const RANK: usize = 8;
const ALPHA: f32 = 16.0;
const TARGETS: [Projection; 2] = [Projection::Q, Projection::V];
/// The text benches/llm.rs builds its prompt from, so the two benches see the same tokens.
const TEXT: &str = "Go straight to the intersection with the red awning, turn left, pass two \
    blocks of brownstones and stop at the corner where a blue mailbox stands beside the bakery. ";

#[derive(Clone, Debug)]
pub struct TrainBenchOptions {
    /// Train the top K layers (None: all).
    pub train_layers: Option<usize>,
    /// Timed optimizer steps (and prefills) after one warm-up each; the median is reported.
    pub step_repeats: usize,
    /// Warm-up and repeats of the kernel pairs.
    pub kernels: BenchOptions,
}

impl Default for TrainBenchOptions {
    fn default() -> Self {
        Self {
            train_layers: None,
            step_repeats: 3,
            kernels: BenchOptions {
                warmup: 2,
                repeats: 5,
            },
        }
    }
}

/// The throughput row: a BenchResult (train step vs prefill) plus the per-token figures.
#[derive(Clone, Debug)]
pub struct TrainThroughput {
    pub row: BenchResult,
    pub tokens: usize,
    pub train_layers: usize,
    pub repeats: usize,
    pub train_tokens_per_s: f64,
    pub prefill_tokens_per_s: f64,
    /// Process CPU seconds (device workers included, core-keeper spinners left out): steadier
    /// than wall time on a shared machine.
    pub train_cpu_seconds: f64,
    pub prefill_cpu_seconds: f64,
    pub final_loss: f64,
}

impl TrainThroughput {
    pub fn json(&self) -> String {
        let mut v: serde_json::Value = serde_json::from_str(&self.row.json()).expect("own JSON");
        let extra = serde_json::json!({
            "tokens": self.tokens,
            "train_layers": self.train_layers,
            "repeats": self.repeats,
            "train_tokens_per_s": self.train_tokens_per_s,
            "prefill_tokens_per_s": self.prefill_tokens_per_s,
            "train_cpu_seconds": self.train_cpu_seconds,
            "prefill_cpu_seconds": self.prefill_cpu_seconds,
            "loss": self.final_loss,
        });
        if let (Some(o), serde_json::Value::Object(e)) = (v.as_object_mut(), extra) {
            o.extend(e);
        }
        v.to_string()
    }

    pub fn line(&self) -> String {
        format!(
            "{} | train {:.1} tok/s, prefill {:.1} tok/s (median of {})",
            self.row.line(),
            self.train_tokens_per_s,
            self.prefill_tokens_per_s,
            self.repeats
        )
    }
}

/// One benchmark row, for printing.
pub enum TrainRow {
    Throughput(TrainThroughput),
    Pair(BenchResult),
}

impl TrainRow {
    pub fn json(&self) -> String {
        match self {
            TrainRow::Throughput(t) => t.json(),
            TrainRow::Pair(r) => r.json(),
        }
    }
    pub fn line(&self) -> String {
        match self {
            TrainRow::Throughput(t) => t.line(),
            TrainRow::Pair(r) => r.line(),
        }
    }
}

/// Both parts: the optimizer step first (the headline figure), then the kernel pairs.
pub fn run(
    llm: &Llama,
    opts: &TrainBenchOptions,
    mut report: impl FnMut(&TrainRow),
) -> anyhow::Result<()> {
    report(&TrainRow::Throughput(train_throughput(llm, opts)?));
    for case in pair_cases() {
        report(&TrainRow::Pair(time_pair(&llm.gpu, &case, &opts.kernels)?));
    }
    Ok(())
}

/// The 384 token ids of the benchmark sequence.
pub fn sequence_tokens(llm: &Llama) -> anyhow::Result<Vec<u32>> {
    let tok = llm
        .tokenizer
        .as_ref()
        .ok_or_else(|| anyhow::anyhow!("the training benchmark needs the model's tokenizer"))?;
    let mut ids = tok.encode(&TEXT.repeat(24))?;
    anyhow::ensure!(
        ids.len() >= SEQ_LEN,
        "the benchmark text gave {} tokens, fewer than {SEQ_LEN}",
        ids.len()
    );
    ids.truncate(SEQ_LEN);
    Ok(ids)
}

/// Median wall and CPU seconds of `step` over `repeats` calls, after one warm-up call.
fn time_steps(
    repeats: usize,
    mut step: impl FnMut() -> anyhow::Result<()>,
) -> anyhow::Result<(f64, f64)> {
    step()?;
    let (mut wall, mut cpu) = (Vec::new(), Vec::new());
    for _ in 0..repeats.max(1) {
        let (t, c) = (Instant::now(), cpu_secs());
        step()?;
        wall.push(t.elapsed().as_secs_f64());
        cpu.push(cpu_secs() - c);
    }
    Ok((median(wall), median(cpu)))
}

/// One optimizer step on the top `train_layers` layers vs a prefill of the same tokens.
pub fn train_throughput(llm: &Llama, opts: &TrainBenchOptions) -> anyhow::Result<TrainThroughput> {
    let c = &llm.config;
    let k = opts.train_layers.unwrap_or(c.n_layers);
    anyhow::ensure!(
        (1..=c.n_layers).contains(&k),
        "--train-layers {k}: the model has {} layers (give 1..={})",
        c.n_layers,
        c.n_layers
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
    }];
    let layers = c.n_layers - k..c.n_layers;
    let train_opts = TrainOptions {
        adapter: AdapterSpec {
            rank: RANK,
            alpha: ALPHA,
            targets: TARGETS.to_vec(),
            layers: layers.clone(),
        },
        batch_size: 1,
        // One step per epoch: enough epochs that the schedule never runs past its end.
        epochs: opts.step_repeats + 1,
        ..TrainOptions::default()
    };
    let mut trainer = Trainer::new(llm, train_opts, 1, None)?;
    let mut loss = f64::NAN;
    // The warm-up step also computes (and keeps) the frozen layers' hidden states.
    let (train_s, train_cpu) = time_steps(opts.step_repeats, || {
        loss = trainer.train_step(&examples)?.loss;
        Ok(())
    })?;
    drop(trainer);
    let (prefill_s, prefill_cpu) = time_steps(opts.step_repeats, || {
        let mut cache = llm.new_cache(1, t)?;
        llm.forward(&mut cache, &[SeqInput::tokens(&ids)], LogitRows::Last, None)?;
        Ok(())
    })?;
    let (train_flops, prefill_flops) = step_flops(c, k, t);
    let names: Vec<&str> = TARGETS
        .iter()
        .map(|p| p.peft_name().trim_end_matches("_proj"))
        .collect();
    let row = BenchResult {
        kernel: "train",
        shape: format!("smollm2 L{k} r{RANK} {} T{t}", names.join(",")),
        adapter: llm.gpu.info.name.clone(),
        seconds: train_s,
        gflops: train_flops / train_s / 1e9,
        gbps: 0.0,
        baseline: "prefill",
        baseline_seconds: prefill_s,
        baseline_gflops: prefill_flops / prefill_s / 1e9,
        // Same tokens on both sides, so the tokens/s ratio is the inverse time ratio.
        ratio: prefill_s / train_s,
    };
    Ok(TrainThroughput {
        row,
        tokens: t,
        train_layers: k,
        repeats: opts.step_repeats,
        train_tokens_per_s: t as f64 / train_s,
        prefill_tokens_per_s: t as f64 / prefill_s,
        train_cpu_seconds: train_cpu,
        prefill_cpu_seconds: prefill_cpu,
        final_loss: loss,
    })
}

/// Causal (query, key) pairs of a T-row sequence.
fn causal_pairs(t: usize) -> f64 {
    (t * (t + 1) / 2) as f64
}

/// Attention flops, forward (QKᵀ and PV: 4 per pair and dim) and backward (the flash
/// backward recomputes QKᵀ, then dV, dP, dQ, dK: 10 per pair and dim).
fn attention_flops(t: usize, heads: usize, head_dim: usize) -> (f64, f64) {
    let per_dim = causal_pairs(t) * (heads * head_dim) as f64;
    (4.0 * per_dim, 10.0 * per_dim)
}

/// Matmul flops of one optimizer step on the top `k` layers and of a full prefill
/// (elementwise work left out). The frozen weights' backward is dX only (as many flops as
/// their forward); each adapter's backward is dA, dB, du and dX (twice its forward).
fn step_flops(c: &LlamaConfig, k: usize, t: usize) -> (f64, f64) {
    let (h, q, kv, inter) = (c.hidden, c.q_dim(), c.kv_dim(), c.intermediate);
    let linear = 2.0 * t as f64 * (h * (q + 2 * kv) + q * h + 2 * h * inter + inter * h) as f64;
    let (att_f, att_b) = attention_flops(t, c.n_heads, c.head_dim);
    let lora: f64 = TARGETS
        .iter()
        .map(|p| {
            let (out, inp) = p.shape(c);
            2.0 * (t * RANK * (inp + out)) as f64
        })
        .sum();
    let head = 2.0 * (LOSS_ROWS * h * c.vocab) as f64;
    let train = k as f64 * (2.0 * linear + att_f + att_b + 3.0 * lora) + 2.0 * head;
    let prefill = c.n_layers as f64 * (linear + att_f) + 2.0 * (h * c.vocab) as f64;
    (train, prefill)
}

/// CPU seconds of this process's threads so far, leaving out core_keeper's spinning threads
/// (they only use cores the device's workers leave idle), as benches/llm.rs counts them.
fn cpu_secs() -> f64 {
    let Ok(tasks) = std::fs::read_dir("/proc/self/task") else {
        return 0.0;
    };
    let mut ticks = 0.0;
    for task in tasks.flatten() {
        let comm = std::fs::read_to_string(task.path().join("comm")).unwrap_or_default();
        if comm.starts_with(core_keeper::THREAD_PREFIX) {
            continue;
        }
        let s = std::fs::read_to_string(task.path().join("stat")).unwrap_or_default();
        // utime and stime: fields 14 and 15, counted after the parenthesised command name.
        let f: Vec<&str> = s
            .rsplit(')')
            .next()
            .unwrap_or("")
            .split_whitespace()
            .collect();
        let tick = |i: usize| f.get(i).and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0);
        ticks += tick(11) + tick(12);
    }
    ticks / 100.0
}

/// A forward launcher and its backward on one shape. Flops and bytes are per call.
pub struct PairCase {
    pub backward: &'static str,
    pub forward: &'static str,
    pub shape: String,
    pub forward_flops: f64,
    pub backward_flops: f64,
    pub forward_bytes: f64,
    pub backward_bytes: f64,
    /// Uploads the operands once and returns (forward, backward) work.
    pub build: Box<dyn Fn(&Gpu) -> GpuResult<(DeviceWork, DeviceWork)>>,
}

/// Times both sides of `case` on the device, forward first.
pub fn time_pair(gpu: &Gpu, case: &PairCase, opts: &BenchOptions) -> GpuResult<BenchResult> {
    let (mut fwd, mut bwd) = (case.build)(gpu)?;
    let f = time_device(gpu, &mut fwd, opts)?;
    let b = time_device(gpu, &mut bwd, opts)?;
    Ok(BenchResult {
        kernel: case.backward,
        shape: case.shape.clone(),
        adapter: gpu.info.name.clone(),
        seconds: b,
        gflops: case.backward_flops / b / 1e9,
        gbps: case.backward_bytes / b / 1e9,
        baseline: case.forward,
        baseline_seconds: f,
        baseline_gflops: case.forward_flops / f / 1e9,
        ratio: b / f,
    })
}

fn data(seed: u64, n: usize) -> Vec<f32> {
    SplitMix64::new(seed).vec_f32(n)
}

fn f32_tensor(gpu: &Gpu, seed: u64, shape: &[usize]) -> GpuResult<Tensor> {
    Tensor::from_f32(gpu, shape, &data(seed, shape.iter().product()))
}

/// Random GGUF blocks (Q4_1 or Q8_0: SmolLM2's projections and its tied LM head), uploaded
/// as the model loader does.
fn ggml_weight(gpu: &Gpu, dtype: DType, out: usize, inp: usize) -> GpuResult<Tensor> {
    let mut rng = SplitMix64::new(3);
    let blocks = out * inp / 32;
    let mut bytes = Vec::with_capacity(blocks * dtype.ggml_block_bytes());
    for _ in 0..blocks {
        let d = half::f16::from_f32(rng.uniform(0.001, 0.05) as f32);
        bytes.extend_from_slice(&d.to_le_bytes());
        let quants = if dtype == DType::Q4_1 {
            let min = half::f16::from_f32(rng.uniform(-0.2, 0.2) as f32);
            bytes.extend_from_slice(&min.to_le_bytes());
            16
        } else {
            32
        };
        bytes.extend((0..quants).map(|_| (rng.next_u64() & 0xff) as u8));
    }
    Ok(Tensor::from_ggml_blocks(gpu, &[out, inp], dtype, &bytes)?.into_weight(gpu))
}

/// qmatmul x·Wᵀ vs linear_input_grad dY·W (dX only: the base weights are frozen).
fn linear_pair(name: &str, dtype: DType, rows: usize, out: usize, inp: usize) -> PairCase {
    let flops = 2.0 * (rows * out * inp) as f64;
    let w_bytes = (out * inp / 32 * dtype.ggml_block_bytes()) as f64;
    let act = 4.0 * (rows * (out + inp)) as f64;
    PairCase {
        backward: "linear_input_grad",
        forward: "qmatmul",
        shape: format!("{name} {rows}x{inp}->{out} {}", dtype.name()),
        forward_flops: flops,
        backward_flops: flops,
        forward_bytes: w_bytes + act,
        backward_bytes: w_bytes + act,
        build: Box::new(move |gpu| {
            let w = ggml_weight(gpu, dtype, out, inp)?;
            let x = f32_tensor(gpu, 1, &[rows, inp])?;
            let dy = f32_tensor(gpu, 2, &[rows, out])?;
            let w2 = w.clone();
            Ok((
                Box::new(move |rec: &mut Recorder| {
                    qmatmul(rec, &x, &w, QMatmulOptions::default()).map(drop)
                }) as DeviceWork,
                Box::new(move |rec: &mut Recorder| linear_input_grad(rec, &dy, &w2, None).map(drop))
                    as DeviceWork,
            ))
        }),
    }
}

/// A LoRA product: forward `matmul` a [m, k] · b [n, k]ᵀ vs its weight gradient
/// `matmul_product` with transpose_a, accumulated in place as the trainer does
/// (dA += duᵀ·x is [r, in] from [T, r] and [T, in]; dB += dYᵀ·u is [out, r]).
fn lora_pair(name: &str, m: usize, k: usize, n: usize, grad: (usize, usize, usize)) -> PairCase {
    let (gm, gk, gn) = grad;
    PairCase {
        backward: "matmul_product",
        forward: "matmul",
        shape: format!("{name} {m}x{k}x{n} / Ta {gm}x{gk}x{gn}"),
        forward_flops: 2.0 * (m * k * n) as f64,
        backward_flops: 2.0 * (gm * gk * gn) as f64,
        forward_bytes: 4.0 * (m * k + n * k + m * n) as f64,
        backward_bytes: 4.0 * (gk * gm + gk * gn + 2 * gm * gn) as f64,
        build: Box::new(move |gpu| {
            let a = f32_tensor(gpu, 1, &[m, k])?;
            let b = f32_tensor(gpu, 2, &[n, k])?;
            let ga = f32_tensor(gpu, 3, &[gk, gm])?;
            let gb = f32_tensor(gpu, 4, &[gk, gn])?;
            let acc = Tensor::from_f32(gpu, &[gm, gn], &vec![0.0; gm * gn])?;
            let bt = MatmulOptions {
                transpose_b: true,
                ..Default::default()
            };
            let ta = ProductOptions {
                transpose_a: true,
                transpose_b: false,
            };
            Ok((
                Box::new(move |rec: &mut Recorder| matmul(rec, &a, &b, None, bt).map(drop))
                    as DeviceWork,
                Box::new(move |rec: &mut Recorder| {
                    matmul_product(rec, &ga, &gb, ta, Some(&acc)).map(drop)
                }) as DeviceWork,
            ))
        }),
    }
}

/// The pairs, on SmolLM2's shapes at T = 384 as the training dispatches them (fused q|k|v and
/// gate|up projections, the LM head on the loss rows only).
pub fn pair_cases() -> Vec<PairCase> {
    let (t, h, inter, vocab) = (SEQ_LEN, 576, 1536, 49152);
    let (heads, kv_heads, hd) = (9, 3, 64);
    let (q, kv) = (heads * hd, kv_heads * hd);
    let mut cases = Vec::new();

    let (att_f, att_b) = attention_flops(t, heads, hd);
    let (qb, kvb) = (4.0 * (t * q) as f64, 4.0 * (t * kv) as f64);
    cases.push(PairCase {
        backward: "attention_backward",
        forward: "attention_with_lse",
        shape: format!("T{t} h{heads}/{kv_heads} d{hd} causal"),
        forward_flops: att_f,
        backward_flops: att_b,
        // Forward: q, k, v in, out and lse out; backward: those in, dq, dk, dv out.
        forward_bytes: 2.0 * qb + 2.0 * kvb,
        backward_bytes: 4.0 * qb + 4.0 * kvb,
        build: Box::new(move |gpu| {
            let qt = f32_tensor(gpu, 1, &[1, t, heads, hd])?;
            let kt = f32_tensor(gpu, 2, &[1, t, kv_heads, hd])?;
            let vt = f32_tensor(gpu, 3, &[1, t, kv_heads, hd])?;
            let d_out = f32_tensor(gpu, 4, &[1, t, heads, hd])?;
            let opts = AttentionOptions {
                causal: true,
                scale: None,
                max_keys: None,
            };
            let mut rec = Recorder::new(gpu);
            let (out, lse) = attention_with_lse(&mut rec, &qt, &kt, &vt, None, opts)?;
            rec.submit();
            let (q2, k2, v2) = (qt.clone(), kt.clone(), vt.clone());
            Ok((
                Box::new(move |rec: &mut Recorder| {
                    attention_with_lse(rec, &qt, &kt, &vt, None, opts).map(drop)
                }) as DeviceWork,
                Box::new(move |rec: &mut Recorder| {
                    attention_backward(rec, &q2, &k2, &v2, &out, &lse, &d_out, None, opts).map(drop)
                }) as DeviceWork,
            ))
        }),
    });

    cases.push(linear_pair("q|k|v", DType::Q4_1, t, q + 2 * kv, h));
    cases.push(linear_pair("o (q_proj shape)", DType::Q4_1, t, h, q));
    cases.push(linear_pair("gate|up", DType::Q4_1, t, 2 * inter, h));
    cases.push(linear_pair("down", DType::Q4_1, t, h, inter));
    // SmolLM2's tied LM head is Q8_0 in the Q4_1 file; only the loss rows go through it.
    cases.push(linear_pair("lm_head", DType::Q8_0, LOSS_ROWS, vocab, h));

    let r = RANK;
    cases.push(lora_pair("lora q dA", t, h, r, (r, t, h)));
    cases.push(lora_pair("lora q dB", t, r, q, (q, t, r)));

    let n = (t * h) as f64;
    cases.push(PairCase {
        backward: "rms_norm_backward",
        forward: "rms_norm",
        shape: format!("{t}x{h}"),
        // Forward: x², sum, ·r, ·w; backward: r again, w·dy, its dot with x, the correction.
        forward_flops: 4.0 * n,
        backward_flops: 9.0 * n,
        forward_bytes: 8.0 * n,
        backward_bytes: 12.0 * n,
        build: Box::new(move |gpu| {
            let x = f32_tensor(gpu, 1, &[t, h])?;
            let w = f32_tensor(gpu, 2, &[h])?;
            let dy = f32_tensor(gpu, 3, &[t, h])?;
            let (x2, w2) = (x.clone(), w.clone());
            Ok((
                Box::new(move |rec: &mut Recorder| rms_norm(rec, &x, &w, 1e-5).map(drop))
                    as DeviceWork,
                Box::new(move |rec: &mut Recorder| {
                    rms_norm_backward(rec, &x2, &w2, &dy, 1e-5).map(drop)
                }) as DeviceWork,
            ))
        }),
    });

    let n = (t * inter) as f64;
    cases.push(PairCase {
        backward: "swiglu_backward",
        forward: "swiglu",
        shape: format!("{t}x{inter}"),
        // Sigmoid counted as 3 (exp, add, divide); backward adds both products' chain rules.
        forward_flops: 5.0 * n,
        backward_flops: 11.0 * n,
        forward_bytes: 12.0 * n,
        backward_bytes: 20.0 * n,
        build: Box::new(move |gpu| {
            let g = f32_tensor(gpu, 1, &[t, inter])?;
            let u = f32_tensor(gpu, 2, &[t, inter])?;
            let dy = f32_tensor(gpu, 3, &[t, inter])?;
            let (g2, u2) = (g.clone(), u.clone());
            Ok((
                Box::new(move |rec: &mut Recorder| swiglu(rec, &g, &u).map(drop)) as DeviceWork,
                Box::new(move |rec: &mut Recorder| swiglu_backward(rec, &g2, &u2, &dy).map(drop))
                    as DeviceWork,
            ))
        }),
    });

    let rows = LOSS_ROWS;
    let n = (rows * vocab) as f64;
    cases.push(PairCase {
        backward: "cross_entropy",
        forward: "softmax",
        shape: format!("{rows}x{vocab}"),
        // Softmax: max, subtract, exp, sum, divide; cross-entropy adds the one-hot and weight.
        forward_flops: 5.0 * n,
        backward_flops: 7.0 * n,
        forward_bytes: 8.0 * n,
        backward_bytes: 8.0 * n,
        build: Box::new(move |gpu| {
            let x = f32_tensor(gpu, 1, &[rows, vocab])?;
            let targets: Vec<u32> = (0..rows as u32).map(|i| i * 1531 % vocab as u32).collect();
            let tok = Tensor::from_u32(gpu, &[rows], &targets)?;
            let wt = Tensor::from_f32(gpu, &[rows], &vec![1.0 / rows as f32; rows])?;
            let x2 = x.clone();
            Ok((
                Box::new(move |rec: &mut Recorder| {
                    softmax(rec, &x, SoftmaxOptions::default()).map(drop)
                }) as DeviceWork,
                Box::new(move |rec: &mut Recorder| cross_entropy(rec, &x2, &tok, &wt).map(drop))
                    as DeviceWork,
            ))
        }),
    });
    cases
}
