//! The gold-action teacher: the action that follows the gold route, or the shortest path back
//! to the target when off it (the rules of VELMA's `get_gt_action`, read for behaviour only).
use super::action::Action;
use super::graph::{closest_heading, relative_angle, PanoIdx};
use super::navigator::Navigator;

/// At a 3-way node forward only counts when it turns less than this (the reference's rule, so
/// that a left/right turn is taught as left/right even when forward would also get there).
const THREE_WAY_FORWARD_MAX_TURN_DEG: f64 = 45.0;

pub fn gold_action(nav: &Navigator<'_>, route: &[PanoIdx]) -> Action {
    let graph = nav.graph();
    let cur = nav.state().pano;
    let target = *route.last().expect("routes are never empty");
    let mut on_route_next = None;
    let occurrences = route.iter().filter(|&&p| p == cur).count();
    if occurrences > 0 {
        let index = if occurrences == 1 {
            route.iter().position(|&p| p == cur).unwrap()
        } else {
            // A route through a panorama twice: pick the visit matching our own visits so far.
            let ours = nav.path().iter().filter(|&&p| p == cur).count();
            let nth = occurrences.min(ours) - 1;
            route
                .iter()
                .enumerate()
                .filter(|(_, &p)| p == cur)
                .nth(nth)
                .unwrap()
                .0
        };
        if index == route.len() - 1 {
            return Action::Stop;
        }
        on_route_next = Some(route[index + 1]);
    }
    // Off the route (or a route step with no edge, which the reference would reject):
    // follow the shortest path to the target.
    let (next, next_heading) =
        match on_route_next.and_then(|n| Some((n, graph.heading_to(cur, n)?))) {
            Some(x) => x,
            None => {
                let Some(path) = graph.shortest_path(cur, target) else {
                    return Action::Stop;
                };
                if path.len() <= 1 {
                    return Action::Stop;
                }
                (path[1], graph.heading_to(cur, path[1]).unwrap())
            }
        };

    let fwd = nav.next_state(Action::Forward);
    if fwd.pano == next
        && (graph.out_degree(cur) != 3
            || relative_angle(fwd.heading_deg, next_heading).abs() < THREE_WAY_FORWARD_MAX_TURN_DEG)
    {
        return Action::Forward;
    }
    if nav.next_state(Action::TurnAround).heading_deg == next_heading {
        return Action::TurnAround;
    }
    let left = nav.next_state(Action::Left).heading_deg;
    if left == next_heading {
        return Action::Left;
    }
    let right = nav.next_state(Action::Right).heading_deg;
    if right == next_heading {
        return Action::Right;
    }
    // Several rotations needed: turn the way that gets closer (left on a tie).
    if closest_heading(next_heading, [left, right]) == Some(left) {
        Action::Left
    } else {
        Action::Right
    }
}
