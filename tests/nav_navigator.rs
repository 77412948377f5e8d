//! Navigator and episode rules on hand-made graphs whose expected moves are worked out by hand
//! from the reference's rules (VELMA base_navigator.py), then on the real graph.
use navagent_gpu::nav::{
    replay, Action, DatasetName, Episode, Instance, Navigator, StreetGraph, MAX_STEPS,
};

/// Builds a graph from `(id, lat, lng)` nodes and `(from, heading, to)` links, in that order.
fn graph(nodes: &[(&str, f64, f64)], links: &[(&str, i32, &str)]) -> StreetGraph {
    let n: String = nodes
        .iter()
        .map(|(id, lat, lng)| format!("{id},0,{lat},{lng},unseen\n"))
        .collect();
    let l: String = links
        .iter()
        .map(|(a, h, b)| format!("{a},{h},{b}\n"))
        .collect();
    StreetGraph::parse("nodes.txt", &n, "links.txt", &l).unwrap()
}

fn at(g: &StreetGraph, id: &str) -> u32 {
    g.index_of(id).unwrap()
}

/// A 4-way node C (out-edges 350 to N, 80 to E, 185 to S, 265 to W) whose arms lead back.
fn four_way() -> StreetGraph {
    graph(
        &[
            ("C", 0.0, 0.0),
            ("N", 1e-3, 0.0),
            ("E", 0.0, 1e-3),
            ("S", -1e-3, 0.0),
            ("W", 0.0, -1e-3),
        ],
        &[
            ("C", 350, "N"),
            ("C", 80, "E"),
            ("C", 185, "S"),
            ("C", 265, "W"),
            ("N", 170, "C"),
            ("E", 260, "C"),
            ("S", 10, "C"),
            ("W", 85, "C"),
        ],
    )
}

#[test]
fn four_way_entered_forward_is_the_middle_edge_and_left_right_the_smallest_rotations() {
    let g = four_way();
    let mut nav = Navigator::new(&g, at(&g, "S"), 10.0);
    nav.step(Action::Forward); // S -> C along heading 10
    assert_eq!(nav.state().pano, at(&g, "C"));
    assert_eq!(nav.state().heading_deg, 10.0);
    // Without the back edge (185) and sorted by signed angle from 10: [265, 350, 80].
    let fwd = nav.next_state(Action::Forward);
    assert_eq!((fwd.pano, fwd.heading_deg), (at(&g, "N"), 350.0));
    // left: smallest counter-clockwise rotation from forward 350 among {80, 265} -> 265.
    let left = nav.next_state(Action::Left);
    assert_eq!((left.pano, left.heading_deg), (at(&g, "C"), 265.0));
    let right = nav.next_state(Action::Right);
    assert_eq!((right.pano, right.heading_deg), (at(&g, "C"), 80.0));
    // turn_around: closest to 10 - 180 = 190 -> 185, in place.
    let back = nav.next_state(Action::TurnAround);
    assert_eq!((back.pano, back.heading_deg), (at(&g, "C"), 185.0));
    assert_eq!(nav.next_state(Action::Stop), nav.state());
}

#[test]
fn four_way_reached_by_rotation_uses_the_current_heading_as_forward() {
    let g = four_way();
    let mut nav = Navigator::new(&g, at(&g, "S"), 10.0);
    nav.step(Action::Forward);
    nav.step(Action::Left); // now at C, heading 265, previous state also at C
    assert_eq!(nav.state().heading_deg, 265.0);
    // forward follows the heading's own edge.
    assert_eq!(nav.next_state(Action::Forward).pano, at(&g, "W"));
    // All four edges are candidates now (nothing dropped): left of 265 is 185, right is 350.
    assert_eq!(nav.next_state(Action::Left).heading_deg, 185.0);
    assert_eq!(nav.next_state(Action::Right).heading_deg, 350.0);
    // Rotations add nothing to the path.
    assert_eq!(nav.path(), &[at(&g, "S"), at(&g, "C")]);
}

#[test]
fn intersection_at_the_start_with_a_heading_between_edges() {
    let g = four_way();
    let nav = Navigator::new(&g, at(&g, "C"), 45.0);
    assert_eq!(nav.next_state(Action::Left).heading_deg, 350.0);
    assert_eq!(nav.next_state(Action::Right).heading_deg, 80.0);
    // No edge at 45: the reference has no rule (it would fail); the navigator stays.
    assert_eq!(nav.next_state(Action::Forward), nav.state());
    // Python's round() halves to even: 44.5 -> 44, 45.5 -> 46.
    assert_eq!(
        Navigator::new(&g, at(&g, "C"), 44.5).state().heading_deg,
        44.0
    );
    assert_eq!(
        Navigator::new(&g, at(&g, "C"), 45.5).state().heading_deg,
        46.0
    );
}

