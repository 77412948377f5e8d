//! The run report's failure categories, one hand-made trajectory per category on real Map2seq
//! routes (../shared/data when present, else the embedded sample, which holds the same first
//! 30 instances), and the report's reading of trajectories files with and without decision
//! records.
use std::path::Path;

use navagent_gpu::nav::graph::relative_angle;
use navagent_gpu::nav::output::{parse_decisions, read_kept, trajectory_line};
use navagent_gpu::nav::report::{self, classify, episodes_from_text, Outcome, ReportOptions};
use navagent_gpu::nav::sample::map2seq_sample;
use navagent_gpu::nav::{
    evaluate_path, gold_action, replay, Action, Dataset, DatasetName, DecisionRecord, Episode,
    EpisodeResult, Instance, Scenario,
};

const REAL: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../shared/data");
/// The instances the cases choose from: those the embedded sample holds too.
const CANDIDATES: usize = 30;

fn dataset() -> Dataset {
    if Path::new(REAL).join("map2seq_unseen").is_dir() {
        Dataset::load(
            Path::new(REAL),
            DatasetName::Map2seq,
            Scenario::Unseen,
            "dev",
        )
        .unwrap()
    } else {
        map2seq_sample()
    }
}

/// The teacher's actions for `inst`, stop included.
fn gold_actions(ds: &Dataset, inst: &Instance) -> Vec<Action> {
    let mut ep = Episode::start(&ds.graph, inst, ds.name);
    let mut actions = Vec::new();
    while ep.wants_action() {
        let a = gold_action(&ep.nav, &inst.route);
        ep.apply(a);
        actions.push(a);
    }
    actions
}

/// Replays `actions`, checks the walk failed (TC 0) when `fails`, and classifies it.
fn outcome_of(ds: &Dataset, inst: &Instance, actions: &[Action]) -> (Outcome, Vec<u32>, bool) {
    let ep = replay(&ds.graph, inst, ds.name, actions);
    let path = ep.nav.path().to_vec();
    (
        classify(&ds.graph, inst, &path, ep.stopped()),
        path,
        ep.stopped(),
    )
}

fn tc(ds: &Dataset, inst: &Instance, path: &[u32]) -> u8 {
    evaluate_path(&ds.graph, &inst.route, path).unwrap().tc
}

/// The agent steps at which the episode has just arrived at an intersection (more than two
/// links) on the gold route, with the heading it arrived with.
fn intersections_on_route(ds: &Dataset, inst: &Instance, gold: &[Action]) -> Vec<(usize, f64)> {
    let mut ep = Episode::start(&ds.graph, inst, ds.name);
    let mut out = Vec::new();
    for (k, &a) in gold.iter().enumerate() {
        let states = ep.nav.states();
        let arrived = states.len() >= 2 && states[states.len() - 2].pano != ep.nav.state().pano;
        if arrived && ds.graph.out_degree(ep.nav.state().pano) > 2 {
            out.push((k, ep.nav.state().heading_deg));
        }
        ep.apply(a);
    }
    out
}

/// Heading of the move the walk makes after `k` agent actions, from where it stands then.
fn move_angle(ds: &Dataset, inst: &Instance, actions: &[Action], k: usize, arrival: f64) -> f64 {
    let before = replay(&ds.graph, inst, ds.name, &actions[..k])
        .nav
        .path()
        .len();
    let ep = replay(&ds.graph, inst, ds.name, actions);
    let p = ep.nav.path();
    let h = ds.graph.heading_to(p[before - 1], p[before]).unwrap();
    relative_angle(arrival, h)
}

#[test]
fn gold_actions_succeed_and_so_does_a_stop_next_to_the_target() {
    let ds = dataset();
    let inst = &ds.instances[0];
    let gold = gold_actions(&ds, inst);
    assert_eq!(outcome_of(&ds, inst, &gold).0, Outcome::Success);
    // One panorama short of the target still scores TC 1 (contiguous), so it is a success.
    let mut short = gold[..gold.len() - 2].to_vec();
    short.push(Action::Stop);
    let (o, path, _) = outcome_of(&ds, inst, &short);
    assert_eq!(path.len(), inst.route.len() - 1);
    assert_eq!(o, Outcome::Success);
}

