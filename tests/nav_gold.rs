//! The gold teacher reaches every target except where the reference's own rules stop it, and
//! scoring replayed actions equals scoring the paths they produce; on the embedded sample
//! always, on the real splits in ../shared/data when present.
use std::path::Path;

use navagent_gpu::nav::predictions::{evaluate_predictions, parse_predictions};
use navagent_gpu::nav::sample::{map2seq_sample, touchdown_sample};
use navagent_gpu::nav::{
    output, run_episodes, Dataset, DatasetName, GoldAgent, RandomAgent, Scenario, SchedulerConfig,
};

const REAL: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../shared/data");

fn quiet(batch_size: usize) -> SchedulerConfig {
    SchedulerConfig {
        batch_size,
        progress: false,
    }
}

/// Runs the gold agent; returns the ids whose path is not exactly the route.
fn gold_misses(ds: &Dataset) -> Vec<String> {
    let run = run_episodes(ds, &mut GoldAgent, &quiet(64)).unwrap();
    let mut misses = Vec::new();
    for r in &run.results {
        let route = &ds.instances[r.episode].route;
        if &r.path != route {
            misses.push(r.id.clone());
        } else {
            assert_eq!(
                (r.metrics.tc, r.metrics.spd, r.metrics.kpa),
                (1, 0, 1.0),
                "{}",
                r.id
            );
            assert!(r.stopped, "{}", r.id);
        }
    }
    misses
}

#[test]
fn gold_follows_every_sample_route() {
    assert!(gold_misses(&map2seq_sample()).is_empty());
    assert!(gold_misses(&touchdown_sample()).is_empty());
}

#[test]
fn gold_on_the_real_splits_misses_only_the_reference_rule_exceptions() {
    if !Path::new(REAL).exists() {
        eprintln!("note: {REAL} absent, real-split gold check skipped");
        return;
    }
    let splits = [
        (DatasetName::Map2seq, Scenario::Unseen, "dev"),
        (DatasetName::Map2seq, Scenario::Seen, "dev"),
        (DatasetName::Map2seq, Scenario::Seen, "test"),
        (DatasetName::Touchdown, Scenario::Unseen, "dev"),
    ];
    for (name, scenario, split) in splits {
        let ds = Dataset::load(Path::new(REAL), name, scenario, split).unwrap();
        assert_eq!(ds.instances.len(), 800);
        let misses = gold_misses(&ds);
        if name == DatasetName::Map2seq {
            assert!(misses.is_empty(), "{}: {misses:?}", ds.label());
            continue;
        }
        // Touchdown unseen dev, two exceptions:
        // - 6299 starts at a dead end (one out-edge): the teacher's forward is validated to
        //   stop, so the episode ends at the start, 36 links from the target.
        // - 11566 has a 66-panorama route: 65 moves do not fit in the 56 actions the cap allows.
        assert_eq!(
            misses,
            vec!["11566".to_string(), "6299".to_string()],
            "{}",
            ds.label()
        );
        let run = run_episodes(&ds, &mut GoldAgent, &quiet(64)).unwrap();
        let by_id = |id: &str| run.results.iter().find(|r| r.id == id).unwrap();
        let dead_end = by_id("6299");
        assert_eq!(
            ds.graph.out_degree(ds.instances[dead_end.episode].route[0]),
            1
        );
        assert_eq!(
            (
                dead_end.path.len(),
                dead_end.actions.len(),
                dead_end.stopped
            ),
            (1, 1, true)
        );
        let capped = by_id("11566");
        assert_eq!(ds.instances[capped.episode].route.len(), 66);
        assert_eq!(
            (capped.actions.len(), capped.stopped, capped.metrics.tc),
            (56, false, 0)
        );
        assert_eq!(run.aggregate.correct, 798);
    }
}

/// Writes each result as both an actions line and a path line and checks `eval` agrees with
/// the run and with itself.
fn check_actions_and_paths_score_alike(ds: &Dataset, agent_seed: Option<u64>) {
    let run = match agent_seed {
        Some(seed) => run_episodes(ds, &mut RandomAgent::new(seed), &quiet(7)).unwrap(),
        None => run_episodes(ds, &mut GoldAgent, &quiet(7)).unwrap(),
    };
    let lines: Vec<serde_json::Value> = run
        .results
        .iter()
        .map(|r| output::trajectory_line(ds, r))
        .collect();
    let as_actions: String = lines
        .iter()
        .map(|l| serde_json::json!({"id": l["id"], "actions": l["actions"]}).to_string() + "\n")
        .collect();
    let as_paths: String = lines
        .iter()
        .map(|l| serde_json::json!({"id": l["id"], "path": l["path"]}).to_string() + "\n")
        .collect();
    let a = evaluate_predictions(
        ds,
        &parse_predictions(ds, "actions.jsonl", &as_actions).unwrap(),
    )
    .unwrap();
    let p = evaluate_predictions(
        ds,
        &parse_predictions(ds, "paths.jsonl", &as_paths).unwrap(),
    )
    .unwrap();
    assert_eq!(a.len(), run.results.len());
    for ((ra, rp), r) in a.iter().zip(&p).zip(&run.results) {
        assert_eq!(ra.1, r.path, "replayed path of {}", r.id);
        assert_eq!(rp.1, r.path);
        assert_eq!(ra.2, r.metrics);
        assert_eq!(rp.2, r.metrics);
    }
}

#[test]
fn eval_of_actions_equals_eval_of_paths_on_the_sample() {
    for ds in [map2seq_sample(), touchdown_sample()] {
        check_actions_and_paths_score_alike(&ds, None);
        check_actions_and_paths_score_alike(&ds, Some(7));
    }
}

#[test]
fn eval_of_actions_equals_eval_of_paths_on_real_splits() {
    if !Path::new(REAL).exists() {
        eprintln!("note: {REAL} absent, real-split replay check skipped");
        return;
    }
    for name in [DatasetName::Map2seq, DatasetName::Touchdown] {
        let ds = Dataset::load(Path::new(REAL), name, Scenario::Unseen, "dev").unwrap();
        check_actions_and_paths_score_alike(&ds, Some(3));
    }
}

#[test]
fn random_agent_is_seeded_and_independent_of_batch_size() {
    let ds = map2seq_sample();
    let a = run_episodes(&ds, &mut RandomAgent::new(11), &quiet(1)).unwrap();
    let b = run_episodes(&ds, &mut RandomAgent::new(11), &quiet(64)).unwrap();
    let c = run_episodes(&ds, &mut RandomAgent::new(12), &quiet(64)).unwrap();
    let paths = |r: &navagent_gpu::nav::RunSummary| {
        r.results.iter().map(|e| e.path.clone()).collect::<Vec<_>>()
    };
    assert_eq!(paths(&a), paths(&b));
    assert_ne!(paths(&a), paths(&c));
    // A random walker rarely finds the target.
    assert!(a.aggregate.tc < 50.0, "{}", a.aggregate.tc);
}
