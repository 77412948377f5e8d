//! `eval` scores only what an agent could have walked (issue 18, item 3): a predicted path
//! must start at the instance's start and follow the graph's links one step at a time, and
//! every action word must be an action; both are refused naming the instance and the
//! position. `--lenient` reads unknown words as forward, as VELMA's agent does, and says so.
use std::process::Command;

use navagent_gpu::nav::predictions::{evaluate_predictions, parse_predictions, ParseOptions};
use navagent_gpu::nav::sample::map2seq_sample;
use navagent_gpu::nav::{Dataset, NavError};

fn route_ids(ds: &Dataset, episode: usize) -> Vec<String> {
    ds.instances[episode]
        .route
        .iter()
        .map(|&p| ds.graph.panoid(p).to_string())
        .collect()
}

fn path_line(id: &str, path: &[String]) -> String {
    serde_json::json!({"id": id, "path": path}).to_string() + "\n"
}

#[test]
fn a_path_that_jumps_from_start_to_goal_is_refused() {
    let ds = map2seq_sample();
    let inst = &ds.instances[0];
    let route = route_ids(&ds, 0);
    assert!(
        route.len() > 2,
        "the first sample route has more than two panoramas"
    );
    let jump = vec![route[0].clone(), route.last().unwrap().clone()];
    let e = parse_predictions(&ds, "p.jsonl", &path_line(&inst.id, &jump))
        .expect_err("[start, goal] is not a walkable path");
    let msg = e.to_string();
    assert!(matches!(e, NavError::Malformed { line: 1, .. }), "{msg}");
    assert!(msg.contains(&format!("instance {}", inst.id)), "{msg}");
    assert!(msg.contains("path[1]"), "{msg}");
    assert!(
        msg.contains(&route[0]) && msg.contains(route.last().unwrap()),
        "{msg}"
    );

    // A gap in the middle: the gold route with one panorama left out.
    let mut gap = route.clone();
    gap.remove(2);
    let e = parse_predictions(&ds, "p.jsonl", &path_line(&inst.id, &gap))
        .expect_err("a path with a gap is not walkable");
    assert!(e.to_string().contains("path[2]"), "{e}");

    // The gold route itself is walkable and scores TC 1.
    let ok = parse_predictions(&ds, "p.jsonl", &path_line(&inst.id, &route)).unwrap();
    let scored = evaluate_predictions(&ds, &ok).unwrap();
    assert_eq!(scored[0].2.tc, 1);
}

#[test]
fn a_path_that_does_not_start_at_the_start_is_refused() {
    let ds = map2seq_sample();
    let inst = &ds.instances[0];
    let route = route_ids(&ds, 0);
    // Only the goal: one panorama, no step to check, but not where the episode starts.
    let e = parse_predictions(
        &ds,
        "p.jsonl",
        &path_line(&inst.id, &[route.last().unwrap().clone()]),
    )
    .expect_err("a path that starts at the goal was never walked");
    let msg = e.to_string();
    assert!(msg.contains(&format!("instance {}", inst.id)), "{msg}");
    assert!(msg.contains("path[0]"), "{msg}");
    assert!(msg.contains(&route[0]), "{msg}");
}

#[test]
fn an_unknown_action_word_is_refused_unless_lenient() {
    let ds = map2seq_sample();
    let id = &ds.instances[0].id;
    let text = serde_json::json!({"id": id, "actions": ["forward", "Turn Left", "fly", "stop"]})
        .to_string()
        + "\n";
    let e = parse_predictions(&ds, "p.jsonl", &text).expect_err("\"fly\" is no action");
    let msg = e.to_string();
    assert!(matches!(e, NavError::Malformed { line: 1, .. }), "{msg}");
    assert!(msg.contains(&format!("instance {id}")), "{msg}");
    assert!(
        msg.contains("actions[2]") && msg.contains("\"fly\""),
        "{msg}"
    );
    assert!(
        msg.contains("--lenient"),
        "the error names the way out: {msg}"
    );

    let lenient = ParseOptions { lenient: true };
    let preds =
        navagent_gpu::nav::predictions::parse_predictions_with(&ds, "p.jsonl", &text, lenient)
            .unwrap();
    assert_eq!(preds[0].unknown_actions, 1);
    let forward = serde_json::json!({"id": id, "actions": ["forward", "left", "forward", "stop"]})
        .to_string()
        + "\n";
    let same = parse_predictions(&ds, "p.jsonl", &forward).unwrap();
    assert_eq!(
        preds[0].prediction, same[0].prediction,
        "fly read as forward"
    );
    assert_eq!(same[0].unknown_actions, 0);
}

fn eval_cli(predictions: &str, extra: &[&str]) -> std::process::Output {
    let dir = std::env::temp_dir().join(format!("navagent-eval-gaming-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join(format!("p{}.jsonl", extra.len()));
    std::fs::write(&file, predictions).unwrap();
    Command::new(env!("CARGO_BIN_EXE_navagent-gpu"))
        .arg("eval")
        .arg("--predictions")
        .arg(&file)
        .args(extra)
        .output()
        .unwrap()
}

#[test]
fn eval_cli_refuses_and_lenient_says_what_it_mapped() {
    let ds = map2seq_sample();
    let id = &ds.instances[0].id;
    let text = serde_json::json!({"id": id, "actions": ["forward", "fly", "stop"]}).to_string();
    let out = eval_cli(&text, &[]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "strict eval must fail: {stderr}");
    assert_eq!(
        out.status.code(),
        Some(1),
        "an error, not a panic: {stderr}"
    );
    assert!(stderr.contains("actions[1]") && stderr.contains(&format!("instance {id}")));

    let out = eval_cli(&text, &["--lenient"]);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        stdout.contains("--lenient: 1 unknown action word in 1 prediction read as forward"),
        "{stdout}"
    );
}
