//! The inference entry points: one batched step of every sequence (`forward`), hidden states
//! for a trainer, candidate scoring, and greedy/sampled generation.

use super::*;
use std::time::Instant;

use super::sampling::{log_softmax, Sampler, Sampling};

use crate::gpu::kernels::qmatmul::{qmatmul, QMatmulOptions};
use crate::gpu::{Recorder, Tensor};
use crate::model::error::{ModelError, ModelResult};

impl Llama {
    /// Hidden states [T, hidden] of one sequence after its first `layers` layers (no adapter),
    /// through the fused inference path: what a trainer feeds the layers it trains.
    pub fn hidden_states(&self, input: SeqInput, layers: usize) -> ModelResult<Vec<f32>> {
        if layers > self.config.n_layers {
            return Err(ModelError::Invalid(format!(
                "hidden_states: {layers} layers of a {}-layer model",
                self.config.n_layers
            )));
        }
        let mut cache = self.new_cache(1, input.tokens.len().max(1))?;
        let mut rec = Recorder::new(&self.gpu);
        let Some(step) = self.record_layers(&mut rec, &mut cache, &[input], None, layers)? else {
            return Ok(Vec::new());
        };
        rec.submit();
        Ok(step.x.read_f32(&self.gpu)?)
    }

    /// One step of every sequence of `cache` (`inputs[b]` are sequence b's new tokens, of any
    /// lengths, empty to skip): all dispatches in one Recorder, one submit, one readback of
    /// the logits. Returns per sequence the logits `rows` asks for.
    pub fn forward(
        &self,
        cache: &mut LlamaCache,
        inputs: &[SeqInput],
        rows: LogitRows,
        adapter: Option<&str>,
    ) -> ModelResult<Vec<Vec<f32>>> {
        let c = &self.config;
        let gpu = &*self.gpu;
        let batch = cache.batch();
        let mut rec = Recorder::new(gpu);
        let Some(RecordedLayers { x, n_rows, starts }) =
            self.record_layers(&mut rec, cache, inputs, adapter, c.n_layers)?
        else {
            return Ok(vec![Vec::new(); batch]);
        };
        let h = c.hidden;
        // Only the rows whose logits are wanted go through the final norm and LM head.
        let picked: Vec<(usize, usize)> = match rows {
            LogitRows::Last => (0..batch)
                .filter(|&b| n_rows[b] > 0)
                .map(|b| (b, starts[b] + n_rows[b] - 1))
                .collect(),
            LogitRows::All => Vec::new(),
        };
        let xl = match rows {
            LogitRows::All => x,
            LogitRows::Last => {
                let xl = Tensor::empty_activation(gpu, &[picked.len(), h])?;
                for (i, &(_, r)) in picked.iter().enumerate() {
                    rec.copy(
                        &x,
                        (r * h * 4) as u64,
                        &xl,
                        (i * h * 4) as u64,
                        (h * 4) as u64,
                    );
                }
                // The recorder copies the texel rows along (the LM head reads x from them).
                xl
            }
        };
        let logits = qmatmul(
            &mut rec,
            &xl,
            &self.lm_head,
            QMatmulOptions {
                norm: Some((&self.final_norm, c.rms_eps)),
                ..Default::default()
            },
        )?;
        rec.submit();
        let all = logits.read_f32(gpu)?;
        let v = c.vocab;
        let mut out = vec![Vec::new(); batch];
        match rows {
            LogitRows::Last => {
                for (i, &(b, _)) in picked.iter().enumerate() {
                    out[b] = all[i * v..(i + 1) * v].to_vec();
                }
            }
            LogitRows::All => {
                for b in 0..batch {
                    out[b] = all[starts[b] * v..(starts[b] + n_rows[b]) * v].to_vec();
                }
            }
        }
        Ok(out)
    }

