//! Why an episode failed, read from the gold route and the agent's panorama path on the graph.
//!
//! The categories, checked in this order (the first that holds is the episode's):
//! 1. [`Outcome::Success`]: TC = 1 (the final panorama is the target or next to it).
//! 2. [`Outcome::WalkedPast`]: the agent was at a panorama where stopping would have scored
//!    TC = 1, and went on (a stop-timing error: it stopped too late, or never).
//! 3. [`Outcome::StepCap`]: it never stopped (the episode ended at the step cap) and was never
//!    where a stop would have scored.
//! 4. [`Outcome::StoppedEarly`]: its path is the start of the gold route: it stopped on the
//!    route, short of the target.
//! 5. Otherwise the path leaves the gold route. At the first panorama P where the agent's next
//!    panorama differs from gold's, both moves are read against the heading the agent arrived
//!    at P with (the start heading when P is the start): the *straight* move is P's out-edge
//!    closest to that heading, when it is within 45°; a move of 135° or more is *back*; any
//!    other move is a *left* or *right* turn by its side.
//!    - [`Outcome::WrongDirection`]: the agent went back (turned around, or set off the wrong
//!      way), gold went back and the agent did not, or both turned but to opposite sides.
//!    - [`Outcome::MissedTurn`]: gold turned and the agent went straight.
//!    - [`Outcome::WrongTurn`]: the agent turned where gold goes straight (it turned at the
//!      wrong intersection), or took another street than gold's on the same side (or, at a
//!      fork, the other of two roughly straight streets).
use super::super::dataset::Instance;
use super::super::graph::{relative_angle, PanoIdx, StreetGraph};

/// A move within this angle of the arrival heading can be the straight one (degrees).
pub const STRAIGHT_WITHIN_DEG: f64 = 45.0;
/// A move at least this far from the arrival heading goes back (degrees).
pub const BACK_FROM_DEG: f64 = 135.0;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Outcome {
    Success,
    WrongTurn,
    MissedTurn,
    WrongDirection,
    StoppedEarly,
    WalkedPast,
    StepCap,
}

impl Outcome {
    pub const ALL: [Outcome; 7] = [
        Outcome::Success,
        Outcome::WrongTurn,
        Outcome::MissedTurn,
        Outcome::WrongDirection,
        Outcome::StoppedEarly,
        Outcome::WalkedPast,
        Outcome::StepCap,
    ];

    /// A stable key (used in the report's data and filters).
    pub fn key(self) -> &'static str {
        match self {
            Outcome::Success => "success",
            Outcome::WrongTurn => "wrong_turn",
            Outcome::MissedTurn => "missed_turn",
            Outcome::WrongDirection => "wrong_direction",
            Outcome::StoppedEarly => "stopped_early",
            Outcome::WalkedPast => "walked_past",
            Outcome::StepCap => "step_cap",
        }
    }

    /// What the report shows.
    pub fn label(self) -> &'static str {
        match self {
            Outcome::Success => "success",
            Outcome::WrongTurn => "turned where gold goes straight / wrong street",
            Outcome::MissedTurn => "missed a turn",
            Outcome::WrongDirection => "wrong direction",
            Outcome::StoppedEarly => "stopped early on the route",
            Outcome::WalkedPast => "walked past the target",
            Outcome::StepCap => "hit the step cap",
        }
    }
}

/// How a move leaves a panorama, relative to the arrival heading.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Move {
    Straight,
    Left,
    Right,
    Back,
}

/// The category of one episode: `path` is the agent's panorama path (start first), `stopped`
/// whether it ended by stop rather than the step cap.
pub fn classify(
    graph: &StreetGraph,
    instance: &Instance,
    path: &[PanoIdx],
    stopped: bool,
) -> Outcome {
    let gold = &instance.route;
    let target = *gold.last().expect("a route is never empty");
    let last = *path.last().expect("a path is never empty");
    if graph.is_contiguous(last, target) {
        return Outcome::Success;
    }
    if path.iter().any(|&p| graph.is_contiguous(p, target)) {
        return Outcome::WalkedPast;
    }
    if !stopped {
        return Outcome::StepCap;
    }
    // Same start, so the first difference is at 1 or later; a path that is no prefix of the
    // route and never reached the target differs from it before either ends.
    let d = match path.iter().zip(gold).position(|(a, g)| a != g) {
        None => return Outcome::StoppedEarly,
        Some(d) => d,
    };
    let at = path[d - 1];
    let arrival = if d >= 2 {
        graph.heading_to(path[d - 2], at)
    } else {
        None
    }
    .unwrap_or(instance.start_heading_deg);
    let gold_move = classify_move(graph, at, arrival, gold[d]);
    let agent_move = classify_move(graph, at, arrival, path[d]);
    use Move::*;
    match (gold_move, agent_move) {
        (_, Back) | (Back, _) | (Left, Right) | (Right, Left) => Outcome::WrongDirection,
        (Left | Right, Straight) => Outcome::MissedTurn,
        _ => Outcome::WrongTurn,
    }
}

fn classify_move(graph: &StreetGraph, at: PanoIdx, arrival_deg: f64, to: PanoIdx) -> Move {
    let Some(heading) = graph.heading_to(at, to) else {
        // Not linked (cannot happen on a walkable path): nothing to read the move from.
        return Move::Straight;
    };
    let angle = relative_angle(arrival_deg, heading);
    if angle.abs() >= BACK_FROM_DEG {
        return Move::Back;
    }
    let straightest = graph
        .out_edges(at)
        .iter()
        .map(|e| relative_angle(arrival_deg, e.heading_deg).abs())
        .fold(f64::INFINITY, f64::min);
    if angle.abs() <= STRAIGHT_WITHIN_DEG && angle.abs() <= straightest {
        Move::Straight
    } else if angle < 0.0 {
        Move::Left
    } else {
        Move::Right
    }
}
