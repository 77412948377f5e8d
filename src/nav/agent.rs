//! The agent interface and the two agents that need no model: the gold teacher and a seeded
//! random agent. The scheduler calls [`Agent::act`] once per step with the requests of all
//! live episodes, so a model-backed agent can run them as one batch.
use super::action::Action;
use super::dataset::{DatasetName, Instance};
use super::error::NavResult;
use super::graph::StreetGraph;
use super::navigator::{Navigator, State};
use super::teacher::gold_action;
use super::topology_map::TopologyMap;
use crate::rng::SplitMix64;

/// What an agent may look at to choose one episode's next action.
pub struct StepRequest<'a> {
    /// The episode's position in the run's instance list; stable for the episode's lifetime.
    pub episode: usize,
    pub instance: &'a Instance,
    pub dataset: DatasetName,
    /// State, previous states, actions so far and the panorama path (`history`).
    pub navigator: &'a Navigator<'a>,
    /// The episode's topology map, when the agent asked for one.
    pub topology: Option<&'a TopologyMap>,
    /// Actions the agent has chosen so far in this episode.
    pub step: usize,
}

impl<'a> StepRequest<'a> {
    pub fn graph(&self) -> &'a StreetGraph {
        self.navigator.graph()
    }
    pub fn state(&self) -> State {
        self.navigator.state()
    }
    /// The instruction.
    pub fn instruction(&self) -> &'a str {
        &self.instance.navigation_text
    }
    /// The panorama id (the `<panoid>.jpg` of a panorama folder).
    pub fn panoid(&self) -> &'a str {
        self.graph().panoid(self.state().pano)
    }
    /// Where each movement action would lead, after the reference's validation.
    pub fn candidates(&self) -> [(Action, State); 4] {
        [
            Action::Forward,
            Action::Left,
            Action::Right,
            Action::TurnAround,
        ]
        .map(|a| {
            let taken = self.navigator.validate(a);
            (a, self.navigator.next_state(taken))
        })
    }
}

/// One decision as the agent made it, kept for the run report: what it was shown, what it
/// chose and what else it weighed.
#[derive(Clone, Debug, PartialEq)]
pub struct DecisionRecord {
    /// The agent's step (0 = its first decision in the episode).
    pub step: usize,
    /// The observation lines the agent was shown for this step (none on a plain street).
    pub observation: Vec<String>,
    /// The action the agent chose, before the environment's validation.
    pub chosen: Action,
    /// The agent's most likely options and their probabilities, most likely first (for an
    /// LLM: next tokens as text, softmax over the whole vocabulary); empty when it chose
    /// without scoring (e.g. a stop at the context limit).
    pub candidates: Vec<(String, f32)>,
}

pub trait Agent {
    fn name(&self) -> &str;
    /// Whether the scheduler should keep a [`TopologyMap`] per episode.
    fn wants_topology_map(&self) -> bool {
        false
    }
    /// Called when an episode enters the batch (e.g. to extract landmarks once).
    fn begin_episode(&mut self, _episode: usize, _instance: &Instance) -> NavResult<()> {
        Ok(())
    }
    /// Pushes exactly one action per request onto `actions` (which arrives empty), in order.
    /// Actions are validated by the environment afterwards, as in the reference.
    fn act(&mut self, batch: &[StepRequest<'_>], actions: &mut Vec<Action>) -> NavResult<()>;
    /// The decisions the agent recorded for `episode` (handed over once, when it ends); none
    /// for an agent that keeps no record.
    fn take_decisions(&mut self, _episode: usize) -> Vec<DecisionRecord> {
        Vec::new()
    }
    /// Called when an episode has finished (to free per-episode state such as a KV cache).
    fn end_episode(&mut self, _episode: usize) {}
    /// A few lines for the end of a run (time per stage, memory), if the agent keeps any.
    fn report(&self) -> Option<String> {
        None
    }
}

/// Follows the gold route ([`gold_action`]).
#[derive(Default)]
pub struct GoldAgent;

impl Agent for GoldAgent {
    fn name(&self) -> &str {
        "gold"
    }
    fn act(&mut self, batch: &[StepRequest<'_>], actions: &mut Vec<Action>) -> NavResult<()> {
        actions.extend(
            batch
                .iter()
                .map(|r| gold_action(r.navigator, &r.instance.route)),
        );
        Ok(())
    }
}

/// Uniform over the five actions. Each choice depends only on (seed, episode, step), so the
/// result does not depend on batch size or on which episodes share a batch.
pub struct RandomAgent {
    pub seed: u64,
}

impl RandomAgent {
    pub fn new(seed: u64) -> Self {
        Self { seed }
    }
}

impl Agent for RandomAgent {
    fn name(&self) -> &str {
        "random"
    }
    fn act(&mut self, batch: &[StepRequest<'_>], actions: &mut Vec<Action>) -> NavResult<()> {
        for r in batch {
            let mix = self.seed
                ^ (r.episode as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
                ^ ((r.step as u64) << 40);
            let mut rng = SplitMix64::new(mix);
            rng.next_u64();
            actions.push(Action::ALL[rng.below(Action::ALL.len())]);
        }
        Ok(())
    }
}