#[test]
fn three_way_left_and_right_are_the_first_and_last_sorted_edges_and_ties_go_first() {
    // T junction: from S heading 0 the two remaining edges (90, 270) are equally far from 0.
    let g = graph(
        &[
            ("C", 0.0, 0.0),
            ("E", 0.0, 1e-3),
            ("W", 0.0, -1e-3),
            ("S", -1e-3, 0.0),
        ],
        &[
            ("C", 90, "E"),
            ("C", 270, "W"),
            ("C", 180, "S"),
            ("S", 0, "C"),
            ("E", 270, "C"),
            ("W", 90, "C"),
        ],
    );
    let mut nav = Navigator::new(&g, at(&g, "S"), 0.0);
    nav.step(Action::Forward);
    // sorted by signed angle: [270 (-90), 90 (+90)]; the tie for forward goes to the first.
    assert_eq!(nav.next_state(Action::Forward).pano, at(&g, "W"));
    assert_eq!(nav.next_state(Action::Left).heading_deg, 270.0);
    assert_eq!(nav.next_state(Action::Right).heading_deg, 90.0);
}

#[test]
fn five_way_entered_with_an_even_count_takes_the_closer_middle_edge() {
    let g = graph(
        &[
            ("C", 0.0, 0.0),
            ("A", 1e-3, 0.0),
            ("B", 1e-3, 1e-3),
            ("D", 0.0, 1e-3),
            ("S", -1e-3, 0.0),
            ("F", 0.0, -1e-3),
        ],
        &[
            ("C", 0, "A"),
            ("C", 60, "B"),
            ("C", 120, "D"),
            ("C", 200, "S"),
            ("C", 300, "F"),
            ("S", 20, "C"),
            ("S", 30, "C"), // a second S -> C link, to arrive with heading 30
        ],
    );
    // Heading 20: sorted [300, 0, 60, 120]; middles 0 (20 away) and 60 (40 away) -> 0.
    let mut nav = Navigator::new(&g, at(&g, "S"), 20.0);
    nav.step(Action::Forward);
    assert_eq!(nav.next_state(Action::Forward).pano, at(&g, "A"));
    // Heading 30: both middles 30 away, the first sorted (0) wins.
    let mut nav = Navigator::new(&g, at(&g, "S"), 30.0);
    nav.step(Action::Forward);
    assert_eq!(nav.state().heading_deg, 30.0);
    assert_eq!(nav.next_state(Action::Forward).pano, at(&g, "A"));
}

/// A street M with out-edges 0 (to A) and 180 (to B); D is a dead end with one edge to M.
fn street() -> StreetGraph {
    graph(
        &[
            ("M", 0.0, 0.0),
            ("A", 1e-3, 0.0),
            ("B", -1e-3, 0.0),
            ("D", 0.0, 1e-3),
        ],
        &[
            ("M", 0, "A"),
            ("M", 180, "B"),
            ("A", 180, "M"),
            ("B", 0, "M"),
            ("D", 270, "A"),
        ],
    )
}

#[test]
fn two_way_node_snaps_to_the_closest_edge_and_left_right_become_forward() {
    let g = street();
    let nav = Navigator::new(&g, at(&g, "M"), 10.0);
    let f = nav.next_state(Action::Forward);
    assert_eq!((f.pano, f.heading_deg), (at(&g, "A"), 0.0));
    assert_eq!(nav.validate(Action::Left), Action::Forward);
    assert_eq!(nav.validate(Action::Right), Action::Forward);
    assert_eq!(nav.validate(Action::TurnAround), Action::TurnAround);
    // Unvalidated, left only rotates onto the closest edge.
    let l = nav.next_state(Action::Left);
    assert_eq!((l.pano, l.heading_deg), (at(&g, "M"), 0.0));
    // turn_around: closest to (10 - 180) mod 360 = 190 -> 180.
    assert_eq!(nav.next_state(Action::TurnAround).heading_deg, 180.0);
}

#[test]
fn dead_end_allows_only_stop_and_turn_around() {
    let g = street();
    let nav = Navigator::new(&g, at(&g, "D"), 0.0);
    for a in [Action::Forward, Action::Left, Action::Right] {
        assert_eq!(nav.validate(a), Action::Stop, "{a}");
    }
    assert_eq!(nav.validate(Action::TurnAround), Action::TurnAround);
    assert_eq!(nav.next_state(Action::TurnAround).heading_deg, 270.0);
    // A (out-edge only to M): entered from M with heading 0, forward has no edge -> stays.
    let mut nav = Navigator::new(&g, at(&g, "M"), 0.0);
    nav.step(Action::Forward);
    assert_eq!(nav.state().pano, at(&g, "A"));
    assert_eq!(nav.next_state(Action::Forward), nav.state());
    assert_eq!(nav.next_state(Action::Left), nav.state());
}

#[test]
fn action_spellings() {
    assert_eq!(Action::parse("turn left"), Action::Left);
    assert_eq!(Action::parse("Turn_Right"), Action::Right);
    assert_eq!(Action::parse("turn around"), Action::TurnAround);
    assert_eq!(Action::parse("turnaround"), Action::TurnAround);
    assert_eq!(Action::parse("stop"), Action::Stop);
    assert_eq!(Action::parse("fly"), Action::Forward);
}

fn instance(route: Vec<u32>, heading: f64) -> Instance {
    Instance {
        id: "x".into(),
        route,
        navigation_text: String::new(),
        start_heading_deg: heading,
        file_start_heading_deg: heading,
        line: 1,
    }
}