    /// Total log-probability of each candidate continuation after `prompt` (natural log,
    /// f64 log-softmax of the f32 logits). The prompt runs once; the candidates run together
    /// as one batch on copies of its cache.
    pub fn score_candidates(
        &self,
        prompt: &[u32],
        candidates: &[Vec<u32>],
        adapter: Option<&str>,
    ) -> ModelResult<Vec<f64>> {
        if prompt.is_empty() || candidates.iter().any(|c| c.is_empty()) {
            return Err(ModelError::Invalid(
                "score_candidates: the prompt and every candidate need at least one token".into(),
            ));
        }
        let longest = candidates.iter().map(|c| c.len()).max().unwrap_or(0);
        self.check_context(prompt.len(), longest)?;
        let max_len = prompt.len() + longest;
        let mut one = self.new_cache(1, prompt.len())?;
        let first = self.forward(
            &mut one,
            &[SeqInput::tokens(prompt)],
            LogitRows::Last,
            adapter,
        )?;
        let first = log_softmax(&first[0]);
        let mut many = self.new_cache(candidates.len(), max_len)?;
        let mut rec = Recorder::new(&self.gpu);
        for b in 0..candidates.len() {
            many.copy_sequence(&mut rec, &one, 0, b)?;
        }
        rec.submit();
        let inputs: Vec<SeqInput> = candidates.iter().map(|c| SeqInput::tokens(c)).collect();
        let logits = self.forward(&mut many, &inputs, LogitRows::All, adapter)?;
        let v = self.config.vocab;
        Ok(candidates
            .iter()
            .zip(&logits)
            .map(|(cand, lg)| {
                let mut total = first[cand[0] as usize];
                for j in 1..cand.len() {
                    total += log_softmax(&lg[(j - 1) * v..j * v])[cand[j] as usize];
                }
                total
            })
            .collect())
    }

    /// Generate after `prompt` (one sequence).
    pub fn generate(&self, prompt: &[u32], opts: &GenerateOptions) -> ModelResult<Generation> {
        Ok(self.generate_batch(&[prompt.to_vec()], opts)?.remove(0))
    }

    /// Generate after each prompt, all sequences stepping together (one forward per step).
    /// Timings are of the whole batch.
    pub fn generate_batch(
        &self,
        prompts: &[Vec<u32>],
        opts: &GenerateOptions,
    ) -> ModelResult<Vec<Generation>> {
        let batch = prompts.len();
        let longest = prompts.iter().map(|p| p.len()).max().unwrap_or(0);
        // Before any work: the cache is sized by prompt + max_tokens.
        self.check_context(longest, opts.max_tokens)?;
        let max_len = longest + opts.max_tokens;
        let mut cache = self.new_cache(batch, max_len.max(1))?;
        let stop: Vec<u32> = if opts.stop.is_empty() {
            self.config.eos.clone()
        } else {
            opts.stop.clone()
        };
        let mut samplers: Vec<Sampler> = (0..batch)
            .map(|b| {
                Sampler::new(Sampling {
                    seed: opts.sampling.seed.wrapping_add(b as u64),
                    ..opts.sampling
                })
            })
            .collect();
        let adapter = opts.adapter.as_deref();
        let mut outs: Vec<Vec<u32>> = vec![Vec::new(); batch];
        let mut done = vec![opts.max_tokens == 0; batch];
        let t0 = Instant::now();
        let inputs: Vec<SeqInput> = prompts.iter().map(|p| SeqInput::tokens(p)).collect();
        let mut logits = if opts.max_tokens > 0 {
            self.forward(&mut cache, &inputs, LogitRows::Last, adapter)?
        } else {
            vec![Vec::new(); batch]
        };
        let prefill_secs = t0.elapsed().as_secs_f64();
        let t1 = Instant::now();
        let mut steps = 0;
        loop {
            let mut next = vec![Vec::new(); batch];
            for b in 0..batch {
                if done[b] || logits[b].is_empty() {
                    done[b] = true;
                    continue;
                }
                let tok = samplers[b].sample(&logits[b]);
                outs[b].push(tok);
                if stop.contains(&tok) || outs[b].len() >= opts.max_tokens {
                    done[b] = true;
                } else {
                    next[b] = vec![tok];
                }
            }
            if done.iter().all(|&d| d) {
                break;
            }
            let inputs: Vec<SeqInput> = next.iter().map(|n| SeqInput::tokens(n)).collect();
            logits = self.forward(&mut cache, &inputs, LogitRows::Last, adapter)?;
            steps += 1;
        }
        let decode_secs = t1.elapsed().as_secs_f64();
        Ok(outs
            .into_iter()
            .zip(prompts)
            .map(|(tokens, p)| Generation {
                tokens,
                prompt_tokens: p.len(),
                prefill_secs,
                decode_secs,
                decode_steps: steps,
            })
            .collect())
    }
}
