//! Teacher forcing: one token sequence per episode laid out exactly as NavAgent's prompt is at
//! inference (the header with, for Map2seq, the start state's observation and the automatic
//! "1. forward"; then per step the observation line and the step number, the action word and a
//! newline), with the gold actions in place of the model's. Loss sits on the action words'
//! tokens only.
//!
//! Text-only, like the default run: the observations are the intersection lines, on arrival
//! at a panorama only (see [`prompt::intersection_line`]). Every piece is tokenized on its
//! own, as [`super::NavAgent`] feeds it, so the training sequence and the inference cache hold
//! the same token ids.
use crate::model::error::ModelResult;
use crate::model::tokenizer::TextTokenizer;
use crate::nav::{gold_action, Action, DatasetName, Episode, Instance, StreetGraph};

use super::prompt;

/// One episode's training sequence.
#[derive(Clone, Debug, PartialEq)]
pub struct TeacherSequence {
    pub tokens: Vec<u32>,
    /// Row `loss_rows[i]` predicts `targets[i]` (the next token, part of an action word).
    pub loss_rows: Vec<u32>,
    pub targets: Vec<u32>,
    /// The gold actions the agent is taught, in order.
    pub actions: Vec<Action>,
    /// Where each step's map placeholder rows start (empty without a map).
    pub map_slots: Vec<usize>,
}

/// Builds [`TeacherSequence`]s with the agent's tokenization.
pub struct TeacherForcing<'t> {
    tokenizer: &'t TextTokenizer,
    /// " forward", " left", … as the agent's candidates tokenize.
    action_tokens: Vec<(Action, Vec<u32>)>,
    placeholder: u32,
}

impl<'t> TeacherForcing<'t> {
    pub fn new(tokenizer: &'t TextTokenizer) -> ModelResult<Self> {
        Ok(Self {
            tokenizer,
            action_tokens: prompt::action_tokens(tokenizer)?,
            placeholder: prompt::map_placeholder(tokenizer)?,
        })
    }

    fn piece(&self, text: &str) -> ModelResult<Vec<u32>> {
        self.tokenizer.encode_piece(text)
    }

    /// The gold episode of `instance` as the agent would have seen and answered it;
    /// `map_tokens` placeholder rows per step (0 = no map line).
    pub fn sequence(
        &self,
        graph: &StreetGraph,
        instance: &Instance,
        dataset: DatasetName,
        map_tokens: usize,
    ) -> ModelResult<TeacherSequence> {
        self.lay_out(graph, instance, dataset, map_tokens, |ep| {
            Some(gold_action(&ep.nav, &instance.route))
        })
    }

    /// The episode that answers `actions` in turn (validated as the agent's are), laid out
    /// the same way: what the agent's prompt holds after taking them, plus the last word. The
    /// episode ends at a stop, at the step cap, or when `actions` run out.
    pub fn replayed(
        &self,
        graph: &StreetGraph,
        instance: &Instance,
        dataset: DatasetName,
        actions: &[Action],
        map_tokens: usize,
    ) -> ModelResult<TeacherSequence> {
        let mut next = actions.iter().copied();
        self.lay_out(graph, instance, dataset, map_tokens, |_| next.next())
    }

    fn lay_out(
        &self,
        graph: &StreetGraph,
        instance: &Instance,
        dataset: DatasetName,
        map_tokens: usize,
        mut next_action: impl FnMut(&Episode) -> Option<Action>,
    ) -> ModelResult<TeacherSequence> {
        let mut ep = Episode::start(graph, instance, dataset);
        let start = prompt::header_observation(&ep.nav, dataset);
        let header = prompt::episode_header(&instance.navigation_text, dataset, start.as_deref());
        let mut seq = TeacherSequence {
            tokens: self.tokenizer.encode(&header)?,
            loss_rows: Vec::new(),
            targets: Vec::new(),
            actions: Vec::new(),
            map_slots: Vec::new(),
        };
        let newline = self.piece("\n")?;
        while ep.wants_action() {
            let Some(wanted) = next_action(&ep) else {
                break;
            };
            let step = ep.agent_steps();
            if step > 0 {
                seq.tokens.extend_from_slice(&newline);
            }
            let line = prompt::observation_line(&ep.nav, ep.nav.states().len() - 1, &[]);
            let (before, after) = prompt::step_text(
                prompt::step_number(step, dataset),
                line.as_deref(),
                map_tokens > 0,
            );
            seq.tokens.extend(self.piece(&before)?);
            if map_tokens > 0 {
                seq.map_slots.push(seq.tokens.len());
                seq.tokens
                    .extend(std::iter::repeat_n(self.placeholder, map_tokens));
            }
            seq.tokens.extend(self.piece(&after)?);
            // The prompt shows the action taken, after the navigator's validation.
            let action = ep.apply(wanted);
            let (_, word) = self
                .action_tokens
                .iter()
                .find(|(a, _)| *a == action)
                .expect("every action has tokens");
            for &tok in word {
                seq.loss_rows.push(seq.tokens.len() as u32 - 1);
                seq.targets.push(tok);
                seq.tokens.push(tok);
            }
            seq.actions.push(action);
        }
        Ok(seq)
    }
}
