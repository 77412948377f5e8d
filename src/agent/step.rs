//! One decision step for a batch of live episodes: the prompt text each episode appends, the
//! batched forward(s) over the episodes' KV caches, and the action each rule reads from the
//! logits (see [`super::choice`]), recorded per episode for the run report (the observation
//! line shown and the five most likely next tokens of the decision's first forward).
//!
//! The prompt records the action the navigator took (after its validation), as the
//! reference's prompt does: the cache of each episode ends at the step number ("N."), and the
//! next step starts with the taken action's word. Under the constrained rule a tokenizer that
//! branches inside the words may already have fed part of the chosen word; then the cache
//! keeps that word and the rest of it is fed instead.
use std::time::Instant;

use crate::model::error::ModelResult;
use crate::model::llama::{LogitRows, Prefix, SeqInput};
use crate::nav::{Action, DecisionRecord, StepRequest};

use super::choice::{argmax, velma_word, ActionChoices, DecisionRule, Progress};
use super::{prompt, NavAgent, Observation};

/// How many of the most likely next tokens a decision record keeps.
pub(super) const RECORDED_CANDIDATES: usize = 5;

/// What one episode's cache holds of its last chosen action word.
#[derive(Clone, Debug, Default)]
pub(super) struct WordState {
    /// The chosen word's tokens already fed (constrained rule, shared prefixes only).
    pub fed: Vec<u32>,
    /// The rest of the chosen word, fed when the taken action's word does not start with `fed`.
    pub rest: Vec<u32>,
}

