//! The reference's episode loop rules (VELMA `vln/agent.py` with `--max_steps 55`): the start
//! state, Map2seq's automatic first forward, validation of every agent action, and the cap.
use super::action::Action;
use super::dataset::{DatasetName, Instance};
use super::graph::StreetGraph;
use super::navigator::Navigator;

/// The reference's `--max_steps` default (VELMA `run_*.py`). The agent is asked for an action
/// while the episode holds at most this many actions after the initial state (Map2seq's
/// automatic forward included), so an episode that never stops ends after 56.
pub const MAX_STEPS: usize = 55;

#[derive(Clone)]
pub struct Episode<'g> {
    pub nav: Navigator<'g>,
    /// Actions taken before the agent is first asked (1 for Map2seq's automatic forward).
    automatic: usize,
    stopped: bool,
}

impl<'g> Episode<'g> {
    pub fn start(graph: &'g StreetGraph, instance: &Instance, dataset: DatasetName) -> Self {
        let mut nav = Navigator::new(graph, instance.route[0], instance.start_heading_deg);
        let mut automatic = 0;
        if dataset == DatasetName::Map2seq {
            // Not validated: the reference replays ['init', 'forward'] before its loop.
            nav.step(Action::Forward);
            automatic = 1;
        }
        Self {
            nav,
            automatic,
            stopped: false,
        }
    }

    /// Whether the agent is asked for another action.
    pub fn wants_action(&self) -> bool {
        !self.stopped && self.nav.actions().len() <= MAX_STEPS
    }

    /// Validates `action`, applies it and returns the action taken.
    pub fn apply(&mut self, action: Action) -> Action {
        debug_assert!(self.wants_action());
        let taken = self.nav.validate(action);
        self.nav.step(taken);
        if taken == Action::Stop {
            self.stopped = true;
        }
        taken
    }

    /// True when the episode ended with stop (not by the cap or by running out of actions).
    pub fn stopped(&self) -> bool {
        self.stopped
    }

    /// The validated actions the agent chose (without the automatic forward).
    pub fn agent_actions(&self) -> &[Action] {
        &self.nav.actions()[self.automatic..]
    }

    /// How many actions the agent has chosen so far.
    pub fn agent_steps(&self) -> usize {
        self.nav.actions().len() - self.automatic
    }
}

/// Replays the actions an agent was asked for from the episode start (for Map2seq without
/// the automatic forward), with the same validation and cap; extra actions after a stop or
/// past the cap are ignored, and an episode whose actions run out ends where it stands.
pub fn replay<'g>(
    graph: &'g StreetGraph,
    instance: &Instance,
    dataset: DatasetName,
    actions: &[Action],
) -> Episode<'g> {
    let mut ep = Episode::start(graph, instance, dataset);
    for &a in actions {
        if !ep.wants_action() {
            break;
        }
        ep.apply(a);
    }
    ep
}