#[test]
fn map2seq_first_forward_is_automatic_and_not_validated() {
    let g = street();
    // D is a dead end: an agent's forward there would become stop, the automatic one moves.
    let inst = instance(vec![at(&g, "D"), at(&g, "A")], 270.0);
    let ep = Episode::start(&g, &inst, DatasetName::Map2seq);
    assert_eq!(ep.nav.path(), &[at(&g, "D"), at(&g, "A")]);
    assert!(ep.agent_actions().is_empty());
    let td = Episode::start(&g, &inst, DatasetName::Touchdown);
    assert_eq!(td.nav.path(), &[at(&g, "D")]);
    let replayed = replay(
        &g,
        &inst,
        DatasetName::Touchdown,
        &[Action::Forward, Action::Forward],
    );
    assert_eq!(replayed.agent_actions(), &[Action::Stop]);
    assert!(replayed.stopped());
}

#[test]
fn an_episode_that_never_stops_ends_after_56_actions() {
    // A ring of 2-way nodes, so every action but stop moves on.
    let n = 8;
    let nodes: Vec<(String, f64, f64)> = (0..n)
        .map(|i| (format!("R{i}"), i as f64 * 1e-4, 0.0))
        .collect();
    let node_refs: Vec<(&str, f64, f64)> =
        nodes.iter().map(|(a, b, c)| (a.as_str(), *b, *c)).collect();
    let ids: Vec<String> = (0..n).map(|i| format!("R{i}")).collect();
    let mut links = Vec::new();
    for i in 0..n {
        links.push((ids[i].as_str(), 0, ids[(i + 1) % n].as_str()));
        links.push((ids[i].as_str(), 180, ids[(i + n - 1) % n].as_str()));
    }
    let g = graph(&node_refs, &links);
    let inst = instance(vec![0, 1], 0.0);
    for (ds, agent_actions) in [(DatasetName::Touchdown, 56), (DatasetName::Map2seq, 55)] {
        let ep = replay(&g, &inst, ds, &[Action::Left; 100]);
        assert_eq!(ep.nav.actions().len(), MAX_STEPS + 1, "{ds}");
        assert_eq!(ep.agent_actions().len(), agent_actions, "{ds}");
        assert!(ep.agent_actions().iter().all(|&a| a == Action::Forward));
        assert!(!ep.stopped());
        // Revisits are kept: 56 moves around a ring of 8 give a path of 57 panoramas.
        assert_eq!(ep.nav.path().len(), 57);
    }
}

const REAL: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../shared/data");

#[test]
fn real_graph_rules_at_2_3_and_4_way_nodes() {
    let dir = std::path::Path::new(REAL).join("map2seq_unseen/graph");
    if !dir.exists() {
        eprintln!(
            "note: {} absent, real-graph navigator check skipped",
            dir.display()
        );
        return;
    }
    let g = StreetGraph::load(&dir).unwrap();
    assert_eq!((g.len(), g.edge_count()), (29_641, 61_317));
    let mut checked = [0usize; 6];
    for v in 0..g.len() as u32 {
        for e in g.out_edges(v).to_vec() {
            // Arrive at e.target along e, then check each rule against its definition.
            let mut nav = Navigator::new(&g, v, e.heading_deg);
            nav.step(Action::Forward);
            let c = e.target;
            assert_eq!(nav.state().pano, c);
            let out: Vec<f64> = g.out_edges(c).iter().map(|x| x.heading_deg).collect();
            let f = nav.next_state(Action::Forward);
            match out.len() {
                0 | 1 => {
                    assert_eq!(nav.validate(Action::Forward), Action::Stop);
                }
                2 => {
                    assert_eq!(nav.validate(Action::Right), Action::Forward);
                    assert!(out.contains(&f.heading_deg));
                    assert_ne!(f.pano, c);
                }
                k => {
                    // Forward never leads straight back to where we came from.
                    assert_ne!(f.pano, v, "forward went back at {}", g.panoid(c));
                    let (l, r) = (nav.next_state(Action::Left), nav.next_state(Action::Right));
                    assert_eq!((l.pano, r.pano), (c, c));
                    if let Some(back) = g.heading_to(c, v) {
                        let mut rest: Vec<f64> =
                            out.iter().copied().filter(|&h| h != back).collect();
                        rest.sort_by(|a, b| {
                            signed(e.heading_deg, *a).total_cmp(&signed(e.heading_deg, *b))
                        });
                        if k == 3 {
                            assert_eq!((l.heading_deg, r.heading_deg), (rest[0], rest[1]));
                        }
                        if k == 4 {
                            assert_eq!(f.heading_deg, rest[1]);
                        }
                    }
                    checked[k.min(5)] += 1;
                }
            }
        }
    }
    assert!(checked[3] > 1000 && checked[4] > 3000, "{checked:?}");
}

fn signed(from: f64, to: f64) -> f64 {
    let a = to - from;
    if a > 180.0 {
        a - 360.0
    } else if a <= -180.0 {
        a + 360.0
    } else {
        a
    }
}
