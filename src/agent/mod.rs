//! NavAgent: the paper's agent on the engine. It sits above `nav` (which it serves through the
//! [`nav::Agent`] trait) and `model` (the LLM, the topology-map encoder and, through
//! [`Observer`], the visual recognizer), so neither lower layer knows about the other.
//!
//! Per step, for every live episode at once: observations (intersection from the graph;
//! landmarks from the recognizer when panoramas are given) → the topology map through its
//! encoder into prefix embeddings (when map weights are given) → the new prompt text appended
//! to the episode's KV cache → one batched LLM forward → the action read from the logits by
//! the decision rule (see [`choice`]; the step itself is in [`step`]).
pub mod choice;
pub mod landmarks;
pub mod prompt;
mod step;
pub mod teacher_forcing;
pub mod vision;

use std::collections::HashMap;
use std::time::{Duration, Instant};

use crate::gpu::Recorder;
use crate::model::error::{ModelError, ModelResult};
use crate::model::llama::{Llama, LlamaCache, LogitRows, SeqInput};
use crate::model::topo_encoder::{MapInput, TopoEncoder};
use crate::nav::topology_map::Adjacency;
use crate::nav::{Action, Agent, DecisionRecord, Instance, NavError, NavResult, StepRequest};
use choice::{ActionChoices, DecisionRule};
use step::WordState;

/// What a vision module reports for one episode's current state.
#[derive(Clone, Debug, Default)]
pub struct Observation {
    /// Verbalized landmark detections, e.g. "There is a bus on your left."
    pub lines: Vec<String>,
    /// Image region features of the front view, [regions, image_dim], for the map encoder.
    pub regions: Option<Vec<f32>>,
}

/// The recognizer's seat: panoramas in, verbalized landmarks out (one per request, in order).
pub trait Observer {
    fn observe(
        &mut self,
        batch: &[StepRequest<'_>],
        landmarks: &[&[String]],
    ) -> ModelResult<Vec<Observation>>;
    /// A line for the end of a run (e.g. steps observed without vision).
    fn report(&self) -> Option<String> {
        None
    }
}

#[derive(Clone, Debug)]
pub struct NavAgentConfig {
    /// Episodes live at once; must be at least the scheduler's batch size.
    pub batch_capacity: usize,
    /// KV-cache rows per episode. An episode whose prompt would pass it stops there.
    pub max_context: usize,
    /// LoRA adapter (by name) for the decisions; None = the base model.
    pub adapter: Option<String>,
}

impl Default for NavAgentConfig {
    fn default() -> Self {
        Self {
            batch_capacity: 8,
            max_context: 1024,
            adapter: None,
        }
    }
}

/// Wall time per stage, summed over the run.
#[derive(Clone, Debug, Default)]
pub struct StageTimes {
    pub observe: Duration,
    pub map_encoder: Duration,
    pub llm: Duration,
    pub llm_forwards: usize,
    pub decisions: usize,
    /// LLM time and decisions of the steps in which no episode started: each episode appends
    /// a few tokens (decode-like work, where batching pays), unlike a first step, which
    /// prefills the episode's whole prompt.
    pub llm_later_steps: Duration,
    pub later_decisions: usize,
    /// Episodes stopped because their prompt reached `max_context`.
    pub context_stops: usize,
    /// Episodes whose prompt started from the shared header's cached KV rows.
    pub shared_header_reuses: usize,
    /// VELMA-rule decisions whose generated word was no action (taken as forward).
    pub non_action_words: usize,
}

struct Slot {
    index: usize,
    /// What the cache holds of the last chosen action word.
    word: WordState,
}

pub struct NavAgent<'m> {
    llm: &'m Llama,
    cache: LlamaCache,
    config: NavAgentConfig,
    decision: DecisionRule,
    choices: ActionChoices,
    map: Option<&'m TopoEncoder>,
    observer: Option<Box<dyn Observer + 'm>>,
    /// Landmark phrases per instance id (VELMA's landmark file or the extractor).
    landmarks: HashMap<String, Vec<String>>,
    slots: HashMap<usize, Slot>,
    free: Vec<usize>,
    placeholder: u32,
    /// The placeholder token's embedding row, which the map's output is added to.
    placeholder_embedding: Vec<f32>,
    /// prompt::SHARED_HEADER's tokens and their KV rows (one sequence), made on first use.
    shared_header: Option<(Vec<u32>, LlamaCache)>,
    /// Every token each episode's cache received, in order (only when recording is on).
    transcripts: Option<HashMap<usize, Vec<u32>>>,
    /// Each live episode's decisions so far, handed to the scheduler when it ends.
    decisions: HashMap<usize, Vec<DecisionRecord>>,
    pub times: StageTimes,
}

fn agent_err(e: ModelError) -> NavError {
    NavError::Agent(Box::new(e))
}

