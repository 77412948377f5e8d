//! The training loop: teacher-forced episodes, LoRA on the top layers of the LLM, AdamW on the
//! device with clipping by global norm and a warmup + cosine schedule. Everything that decides
//! the next step (parameters, Adam moments, step, data order) is a function of the seed and the
//! checkpoint, so a resumed run repeats an uninterrupted one bit for bit on one adapter.
use std::collections::HashMap;
use std::path::{Path, PathBuf};

use crate::agent::teacher_forcing::TeacherSequence;
use crate::gpu::kernels::optimizer::{
    adamw_step, fill_zero, sum_of_squares, warmup_cosine_lr, AdamW,
};
use crate::gpu::{Recorder, Tensor};
use crate::model::error::{write_err, ModelError, ModelResult};
use crate::model::llama::training::{LoraSet, LossTargets};
use crate::model::llama::Llama;
use crate::rng::SplitMix64;

use super::adapter::{init_lora, zeros_like, AdapterSpec};
use super::map_training::{MapOptions, MapTraining, StepMap};
use super::weighting::ActionWeighting;

#[derive(Clone, Debug, PartialEq)]
pub struct TrainOptions {
    pub adapter: AdapterSpec,
    pub lr: f32,
    pub min_lr: f32,
    pub warmup_steps: usize,
    pub epochs: usize,
    /// Stop after this many optimizer steps even if epochs remain.
    pub max_steps: Option<usize>,
    /// Sequences per optimizer step (their gradients summed: gradient accumulation).
    pub batch_size: usize,
    pub weight_decay: f32,
    pub max_grad_norm: f32,
    pub seed: u64,
    /// Train the topology-map encoder + projector too (the examples then carry their maps).
    pub map: Option<MapOptions>,
    /// How the examples' target weights were made (recorded so a resume with other weights
    /// is refused).
    pub action_weighting: ActionWeighting,
}

impl Default for TrainOptions {
    fn default() -> Self {
        Self {
            adapter: AdapterSpec {
                rank: 8,
                alpha: 16.0,
                dropout: 0.0,
                targets: vec![
                    crate::model::llama::training::Projection::Q,
                    crate::model::llama::training::Projection::V,
                ],
                layers: 0..1,
            },
            lr: 2e-4,
            min_lr: 0.0,
            warmup_steps: 10,
            epochs: 1,
            max_steps: None,
            batch_size: 4,
            weight_decay: 0.0,
            max_grad_norm: 1.0,
            seed: 0,
            map: None,
            action_weighting: ActionWeighting::None,
        }
    }
}

/// What one optimizer step did.
#[derive(Clone, Debug, PartialEq)]
pub struct StepLog {
    /// 1-based.
    pub step: usize,
    pub epoch: usize,
    /// The objective: `lm_loss`, or with the map λ_LM·lm_loss + λ_T·map_loss.
    pub loss: f64,
    /// Mean cross-entropy per action token of the step's sequences.
    pub lm_loss: f64,
    /// Mean over the step's sequences of the mean map loss per decision (0 without the map).
    pub map_loss: f64,
    pub lr: f32,
    /// Global gradient norm before clipping.
    pub grad_norm: f64,
    /// Tokens through the trained layers this step.
    pub tokens: usize,
}

/// One training example: the teacher-forced sequence and its frozen hidden states.
pub struct Example {
    pub id: String,
    pub sequence: TeacherSequence,
    /// The map at each decision (empty unless the map encoder trains).
    pub maps: Vec<StepMap>,
    /// Relative loss weight of each target token (empty: all 1; see `train::weighting`).
    pub target_weights: Vec<f32>,
}

impl Example {
    fn target_weight(&self, i: usize) -> f32 {
        self.target_weights.get(i).copied().unwrap_or(1.0)
    }
}

