//! A NavAgent run records every decision in its trajectories lines (the observation shown, the
//! action chosen, the most likely next tokens): one record per action, probabilities that are
//! a distribution's top, and a choice that is VELMA's reading of the most likely token. With
//! the tiny LLaMA (bytes are tokens), so it runs in seconds.
use std::process::Command;

use navagent_gpu::agent::choice::velma_action;
use navagent_gpu::nav::Action;

#[test]
fn a_navagent_run_records_each_decision_and_its_report_shows_them() {
    let dir = std::env::temp_dir().join(format!("navagent-decisions-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let out = dir.join("trajectories.jsonl");
    let tiny = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/tiny_llama");
    let run = Command::new(env!("CARGO_BIN_EXE_navagent-gpu"))
        .env_remove("NAVAGENT_DATA_DIR")
        .args([
            "run",
            "--model",
            tiny,
            "--zero-shot",
            "--limit",
            "2",
            "--quiet",
        ])
        .args(["--max-context", "2048", "--out"])
        .arg(&out)
        .arg("--plot")
        .arg(dir.join("episode.png"))
        .output()
        .unwrap();
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let text = std::fs::read_to_string(&out).unwrap();
    let lines: Vec<serde_json::Value> = text
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 2);
    for line in &lines {
        let actions = line["actions"].as_array().unwrap();
        let decisions = line["decisions"]
            .as_array()
            .expect("a NavAgent line has decisions");
        assert_eq!(
            decisions.len(),
            actions.len(),
            "one record per action: {line}"
        );
        for (k, (d, taken)) in decisions.iter().zip(actions).enumerate() {
            assert_eq!(d["step"], k);
            let chosen = Action::parse(d["chosen"].as_str().unwrap());
            let taken = Action::parse(taken.as_str().unwrap());
            // The environment keeps the choice, or validation turns it into forward (left or
            // right on a plain street) or stop (at a dead end).
            assert!(
                chosen == taken
                    || (taken == Action::Forward && matches!(chosen, Action::Left | Action::Right))
                    || taken == Action::Stop,
                "step {k}: chose {chosen:?}, took {taken:?}"
            );
            let top = d["top"].as_array().unwrap();
            assert_eq!(top.len(), 5);
            let p: Vec<f64> = top.iter().map(|t| t[1].as_f64().unwrap()).collect();
            assert!(p.iter().all(|&x| x > 0.0 && x <= 1.0), "{p:?}");
            assert!(
                p.windows(2).all(|w| w[0] >= w[1]),
                "most likely first: {p:?}"
            );
            assert!(p.iter().sum::<f64>() <= 1.0 + 1e-3, "{p:?}");
            // VELMA's rule reads the most likely token as a word (no action reads as forward).
            assert_eq!(
                velma_action(top[0][0].as_str().unwrap()),
                chosen,
                "step {k}"
            );
            for o in d["observation"].as_array().unwrap() {
                assert!(!o.as_str().unwrap().is_empty());
            }
        }
    }
    // The report beside it carries the records.
    let page = std::fs::read_to_string(dir.join("report.html")).unwrap();
    assert!(
        page.contains("\"decisions\":[{\"chosen\""),
        "the report embeds the records"
    );
    std::fs::remove_dir_all(&dir).ok();
}