impl<'m> NavAgent<'m> {
    pub fn new(llm: &'m Llama, config: NavAgentConfig) -> ModelResult<Self> {
        let tok = llm
            .tokenizer
            .as_ref()
            .ok_or_else(|| ModelError::Invalid("NavAgent needs a model with a tokenizer".into()))?;
        let choices =
            ActionChoices::new(prompt::action_tokens(tok)?).map_err(ModelError::Invalid)?;
        let placeholder = prompt::map_placeholder(tok)?;
        // Every episode's cache starts with the shared header's rows and then needs room for
        // at least one decision; below that the first step cannot even be laid out.
        let header = tok.encode(prompt::SHARED_HEADER)?.len();
        let least = header + choices.longest() + 1;
        if config.max_context < least {
            return Err(ModelError::Invalid(format!(
                "--max-context {} is too small: the prompt's fixed header alone is {header} \
                 tokens and a decision needs {} more; use at least {least} (an instruction and \
                 its steps need several hundred more; the default is 1024)",
                config.max_context,
                least - header
            )));
        }
        let cache = llm.new_cache(config.batch_capacity, config.max_context)?;
        Ok(Self {
            llm,
            cache,
            free: (0..config.batch_capacity).rev().collect(),
            config,
            decision: DecisionRule::default(),
            choices,
            map: None,
            observer: None,
            landmarks: HashMap::new(),
            slots: HashMap::new(),
            placeholder,
            placeholder_embedding: Vec::new(),
            shared_header: None,
            transcripts: None,
            decisions: HashMap::new(),
            times: StageTimes::default(),
        })
    }

    /// How actions are read from the logits (default: VELMA's rule).
    pub fn with_decision(mut self, rule: DecisionRule) -> Self {
        self.decision = rule;
        self
    }

    pub fn decision(&self) -> DecisionRule {
        self.decision
    }

    /// Keep every token fed to each episode's cache (shared header rows included), for
    /// checking the prompt against teacher forcing; see [`NavAgent::transcript`].
    pub fn recording_prompts(mut self) -> Self {
        self.transcripts = Some(HashMap::new());
        self
    }

    /// The tokens episode `episode`'s cache received, when recording (kept after it ends).
    pub fn transcript(&self, episode: usize) -> Option<&[u32]> {
        self.transcripts.as_ref()?.get(&episode).map(Vec::as_slice)
    }

    fn non_action_report(&self) -> String {
        if self.decision != DecisionRule::Velma {
            return String::new();
        }
        format!(
            "\ndecision rule velma: {} of {} decisions read a generated word that is no action as forward",
            self.times.non_action_words, self.times.decisions
        )
    }

    fn record(&mut self, episode: usize, tokens: &[u32]) {
        if let Some(t) = self.transcripts.as_mut() {
            t.entry(episode).or_default().extend_from_slice(tokens);
        }
    }

    /// Feed the topology map through `encoder` into prefix embeddings each step.
    pub fn with_map(mut self, encoder: &'m TopoEncoder) -> ModelResult<Self> {
        if encoder.config.llm_hidden != self.llm.config.hidden {
            return Err(ModelError::Invalid(format!(
                "map encoder projects to {} but the LLM's hidden size is {}",
                encoder.config.llm_hidden, self.llm.config.hidden
            )));
        }
        // The map's rows are the placeholder's embedding plus the encoder's output, so an
        // untrained encoder (zero projector) leaves the prompt as plain text, not zero rows, which
        // a pre-norm LLM treats as anything but neutral (RMSNorm's gradient at 0 is 1/√eps).
        self.placeholder_embedding = self.llm.embed_sequence(&[self.placeholder], None)?;
        self.map = Some(encoder);
        Ok(self)
    }

    pub fn with_observer(mut self, observer: Box<dyn Observer + 'm>) -> Self {
        self.observer = Some(observer);
        self
    }

    pub fn with_landmarks(mut self, landmarks: HashMap<String, Vec<String>>) -> Self {
        self.landmarks = landmarks;
        self
    }

    /// Device bytes of one live episode's KV cache.
    pub fn kv_bytes_per_episode(&self) -> u64 {
        let c = &self.llm.config;
        2 * (c.n_layers * self.config.max_context * c.n_kv_heads * c.head_dim * 4) as u64
    }

    fn encode(&self, text: &str) -> ModelResult<Vec<u32>> {
        let tok = self.llm.tokenizer.as_ref().expect("checked in new");
        tok.encode_piece(text)
    }