pub struct Trainer<'m> {
    llm: &'m Llama,
    pub opts: TrainOptions,
    pub params: LoraSet,
    grads: LoraSet,
    pub(super) adam_m: LoraSet,
    pub(super) adam_v: LoraSet,
    adamw: AdamW,
    /// Optimizer steps done.
    pub step: usize,
    n_examples: usize,
    /// Hidden states entering the first trained layer, per example index.
    hidden: HashMap<usize, Vec<f32>>,
    hidden_dir: Option<PathBuf>,
    /// The map encoder being trained, when `opts.map` asks for it.
    pub map: Option<MapTraining>,
}

/// The example indices of `epoch` in training order (a seeded Fisher-Yates shuffle).
pub fn epoch_order(seed: u64, epoch: usize, n: usize) -> Vec<usize> {
    let mut rng = SplitMix64::new(seed ^ (0x9e37_79b9_7f4a_7c15u64.wrapping_mul(epoch as u64 + 1)));
    let mut order: Vec<usize> = (0..n).collect();
    for i in (1..n).rev() {
        order.swap(i, rng.below(i + 1));
    }
    order
}

impl<'m> Trainer<'m> {
    /// Fresh adapters (B = 0: step 0 is the base model). `hidden_dir` caches the frozen
    /// layers' output on disk across runs and resumes.
    pub fn new(
        llm: &'m Llama,
        opts: TrainOptions,
        n_examples: usize,
        hidden_dir: Option<PathBuf>,
    ) -> ModelResult<Self> {
        opts.adapter
            .check(&llm.config)
            .map_err(|e| ModelError::Invalid(format!("train: {e}")))?;
        if n_examples == 0 || opts.batch_size == 0 || opts.epochs == 0 {
            return Err(ModelError::Invalid(format!(
                "train: nothing to do ({n_examples} examples, batch size {}, {} epochs)",
                opts.batch_size, opts.epochs
            )));
        }
        let gpu = &llm.gpu;
        let params = init_lora(gpu, &llm.config, &opts.adapter, opts.seed)?;
        let grads = zeros_like(gpu, &params)?;
        let adam_m = zeros_like(gpu, &params)?;
        let adam_v = zeros_like(gpu, &params)?;
        let adamw = AdamW {
            lr: opts.lr,
            weight_decay: opts.weight_decay,
            ..AdamW::default()
        };
        let map = opts
            .map
            .map(|m| MapTraining::new(gpu, llm.config.hidden, m))
            .transpose()?;
        Ok(Self {
            llm,
            opts,
            params,
            grads,
            adam_m,
            adam_v,
            adamw,
            step: 0,
            n_examples,
            hidden: HashMap::new(),
            hidden_dir,
            map,
        })
    }