impl NavAgent<'_> {
    /// The tokens that put the taken action (the navigator's last) into the prompt after what
    /// the cache already holds of the chosen word.
    fn taken_word_tokens(&self, req: &StepRequest<'_>) -> Vec<u32> {
        let word = &self.slots[&req.episode].word;
        match req.navigator.actions().last() {
            Some(&taken) => {
                let tokens = self.choices.tokens_of(taken);
                if tokens.starts_with(&word.fed) {
                    tokens[word.fed.len()..].to_vec()
                } else {
                    word.rest.clone()
                }
            }
            None => word.rest.clone(),
        }
    }

    pub(super) fn decide(&mut self, batch: &[StepRequest<'_>]) -> ModelResult<Vec<Action>> {
        let t0 = Instant::now();
        let marks: Vec<&[String]> = batch
            .iter()
            .map(|r| {
                self.landmarks
                    .get(&r.instance.id)
                    .map_or(&[][..], |v| v.as_slice())
            })
            .collect();
        let obs = match self.observer.as_mut() {
            Some(o) => o.observe(batch, &marks)?,
            None => vec![Observation::default(); batch.len()],
        };
        self.times.observe += t0.elapsed();
        let map = self.map_embeddings(batch, &obs)?;

        let t1 = Instant::now();
        let n_slots = self.config.batch_capacity;
        // Per slot: tokens to feed now and where the map placeholders sit; per request: the
        // constrained rule's path through the word tree.
        let mut feed: Vec<Vec<u32>> = vec![Vec::new(); n_slots];
        let mut prefix_at: Vec<Option<usize>> = vec![None; n_slots];
        let mut slot_request: Vec<Option<usize>> = vec![None; n_slots];
        let mut chosen: Vec<Vec<u32>> = vec![Vec::new(); batch.len()];
        let mut result: Vec<Option<Action>> = vec![None; batch.len()];
        // For the decision records: the observation line each episode is shown and the most
        // likely tokens of its first decision forward.
        let mut observed: Vec<Vec<String>> = vec![Vec::new(); batch.len()];
        let mut scored: Vec<Vec<(String, f32)>> = vec![Vec::new(); batch.len()];
        let k = self.map.map_or(0, |m| m.config.prefix_tokens);
        for (i, r) in batch.iter().enumerate() {
            let slot_index = self.slots[&r.episode].index;
            slot_request[slot_index] = Some(i);
            let mut tokens = Vec::new();
            if r.step == 0 {
                let start = prompt::header_observation(r.navigator, r.dataset);
                let header = prompt::episode_header(r.instruction(), r.dataset, start.as_deref());
                let tok = self.llm.tokenizer.as_ref().expect("checked in new");
                let full = tok.encode(&header)?;
                tokens = self.reuse_shared_header(slot_index, full.clone())?;
                self.record(r.episode, &full[..full.len() - tokens.len()]);
            } else {
                tokens.extend(self.taken_word_tokens(r));
                tokens.extend(self.encode("\n")?);
            }
            let line = prompt::current_observation(r, &obs[i].lines);
            observed[i].extend(line.clone());
            let (before, after) = prompt::step_text(
                prompt::step_number(r.step, r.dataset),
                line.as_deref(),
                map.is_some(),
            );
            tokens.extend(self.encode(&before)?);
            let map_at = map.is_some().then_some(tokens.len());
            if map_at.is_some() {
                tokens.extend(std::iter::repeat_n(self.placeholder, k));
            }
            tokens.extend(self.encode(&after)?);
            let used = self.cache.lens()[slot_index];
            if used + tokens.len() + self.choices.longest() + 1 > self.config.max_context {
                // Out of context: stop here rather than silently truncate the history.
                self.times.context_stops += 1;
                result[i] = Some(Action::Stop);
                continue;
            }
            prefix_at[slot_index] = map_at;
            feed[slot_index] = tokens;
        }
        // Constrained: feed shared candidate prefixes, usually one forward. VELMA: one forward.
        let mut first = true;
        loop {
            let mut pending = false;
            let mut options: Vec<Option<Vec<u32>>> = vec![None; batch.len()];
            for (i, r) in batch.iter().enumerate() {
                if result[i].is_some() {
                    continue;
                }
                if self.decision == DecisionRule::Velma {
                    pending |= first;
                    continue;
                }
                let s = self.slots[&r.episode].index;
                match self.choices.progress(&chosen[i]) {
                    Progress::Decided { action, rest } => {
                        result[i] = Some(action);
                        self.slots.get_mut(&r.episode).unwrap().word = WordState {
                            fed: chosen[i].clone(),
                            rest,
                        };
                    }
                    Progress::Branch {
                        feed: shared,
                        options: opts,
                    } => {
                        feed[s].extend_from_slice(&shared);
                        chosen[i].extend_from_slice(&shared);
                        options[i] = Some(opts);
                        pending = true;
                    }
                }
            }
            if !pending {
                break;
            }
            first = false;
            for (s, tokens) in feed.iter().enumerate() {
                if let Some(i) = slot_request[s] {
                    self.record(batch[i].episode, tokens);
                }
            }
            let inputs: Vec<SeqInput> = (0..n_slots)
                .map(|s| {
                    let prefix = prefix_at[s].zip(map.as_ref()).map(|(at, m)| Prefix {
                        at,
                        embeddings: m[slot_request[s].expect("a map slot has a request")]
                            .as_slice(),
                    });
                    SeqInput {
                        tokens: &feed[s],
                        prefix,
                    }
                })
                .collect();
            let logits = self.llm.forward(
                &mut self.cache,
                &inputs,
                LogitRows::Last,
                self.config.adapter.as_deref(),
            )?;
            self.times.llm_forwards += 1;
            for (i, r) in batch.iter().enumerate() {
                let asked = options[i].is_some()
                    || (self.decision == DecisionRule::Velma && result[i].is_none());
                if asked && scored[i].is_empty() {
                    let s = self.slots[&r.episode].index;
                    scored[i] = self.most_likely_tokens(&logits[s], RECORDED_CANDIDATES);
                }
            }
            for f in feed.iter_mut() {
                f.clear();
            }
            prefix_at.iter_mut().for_each(|p| *p = None);
            if self.decision == DecisionRule::Velma {
                for (i, r) in batch.iter().enumerate() {
                    if result[i].is_none() {
                        let s = self.slots[&r.episode].index;
                        result[i] = Some(self.velma_pick(&logits[s])?);
                        // The generated token is never fed: the next step feeds the taken word.
                        self.slots.get_mut(&r.episode).unwrap().word = WordState::default();
                    }
                }
                continue;
            }
            for (i, r) in batch.iter().enumerate() {
                if let Some(opts) = &options[i] {
                    let s = self.slots[&r.episode].index;
                    let pick = ActionChoices::pick(opts, &logits[s]);
                    chosen[i].push(pick);
                    // The picked token is fed with the next forward (or owed to the next step).
                    feed[s].push(pick);
                }
            }
            // A decided word: what is fed of it stays in the cache, the rest is owed.
            for (i, r) in batch.iter().enumerate() {
                if result[i].is_none() {
                    if let Progress::Decided { action, rest } = self.choices.progress(&chosen[i]) {
                        let s = self.slots[&r.episode].index;
                        let mut unfed = std::mem::take(&mut feed[s]);
                        let fed = chosen[i][..chosen[i].len() - unfed.len()].to_vec();
                        unfed.extend(rest);
                        result[i] = Some(action);
                        self.slots.get_mut(&r.episode).unwrap().word =
                            WordState { fed, rest: unfed };
                    }
                }
            }
        }
        self.times.llm += t1.elapsed();
        self.times.decisions += batch.len();
        if batch.iter().all(|r| r.step > 0) {
            self.times.llm_later_steps += t1.elapsed();
            self.times.later_decisions += batch.len();
        }
        let actions: Vec<Action> = result
            .into_iter()
            .map(|a| a.expect("every request decided"))
            .collect();
        for (((r, &chosen), observation), candidates) in
            batch.iter().zip(&actions).zip(observed).zip(scored)
        {
            self.decisions
                .entry(r.episode)
                .or_default()
                .push(DecisionRecord {
                    step: r.step,
                    observation,
                    chosen,
                    candidates,
                });
        }
        Ok(actions)
    }

    /// The `k` most likely next tokens as text with their probabilities (softmax over the
    /// whole vocabulary, in f64), most likely first; ties to the lower token id.
    fn most_likely_tokens(&self, logits: &[f32], k: usize) -> Vec<(String, f32)> {
        let Some(max) = logits
            .iter()
            .copied()
            .filter(|x| x.is_finite())
            .reduce(f32::max)
        else {
            return Vec::new();
        };
        // Non-finite logits (a broken model) are left out rather than turning every
        // probability into NaN, which JSON cannot hold.
        let total: f64 = logits
            .iter()
            .filter(|x| x.is_finite())
            .map(|&x| (x as f64 - max as f64).exp())
            .sum();
        let mut best: Vec<(u32, f32)> = Vec::with_capacity(k + 1);
        for (id, &x) in logits.iter().enumerate() {
            if !x.is_finite() {
                continue;
            }
            if best.len() < k || x > best[best.len() - 1].1 {
                let at = best.partition_point(|&(_, b)| b >= x);
                best.insert(at, (id as u32, x));
                best.truncate(k);
            }
        }
        let tok = self.llm.tokenizer.as_ref().expect("checked in new");
        best.into_iter()
            .map(|(id, x)| {
                let text = tok
                    .decode(&[id])
                    .unwrap_or_else(|_| format!("<token {id}>"));
                (text, ((x as f64 - max as f64).exp() / total) as f32)
            })
            .collect()
    }

    /// VELMA's rule on one episode's next-token logits: the argmax over the whole vocabulary,
    /// decoded and read as a word (a token the tokenizer cannot decode reads as empty, which
    /// the reference treats as forward).
    fn velma_pick(&mut self, logits: &[f32]) -> ModelResult<Action> {
        let tok = self.llm.tokenizer.as_ref().expect("checked in new");
        let Some(id) = argmax(logits) else {
            return Err(crate::model::error::ModelError::Invalid(
                "the LLM returned no logits for a decision".into(),
            ));
        };
        let text = tok.decode(&[id]).unwrap_or_default();
        Ok(velma_word(&text).unwrap_or_else(|| {
            self.times.non_action_words += 1;
            Action::Forward
        }))
    }
}