    /// Tokens of an episode's header (`full`) still to feed after copying the shared header's
    /// KV rows into `slot`: every episode's prompt starts with prompt::SHARED_HEADER, whose rows
    /// are computed once per agent. When the tokenizer merges across the boundary, nothing is
    /// copied and the whole header is fed.
    fn reuse_shared_header(&mut self, slot: usize, full: Vec<u32>) -> ModelResult<Vec<u32>> {
        if self.shared_header.is_none() {
            let tok = self.llm.tokenizer.as_ref().expect("checked in new");
            let ids = tok.encode(prompt::SHARED_HEADER)?;
            let mut one = self.llm.new_cache(1, ids.len())?;
            self.llm.forward(
                &mut one,
                &[SeqInput::tokens(&ids)],
                LogitRows::Last,
                self.config.adapter.as_deref(),
            )?;
            self.shared_header = Some((ids, one));
        }
        let (ids, rows) = self.shared_header.as_ref().expect("made above");
        if !full.starts_with(ids) || full.len() == ids.len() {
            return Ok(full);
        }
        let mut rec = Recorder::new(&self.llm.gpu);
        self.cache.copy_sequence(&mut rec, rows, 0, slot)?;
        rec.submit();
        self.times.shared_header_reuses += 1;
        Ok(full[ids.len()..].to_vec())
    }

    /// Prefix embeddings for every request, [k * hidden] each (None without a map encoder).
    fn map_embeddings(
        &mut self,
        batch: &[StepRequest<'_>],
        obs: &[Observation],
    ) -> ModelResult<Option<Vec<Vec<f32>>>> {
        let Some(enc) = self.map else { return Ok(None) };
        let t0 = Instant::now();
        let mut owned = Vec::with_capacity(batch.len());
        for r in batch {
            let map = r
                .topology
                .ok_or_else(|| ModelError::Invalid("the scheduler sent no topology map".into()))?;
            let csr = map.adjacency_csr(Adjacency::Built);
            owned.push((map.features(r.graph()), csr));
        }
        let inputs: Vec<MapInput> = owned
            .iter()
            .zip(obs)
            .map(|((features, csr), o)| MapInput {
                features,
                row_ptr: &csr.row_ptr,
                col: &csr.col,
                regions: o.regions.as_deref(),
            })
            .collect();
        let gpu = &*self.llm.gpu;
        let mut rec = Recorder::new(gpu);
        let out = enc.forward(&mut rec, &inputs)?;
        rec.submit();
        let values = out.read_f32(gpu)?;
        let per = enc.config.prefix_tokens * enc.config.llm_hidden;
        self.times.map_encoder += t0.elapsed();
        let h = enc.config.llm_hidden;
        Ok(Some(
            values
                .chunks(per)
                .map(|c| {
                    c.iter()
                        .enumerate()
                        .map(|(i, v)| v + self.placeholder_embedding[i % h])
                        .collect()
                })
                .collect(),
        ))
    }
}

impl Agent for NavAgent<'_> {
    fn name(&self) -> &str {
        "navagent"
    }

    fn wants_topology_map(&self) -> bool {
        self.map.is_some()
    }

    fn begin_episode(&mut self, episode: usize, _instance: &Instance) -> NavResult<()> {
        let index = self.free.pop().ok_or_else(|| {
            agent_err(ModelError::Invalid(format!(
                "more live episodes than the agent's batch capacity {}",
                self.config.batch_capacity
            )))
        })?;
        self.cache.reset(index);
        self.slots.insert(
            episode,
            Slot {
                index,
                word: WordState::default(),
            },
        );
        Ok(())
    }

    fn act(&mut self, batch: &[StepRequest<'_>], actions: &mut Vec<Action>) -> NavResult<()> {
        let chosen = self.decide(batch).map_err(agent_err)?;
        actions.extend(chosen);
        Ok(())
    }

    fn take_decisions(&mut self, episode: usize) -> Vec<DecisionRecord> {
        self.decisions.remove(&episode).unwrap_or_default()
    }

    fn end_episode(&mut self, episode: usize) {
        self.decisions.remove(&episode);
        if let Some(slot) = self.slots.remove(&episode) {
            self.free.push(slot.index);
        }
    }

    fn report(&self) -> Option<String> {
        let t = &self.times;
        let per = |d: Duration| d.as_secs_f64() * 1e3 / t.decisions.max(1) as f64;
        let later = t.llm_later_steps.as_secs_f64() * 1e3 / t.later_decisions.max(1) as f64;
        Some(format!(
            "time per decision: recognizer {:.2} ms, map encoder {:.2} ms, LLM {:.2} ms ({} forwards for {} decisions; \
             {later:.2} ms in the {} decisions of steps where no episode started)\n\
             device memory per live episode: KV cache {:.1} MiB ({} rows), reserved for {} episodes at once; episodes stopped at the context limit: {}",
            per(t.observe),
            per(t.map_encoder),
            per(t.llm),
            t.llm_forwards,
            t.decisions,
            t.later_decisions,
            self.kv_bytes_per_episode() as f64 / (1 << 20) as f64,
            self.config.max_context,
            self.config.batch_capacity,
            t.context_stops
        ) + &self.non_action_report()
            + &self.observer.as_ref().and_then(|o| o.report()).map(|r| format!("\n{r}")).unwrap_or_default())
    }
}