    pub fn llm(&self) -> &'m Llama {
        self.llm
    }

    /// Optimizer steps of the whole run.
    pub fn total_steps(&self) -> usize {
        let per_epoch = self.n_examples.div_ceil(self.opts.batch_size);
        let all = per_epoch * self.opts.epochs;
        self.opts.max_steps.map_or(all, |m| m.min(all))
    }

    pub fn finished(&self) -> bool {
        self.step >= self.total_steps()
    }

    /// The example indices of optimizer step `step` (0-based): `batch_size` consecutive
    /// entries of the epochs' orders, an epoch's last batch possibly shorter.
    pub fn batch_of(&self, step: usize) -> (usize, Vec<usize>) {
        let per_epoch = self.n_examples.div_ceil(self.opts.batch_size);
        let epoch = step / per_epoch;
        let start = (step % per_epoch) * self.opts.batch_size;
        let order = epoch_order(self.opts.seed, epoch, self.n_examples);
        let end = (start + self.opts.batch_size).min(self.n_examples);
        (epoch, order[start..end].to_vec())
    }

    /// The first layer the backward runs through: the adapters' lowest, or the embeddings
    /// when the map trains (its gradient is the one at the prefix rows of the input).
    fn first_layer(&self) -> usize {
        if self.map.is_some() {
            0
        } else {
            self.opts.adapter.layers.start
        }
    }

    /// Makes sure the frozen layers' output for example `index` is in memory (computed once,
    /// or read from the disk cache).
    fn cache_hidden(&mut self, index: usize, ex: &Example) -> ModelResult<()> {
        if !self.hidden.contains_key(&index) {
            let h = self.llm.config.hidden * ex.sequence.tokens.len();
            // Layer 0's input is the embedding lookup: cheaper to redo than to read back.
            let disk = self.hidden_dir.as_ref().filter(|_| self.first_layer() > 0);
            let file = disk.map(|d| {
                d.join(format!(
                    "{}-L{}-{:016x}.f32",
                    sanitize(&ex.id),
                    self.first_layer(),
                    token_digest(&ex.sequence.tokens)
                ))
            });
            let cached = file
                .as_ref()
                .and_then(|f| std::fs::read(f).ok())
                .filter(|b| b.len() == h * 4)
                .map(|b| bytemuck::pod_collect_to_vec::<u8, f32>(&b));
            let values = match cached {
                Some(v) => v,
                None => {
                    let v =
                        self.llm
                            .frozen_hidden(&ex.sequence.tokens, None, self.first_layer())?;
                    if let Some(f) = &file {
                        write_atomically(f, bytemuck::cast_slice(&v))?;
                    }
                    v
                }
            };
            self.hidden.insert(index, values);
        }
        Ok(())
    }

    /// One optimizer step over the next batch of `examples` (the whole training set, indexed
    /// as `batch_of` returns).
    pub fn train_step(&mut self, examples: &[Example]) -> ModelResult<StepLog> {
        if examples.len() != self.n_examples {
            return Err(ModelError::Invalid(format!(
                "train_step: {} examples for a trainer made for {}",
                examples.len(),
                self.n_examples
            )));
        }
        let (epoch, batch) = self.batch_of(self.step);
        let gpu = &*self.llm.gpu;
        let mut rec = Recorder::new(gpu);
        for t in grad_tensors(&self.grads) {
            fill_zero(&mut rec, t)?;
        }
        if let Some(m) = &self.map {
            m.zero_grads(&mut rec)?;
        }
        rec.submit();
        // Weighted mean over the batch's action tokens.
        let weight_sum: f64 = batch
            .iter()
            .map(|&i| {
                let ex = &examples[i];
                (0..ex.sequence.targets.len())
                    .map(|t| ex.target_weight(t) as f64)
                    .sum::<f64>()
            })
            .sum();
        let (lm_share, map_share) = match &self.map {
            Some(m) => (m.opts.lm_loss_weight, m.opts.map_loss_weight),
            None => (1.0, 0.0),
        };
        let weight = lm_share / weight_sum.max(1e-30) as f32;
        let (mut lm_loss, mut map_loss) = (0.0, 0.0);
        let mut tokens = 0;
        for &i in &batch {
            self.cache_hidden(i, &examples[i])?;
        }
        for &i in &batch {
            let ex = &examples[i];
            let seq = &ex.sequence;
            let mut with_map = None;
            let mut input = std::borrow::Cow::Borrowed(&self.hidden[&i]);
            if let Some(m) = &self.map {
                let share = map_share / batch.len() as f32;
                let pending = m.forward(gpu, &ex.maps, &seq.map_slots, input.to_mut(), share)?;
                map_loss += pending.loss;
                with_map = Some(pending);
            }
            let weights: Vec<f32> = (0..seq.targets.len())
                .map(|t| weight * ex.target_weight(t))
                .collect();
            let out = self.llm.lora_loss_and_grads(
                &input,
                self.first_layer(),
                &self.params,
                &self.grads,
                LossTargets {
                    rows: &seq.loss_rows,
                    tokens: &seq.targets,
                    weights: &weights,
                },
                dropout_seed(self.opts.seed, self.step, i),
            )?;
            if let (Some(m), Some(pending)) = (&self.map, with_map) {
                m.backward(gpu, pending, &out.d_input)?;
            }
            lm_loss += out.loss;
            tokens += seq.tokens.len();
        }
        let loss = lm_loss + map_loss;
        // Reported per term without the objective's weights.
        let lm_loss = lm_loss / lm_share as f64;
        let map_loss = if map_share > 0.0 {
            map_loss / map_share as f64
        } else {
            0.0
        };
        let step = self.step + 1;
        for (term, value) in [("LM", lm_loss), ("map", map_loss)] {
            if !value.is_finite() {
                return Err(ModelError::Invalid(format!(
                    "train: the {term} loss is {value} at step {step} (examples {:?}); lower --lr or check the data",
                    batch.iter().map(|&i| &examples[i].id).collect::<Vec<_>>()
                )));
            }
        }
        let total = self.total_steps();
        // 1-based, so the first step already moves (the schedule is 0 at its step 0).
        let lr = warmup_cosine_lr(
            step,
            self.opts.warmup_steps,
            total + 1,
            self.opts.lr,
            self.opts.min_lr,
        );
        let mut rec = Recorder::new(gpu);
        let mut params = grad_tensors(&self.params);
        let mut grads = grad_tensors(&self.grads);
        let mut ms = grad_tensors(&self.adam_m);
        let mut vs = grad_tensors(&self.adam_v);
        if let Some(m) = &self.map {
            for [p, g, am, av] in m.optimizer_slots() {
                params.push(p);
                grads.push(g);
                ms.push(am);
                vs.push(av);
            }
        }
        let sumsq = sum_of_squares(&mut rec, &grads)?;
        for i in 0..params.len() {
            adamw_step(
                &mut rec,
                params[i],
                grads[i],
                ms[i],
                vs[i],
                &self.adamw,
                lr,
                step as u32,
                Some((&sumsq, self.opts.max_grad_norm)),
            )?;
        }
        rec.submit();
        let grad_norm = (sumsq.read_f32(gpu)?[0] as f64).sqrt();
        if !grad_norm.is_finite() {
            return Err(ModelError::Invalid(format!(
                "train: the gradient norm is {grad_norm} at step {step}; lower --lr or check the data"
            )));
        }
        self.step = step;
        Ok(StepLog {
            step,
            epoch,
            loss,
            lm_loss,
            map_loss,
            lr,
            grad_norm,
            tokens,
        })
    }
}

