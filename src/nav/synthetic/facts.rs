//! What a route looks like to the agent: the teacher's gold actions replayed through the
//! episode rules, the intersections it arrives at (the panoramas whose arrival the agent's
//! observation line announces: more than two out-edges) and its turns. Computed the same way for
//! real and synthetic routes, so their statistics compare like with like.
use crate::nav::{gold_action, Action, DatasetName, Episode, Instance, PanoIdx, StreetGraph};

/// A panorama the agent is told is an intersection on arrival (the observation line's rule).
pub fn is_intersection(graph: &StreetGraph, v: PanoIdx) -> bool {
    graph.out_degree(v) > 2
}

/// One turn of the gold episode: the rotations taken in place at one panorama.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Turn {
    /// Index in the route of the panorama where it turns.
    pub route_index: usize,
    /// `Action::Left` or `Action::Right`.
    pub direction: Action,
    /// How many rotations the teacher takes there (1 unless the heading needs several).
    pub rotations: usize,
}

/// One stretch between the start, the turns and the stop: the instruction describes each.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Leg {
    /// Intersections arrived at in this leg, the one it turns at included (a turn is always at
    /// an intersection: the navigator makes left/right forward elsewhere).
    pub intersections: usize,
    /// `Some(turn)` for a leg that ends with a turn, `None` for the last leg (ends with stop).
    pub turn: Option<Turn>,
    /// Panoramas moved after the leg's last intersection (or after its start when it has
    /// none) up to its end.
    pub steps_after_last_intersection: usize,
}

/// The gold episode of one route as the agent lives it.
#[derive(Clone, Debug)]
pub struct RouteFacts {
    /// Panoramas in the route.
    pub panoramas: usize,
    /// The teacher's actions after the start (Map2seq's automatic forward included), validated.
    pub gold_actions: Vec<Action>,
    /// Whether replaying the gold actions walks exactly the route and ends with stop.
    pub reproduced: bool,
    /// Route indexes of the intersection arrivals (the start is not arrived at).
    pub intersection_indexes: Vec<usize>,
    pub turns: Vec<Turn>,
}

impl RouteFacts {
    /// Replays the teacher on `instance` with the episode rules of `dataset`.
    pub fn of(graph: &StreetGraph, instance: &Instance, dataset: DatasetName) -> Self {
        let mut ep = Episode::start(graph, instance, dataset);
        while ep.wants_action() {
            let wanted = gold_action(&ep.nav, &instance.route);
            if ep.apply(wanted) == Action::Stop {
                break;
            }
        }
        let nav = &ep.nav;
        let reproduced = ep.stopped() && nav.path() == instance.route.as_slice();
        let states = nav.states();
        let mut intersection_indexes = Vec::new();
        let mut turns: Vec<Turn> = Vec::new();
        let mut route_index = 0;
        for (i, &action) in nav.actions().iter().enumerate() {
            let (before, after) = (states[i], states[i + 1]);
            if after.pano != before.pano {
                route_index += 1;
                if is_intersection(graph, after.pano) {
                    intersection_indexes.push(route_index);
                }
            }
            if matches!(action, Action::Left | Action::Right) {
                match turns.last_mut() {
                    Some(t) if t.route_index == route_index => t.rotations += 1,
                    _ => turns.push(Turn {
                        route_index,
                        direction: action,
                        rotations: 1,
                    }),
                }
            }
        }
        Self {
            panoramas: instance.route.len(),
            gold_actions: nav.actions().to_vec(),
            reproduced,
            intersection_indexes,
            turns,
        }
    }

    /// Any turn_around among the gold actions.
    pub fn turns_around(&self) -> bool {
        self.gold_actions.contains(&Action::TurnAround)
    }

    /// The legs: one per turn, then the last one to the stop.
    pub fn legs(&self) -> Vec<Leg> {
        let mut legs = Vec::with_capacity(self.turns.len() + 1);
        let mut from = 0;
        let ends = self
            .turns
            .iter()
            .map(|t| (t.route_index, Some(*t)))
            .chain(std::iter::once((self.panoramas - 1, None)));
        for (end, turn) in ends {
            let inside: Vec<usize> = self
                .intersection_indexes
                .iter()
                .copied()
                .filter(|&i| i > from && i <= end)
                .collect();
            let last = inside.last().copied().unwrap_or(from);
            legs.push(Leg {
                intersections: inside.len(),
                turn,
                steps_after_last_intersection: end - last,
            });
            from = end;
        }
        legs
    }
}