#[test]
fn stopping_halfway_along_the_route_is_stopped_early() {
    let ds = dataset();
    let inst = &ds.instances[1];
    let gold = gold_actions(&ds, inst);
    let mut half = gold[..gold.len() / 2].to_vec();
    half.push(Action::Stop);
    let (o, path, stopped) = outcome_of(&ds, inst, &half);
    assert!(stopped && tc(&ds, inst, &path) == 0 && inst.route.starts_with(&path));
    assert_eq!(o, Outcome::StoppedEarly);
}

#[test]
fn going_on_through_the_target_is_walked_past() {
    let ds = dataset();
    // The first route whose gold walk, continued three panoramas forward, ends 2+ hops away.
    let case = ds.instances[..CANDIDATES].iter().find_map(|inst| {
        let mut a = gold_actions(&ds, inst);
        a.pop(); // the stop
        a.extend([Action::Forward; 3]);
        a.push(Action::Stop);
        let (o, path, _) = outcome_of(&ds, inst, &a);
        (path.len() == inst.route.len() + 3 && tc(&ds, inst, &path) == 0).then_some((inst, o, path))
    });
    let (inst, o, path) = case.expect("a route that goes on past its target");
    assert!(path.starts_with(&inst.route), "{}", inst.id);
    assert_eq!(o, Outcome::WalkedPast, "{}", inst.id);
}

#[test]
fn never_stopping_away_from_the_target_is_the_step_cap() {
    let ds = dataset();
    let inst = &ds.instances[2];
    // Turning around in place 60 times: the cap ends it at the first panorama after the
    // automatic forward, far from the target.
    let (o, path, stopped) = outcome_of(&ds, inst, &[Action::TurnAround; 60]);
    assert!(!stopped && path.len() == 2 && tc(&ds, inst, &path) == 0);
    assert_eq!(o, Outcome::StepCap);
}

#[test]
fn turning_back_at_the_first_step_is_wrong_direction() {
    let ds = dataset();
    let inst = &ds.instances[3];
    let walk = [
        Action::TurnAround,
        Action::Forward,
        Action::Forward,
        Action::Stop,
    ];
    let (o, path, stopped) = outcome_of(&ds, inst, &walk);
    // Start, the automatic forward's panorama, back to the start and one beyond.
    assert_eq!(path[2], inst.route[0]);
    assert!(stopped && tc(&ds, inst, &path) == 0);
    assert_eq!(o, Outcome::WrongDirection);
}

/// A walk that follows gold up to intersection step `k`, then does `instead`, two forwards
/// and stops.
fn deviate(gold: &[Action], k: usize, instead: Action) -> Vec<Action> {
    let mut a = gold[..k].to_vec();
    a.extend([instead, Action::Forward, Action::Forward, Action::Stop]);
    if instead != Action::Forward {
        a.insert(k + 1, Action::Forward); // a turn rotates in place; the forward moves
    }
    a
}

#[test]
fn turning_where_gold_goes_straight_is_wrong_turn() {
    let ds = dataset();
    // The first intersection on a route where gold goes on within 20° of straight and a left
    // turn leaves at 60–120° to the left.
    let case = ds.instances[..CANDIDATES].iter().find_map(|inst| {
        let gold = gold_actions(&ds, inst);
        intersections_on_route(&ds, inst, &gold)
            .into_iter()
            .find_map(|(k, arrival)| {
                if gold[k] != Action::Forward
                    || move_angle(&ds, inst, &gold, k, arrival).abs() > 20.0
                {
                    return None;
                }
                let walk = deviate(&gold, k, Action::Left);
                let turn = move_angle(&ds, inst, &walk, k, arrival);
                let (o, path, _) = outcome_of(&ds, inst, &walk);
                ((-120.0..=-60.0).contains(&turn) && tc(&ds, inst, &path) == 0)
                    .then(|| (inst.id.clone(), o))
            })
    });
    let (id, o) = case.expect("a route that goes straight through an intersection");
    assert_eq!(o, Outcome::WrongTurn, "{id}");
}

