//! Routes walked as the environment walks them: a Map2seq start (heading along an out-edge,
//! then the automatic forward), forward along streets, turns only where the navigator's left or
//! right leads somewhere other than its forward (an intersection), a stop after a sampled
//! number of panoramas. Each route is kept only when the teacher's gold actions, replayed with
//! the episode rules, walk exactly that route with the sampled number of turns.
use crate::nav::{Action, DatasetName, Instance, Navigator, PanoIdx, StreetGraph};
use crate::rng::SplitMix64;

use super::facts::{is_intersection, RouteFacts};

/// The shape of the routes to imitate.
#[derive(Clone, Debug, PartialEq)]
pub struct RouteShape {
    /// Panoramas per route, uniform in this range.
    pub min_panoramas: usize,
    pub max_panoramas: usize,
    /// Probability of a route with `k` turns, `k` = 0, 1, ….
    pub turn_probabilities: Vec<f64>,
    /// Intersection arrivals per panorama moved, to spread the turns over the route.
    pub intersections_per_step: f64,
}

impl RouteShape {
    /// Measured on the 1,172 leak-free routes of map2seq_seen dev+test (BENCHMARKS.md,
    /// *Synthetic episodes*): 35..45 panoramas (mean 39.97, sd 3.22, close to uniform), turns
    /// 0/1/2/3/4+ in 0.008/0.342/0.531/0.101/0.019 of the routes, 3.73 intersection arrivals
    /// per route (0.096 per panorama moved).
    pub fn map2seq_seen() -> Self {
        Self {
            min_panoramas: 35,
            max_panoramas: 45,
            turn_probabilities: vec![0.008, 0.342, 0.531, 0.101, 0.018],
            intersections_per_step: 0.096,
        }
    }

    /// One route's length and turn count, drawn once per episode (drawing them again for
    /// each walk attempt would favour the shapes that are easy to walk).
    pub fn sample(&self, rng: &mut SplitMix64) -> RouteTarget {
        RouteTarget {
            panoramas: self.min_panoramas + rng.below(self.max_panoramas - self.min_panoramas + 1),
            turns: self.sample_turns(rng),
        }
    }

    fn sample_turns(&self, rng: &mut SplitMix64) -> usize {
        let total: f64 = self.turn_probabilities.iter().sum();
        let mut u = rng.next_f64() * total;
        for (k, &p) in self.turn_probabilities.iter().enumerate() {
            if u < p {
                return k;
            }
            u -= p;
        }
        self.turn_probabilities.len() - 1
    }
}

/// What one walk aims for.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct RouteTarget {
    pub panoramas: usize,
    pub turns: usize,
}

/// The panoramas a walk may use: the seen area.
pub fn in_seen_area(graph: &StreetGraph, v: PanoIdx) -> bool {
    graph.panorama(v).partition == "seen"
}

/// Start panoramas: seen, with at least two out-edges (a dead end has no street ahead).
pub fn start_candidates(graph: &StreetGraph) -> Vec<PanoIdx> {
    (0..graph.len() as PanoIdx)
        .filter(|&v| in_seen_area(graph, v) && graph.out_degree(v) >= 2)
        .collect()
}

/// One walk attempt; `None` when it runs into a dead end, a panorama already visited or the
/// unseen area, or the teacher would not walk it with the sampled turns.
pub fn try_walk(
    graph: &StreetGraph,
    starts: &[PanoIdx],
    target: RouteTarget,
    shape: &RouteShape,
    rng: &mut SplitMix64,
) -> Option<(Instance, RouteFacts)> {
    let RouteTarget {
        panoramas: length,
        turns: wanted_turns,
    } = target;
    let start = starts[rng.below(starts.len())];
    let first: Vec<_> = graph
        .out_edges(start)
        .iter()
        .filter(|e| in_seen_area(graph, e.target))
        .collect();
    if first.is_empty() {
        return None;
    }
    let start_heading_deg = first[rng.below(first.len())].heading_deg;
    let mut nav = Navigator::new(graph, start, start_heading_deg);
    // Map2seq's automatic first forward: the start heading points along an out-edge.
    nav.step(Action::Forward);
    let mut turns = 0;
    while nav.path().len() < length {
        let cur = nav.state().pano;
        if graph.out_degree(cur) <= 1 {
            return None;
        }
        let remaining = (length - nav.path().len()) as f64;
        let expected_intersections = (remaining * shape.intersections_per_step).max(1.0);
        let turn_chance = (wanted_turns.saturating_sub(turns)) as f64 / expected_intersections;
        if is_intersection(graph, cur) && rng.next_f64() < turn_chance {
            let first_choice = if rng.below(2) == 0 {
                Action::Left
            } else {
                Action::Right
            };
            let ahead = nav.next_state(Action::Forward).pano;
            let turn = [first_choice, opposite(first_choice)]
                .into_iter()
                .find(|&d| {
                    graph
                        .target_at(cur, nav.next_state(d).heading_deg)
                        .is_some_and(|t| t != ahead && in_seen_area(graph, t))
                });
            if let Some(d) = turn {
                nav.step(d);
                turns += 1;
            }
        }
        let before = nav.path().len();
        nav.step(Action::Forward);
        let &next = nav.path().last().expect("a path holds its start");
        if nav.path().len() == before
            || !in_seen_area(graph, next)
            || nav.path()[..before].contains(&next)
        {
            return None;
        }
    }
    let instance = Instance {
        id: String::new(),
        route: nav.path().to_vec(),
        navigation_text: String::new(),
        start_heading_deg,
        file_start_heading_deg: start_heading_deg,
        line: 0,
    };
    let facts = RouteFacts::of(graph, &instance, DatasetName::Map2seq);
    let clean = facts.reproduced
        && !facts.turns_around()
        && facts.turns.len() == wanted_turns
        && facts.turns.iter().all(|t| t.rotations == 1);
    clean.then_some((instance, facts))
}

fn opposite(a: Action) -> Action {
    match a {
        Action::Left => Action::Right,
        _ => Action::Left,
    }
}