/// Every A and B of a set, in key order (the order the optimizer and checkpoints use).
pub fn grad_tensors(set: &LoraSet) -> Vec<&Tensor> {
    set.pairs.values().flat_map(|p| [&p.a, &p.b]).collect()
}

fn sanitize(id: &str) -> String {
    id.chars()
        .map(|c| if c.is_ascii_alphanumeric() { c } else { '_' })
        .collect()
}

/// The seed of the adapters' dropout masks for example `example` at optimizer step `step`
/// (0-based): a function of the run's seed and the position, so a resumed run redraws the
/// masks of an uninterrupted one. The constant keeps this stream apart from the seed's other
/// draws (adapter init, data order).
fn dropout_seed(seed: u64, step: usize, example: usize) -> u64 {
    let mut rng = SplitMix64::new(seed ^ 0xd5a6_1266_f0c9_392c);
    let base = rng.next_u64();
    SplitMix64::new(base ^ ((step as u64) << 24) ^ example as u64).next_u64()
}

/// FNV-1a of the token ids: a cached hidden-state file is only reused for the same sequence.
fn token_digest(tokens: &[u32]) -> u64 {
    let mut h = 0xcbf2_9ce4_8422_2325u64;
    for &t in tokens {
        for b in t.to_le_bytes() {
            h ^= b as u64;
            h = h.wrapping_mul(0x0100_0000_01b3);
        }
    }
    h
}

/// Write `bytes` to `path` through a temporary name and a rename: a kill leaves the old file
/// or the new one, never half of one.
pub fn write_atomically(path: &Path, bytes: &[u8]) -> ModelResult<()> {
    let tmp = path.with_extension("partial");
    std::fs::write(&tmp, bytes).map_err(write_err(&tmp))?;
    std::fs::rename(&tmp, path).map_err(write_err(path))
}