#[test]
fn going_straight_where_gold_turns_is_missed_turn() {
    let ds = dataset();
    // The first intersection where gold turns 60–120° and forward goes on within 20°.
    let case = ds.instances[..CANDIDATES].iter().find_map(|inst| {
        let gold = gold_actions(&ds, inst);
        intersections_on_route(&ds, inst, &gold)
            .into_iter()
            .find_map(|(k, arrival)| {
                if !matches!(gold[k], Action::Left | Action::Right) {
                    return None;
                }
                let turn = move_angle(&ds, inst, &gold, k + 1, arrival).abs();
                let walk = deviate(&gold, k, Action::Forward);
                let straight = move_angle(&ds, inst, &walk, k, arrival).abs();
                let (o, path, _) = outcome_of(&ds, inst, &walk);
                ((60.0..=120.0).contains(&turn) && straight <= 20.0 && tc(&ds, inst, &path) == 0)
                    .then(|| (inst.id.clone(), o))
            })
    });
    let (id, o) = case.expect("a route that turns at an intersection");
    assert_eq!(o, Outcome::MissedTurn, "{id}");
}

fn decision(step: usize, chosen: Action, p: f32) -> DecisionRecord {
    DecisionRecord {
        step,
        observation: vec!["There is a 3-way intersection.".into()],
        chosen,
        candidates: vec![(format!(" {}", chosen.as_str()), p), (" the".into(), 0.01)],
    }
}

#[test]
fn decision_records_round_trip_and_files_without_them_still_report() {
    let ds = dataset();
    let inst = &ds.instances[0];
    let actions = gold_actions(&ds, inst);
    let ep = replay(&ds.graph, inst, ds.name, &actions);
    let decisions: Vec<DecisionRecord> = actions
        .iter()
        .enumerate()
        .map(|(k, &a)| decision(k, a, 0.5))
        .collect();
    let result = EpisodeResult {
        episode: 0,
        id: inst.id.clone(),
        actions: actions.clone(),
        path: ep.nav.path().to_vec(),
        stopped: true,
        metrics: evaluate_path(&ds.graph, &inst.route, ep.nav.path()).unwrap(),
        decisions: decisions.clone(),
    };
    let with = trajectory_line(&ds, &result);
    assert_eq!(parse_decisions(&with).unwrap(), Some(decisions.clone()));
    let without = trajectory_line(
        &ds,
        &EpisodeResult {
            decisions: vec![],
            ..result.clone()
        },
    );
    assert!(without.get("decisions").is_none());
    assert_eq!(parse_decisions(&without).unwrap(), None);

    // A run's line with records, an older line without, and an eval input holding a path only.
    let second = &ds.instances[1];
    let path_only = serde_json::json!({
        "id": second.id,
        "path": second.route[..3].iter().map(|&p| ds.graph.panoid(p)).collect::<Vec<_>>(),
    });
    let text = format!("{with}\n{path_only}\n");
    let eps = episodes_from_text(&ds, "t.jsonl", &text).unwrap();
    assert_eq!(eps.len(), 2);
    assert_eq!(eps[0].decisions.as_deref(), Some(&decisions[..]));
    assert_eq!(
        (eps[0].outcome, eps[1].outcome),
        (Outcome::Success, Outcome::StoppedEarly)
    );
    assert!(eps[1].actions.is_none() && eps[1].decisions.is_none());
    let html = report::render_html(&ds, &eps, &ReportOptions::default());
    assert!(html.contains(&format!("\"id\":\"{}\"", second.id)));
    // Self-contained: no script, style sheet or image is fetched.
    for fetch in ["src=\"http", "href=\"http", "@import", "url(http"] {
        assert!(!html.contains(fetch), "{fetch}");
    }

    // --resume reads a file whose lines hold records, and keeps them byte for byte.
    let dir = std::env::temp_dir().join(format!("nav_report_{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("t.jsonl");
    std::fs::write(&file, format!("{with}\n")).unwrap();
    let kept = read_kept(&ds, &file).unwrap();
    assert_eq!(kept.lines[0].text, with.to_string());
    std::fs::remove_dir_all(&dir).ok();

    // A malformed record names the line.
    let mut bad = with.clone();
    bad["decisions"][0]["top"] = serde_json::json!([["x"]]);
    let err = episodes_from_text(&ds, "t.jsonl", &format!("{bad}\n"))
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("t.jsonl") && err.contains("decisions[0]"),
        "{err}"
    );
}
