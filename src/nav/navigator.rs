//! The navigation environment: a state (panorama, heading) moved by actions with the
//! reference implementation's rules (VELMA `vln/base_navigator.py`, read for behaviour only).
use super::action::Action;
use super::graph::{closest_heading, py_mod, relative_angle, PanoIdx, StreetGraph};

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct State {
    pub pano: PanoIdx,
    /// Degrees clockwise from north, rounded to an integer like the reference.
    pub heading_deg: f64,
}

/// One episode's walk: states (initial state first), the actions taken and the panorama path.
#[derive(Clone)]
pub struct Navigator<'g> {
    graph: &'g StreetGraph,
    states: Vec<State>,
    actions: Vec<Action>,
    path: Vec<PanoIdx>,
}

impl<'g> Navigator<'g> {
    /// The reference's `init` state. Python's `round` (ties to even) is applied to the heading.
    pub fn new(graph: &'g StreetGraph, start: PanoIdx, heading_deg: f64) -> Self {
        Self {
            graph,
            states: vec![State {
                pano: start,
                heading_deg: heading_deg.round_ties_even(),
            }],
            actions: Vec::with_capacity(64),
            path: vec![start],
        }
    }

    pub fn graph(&self) -> &'g StreetGraph {
        self.graph
    }
    pub fn state(&self) -> State {
        *self.states.last().expect("navigator has an initial state")
    }
    pub fn prev_state(&self) -> Option<State> {
        let n = self.states.len();
        (n >= 2).then(|| self.states[n - 2])
    }
    /// All states, the initial one first (one more than `actions`).
    pub fn states(&self) -> &[State] {
        &self.states
    }
    /// Actions taken after the initial state.
    pub fn actions(&self) -> &[Action] {
        &self.actions
    }
    /// Panoramas in visiting order: the start, then one entry per change of panorama.
    pub fn path(&self) -> &[PanoIdx] {
        &self.path
    }
    /// Out-edge headings of the current panorama, links.txt order: the candidate directions.
    pub fn candidate_headings(&self) -> impl Iterator<Item = f64> + '_ {
        self.graph
            .out_edges(self.state().pano)
            .iter()
            .map(|e| e.heading_deg)
    }

    /// The reference's action check before each agent step: at a dead end (at most one
    /// out-edge) only stop and turn_around are kept (anything else stops); on a plain street
    /// segment (two out-edges) left and right become forward.
    pub fn validate(&self, action: Action) -> Action {
        let n = self.graph.out_degree(self.state().pano);
        if n <= 1 && !matches!(action, Action::Stop | Action::TurnAround) {
            return Action::Stop;
        }
        if n == 2 && matches!(action, Action::Left | Action::Right) {
            return Action::Forward;
        }
        action
    }

    /// Applies `action` as given (no validation).
    pub fn step(&mut self, action: Action) {
        let next = self.next_state(action);
        self.actions.push(action);
        if next.pano != self.state().pano {
            self.path.push(next.pano);
        }
        self.states.push(next);
    }

    /// The state `action` would lead to.
    pub fn next_state(&self, action: Action) -> State {
        let cur = self.state();
        let stay = |heading_deg| State {
            pano: cur.pano,
            heading_deg,
        };
        let edges = self.graph.out_edges(cur.pano);
        let n = edges.len();
        match action {
            Action::Stop => return cur,
            Action::Forward => {
                if let Some(t) = self.graph.target_at(cur.pano, cur.heading_deg) {
                    return State {
                        pano: t,
                        heading_deg: cur.heading_deg,
                    };
                }
            }
            Action::TurnAround => {
                let behind = py_mod(cur.heading_deg - 180.0, 360.0);
                let h = closest_heading(behind, edges.iter().map(|e| e.heading_deg));
                // No out-edge at all: the reference would fail; we stay.
                return stay(h.unwrap_or(cur.heading_deg));
            }
            Action::Left | Action::Right => {}
        }
        let next_heading = if n == 2 {
            closest_heading(cur.heading_deg, edges.iter().map(|e| e.heading_deg))
        } else if n > 2 {
            self.intersection_heading(action)
        } else {
            // A dead end: the reference keeps the state when the panorama was entered from
            // another one, and has no rule (an exception) at the start or after a rotation;
            // keeping the state covers both.
            None
        };
        let Some(next_heading) = next_heading else {
            return cur;
        };
        if action == Action::Forward {
            match self.graph.target_at(cur.pano, next_heading) {
                Some(t) => State {
                    pano: t,
                    heading_deg: next_heading,
                },
                None => cur, // a rotated heading that is no edge: the reference would fail
            }
        } else {
            stay(next_heading)
        }
    }

    fn intersection_heading(&self, action: Action) -> Option<f64> {
        let cur = self.state();
        let mut out: Vec<f64> = self.candidate_headings().collect();
        let mut forward = cur.heading_deg;
        let entered = self.prev_state().filter(|p| p.pano != cur.pano);
        if let Some(prev) = entered {
            // Drop the edge back to where we came from (when there is one; three links in the
            // public graph have no reverse edge, where the reference would fail).
            if let Some(back) = self.graph.heading_to(cur.pano, prev.pano) {
                if let Some(i) = out.iter().position(|&h| h == back) {
                    out.remove(i);
                }
            }
            let mut sorted = out.clone();
            sorted.sort_by(|&a, &b| {
                relative_angle(cur.heading_deg, a).total_cmp(&relative_angle(cur.heading_deg, b))
            });
            let m = sorted.len();
            forward = if m.is_multiple_of(2) {
                closest_heading(cur.heading_deg, [sorted[m / 2 - 1], sorted[m / 2]])?
            } else {
                sorted[m / 2]
            };
            if self.graph.out_degree(cur.pano) == 3 {
                match action {
                    Action::Left => return sorted.first().copied(),
                    Action::Right => return sorted.last().copied(),
                    _ => {}
                }
            }
        }
        let candidates = out.iter().copied().filter(|&h| h != forward);
        match action {
            Action::Forward => Some(forward),
            Action::Left => candidates
                .min_by(|&a, &b| py_mod(forward - a, 360.0).total_cmp(&py_mod(forward - b, 360.0))),
            Action::Right => candidates
                .min_by(|&a, &b| py_mod(a - forward, 360.0).total_cmp(&py_mod(b - forward, 360.0))),
            _ => None,
        }
    }
}
