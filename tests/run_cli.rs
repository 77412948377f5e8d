//! `navagent-gpu run`: an interrupted run resumes from its trajectories file without redoing
//! finished episodes, and the resumed file scores like a run in one go.
use std::process::Command;

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_navagent-gpu"))
}

fn lines(path: &std::path::Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

#[test]
fn resume_runs_only_the_missing_episodes() {
    let dir = std::env::temp_dir().join(format!("navagent-resume-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let out = dir.join("traj.jsonl");
    let first = bin()
        .args([
            "run", "--agent", "random", "--seed", "3", "--limit", "4", "--quiet", "--out",
        ])
        .arg(&out)
        .output()
        .unwrap();
    assert!(
        first.status.success(),
        "{}",
        String::from_utf8_lossy(&first.stderr)
    );
    assert_eq!(lines(&out).len(), 4);
    let second = bin()
        .args([
            "run", "--agent", "random", "--seed", "3", "--limit", "9", "--quiet", "--resume",
            "--out",
        ])
        .arg(&out)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&second.stdout);
    assert!(
        second.status.success(),
        "{}",
        String::from_utf8_lossy(&second.stderr)
    );
    assert!(text.contains("4 episodes done, 5 to run"), "{text}");
    let resumed = lines(&out);
    assert_eq!(resumed.len(), 9);
    // The random agent's choices depend only on (seed, episode id position, step), so one run of
    // all nine gives the same trajectories as four plus five.
    let whole = dir.join("whole.jsonl");
    let again = bin()
        .args([
            "run", "--agent", "random", "--seed", "3", "--limit", "9", "--quiet", "--out",
        ])
        .arg(&whole)
        .output()
        .unwrap();
    assert!(again.status.success());
    let mut a: Vec<String> = resumed.iter().map(|v| v["id"].to_string()).collect();
    let mut b: Vec<String> = lines(&whole).iter().map(|v| v["id"].to_string()).collect();
    a.sort();
    b.sort();
    assert_eq!(a, b, "the resumed file covers the same episodes");
    let eval = bin()
        .args([
            "eval",
            "--dataset",
            "map2seq",
            "--scenario",
            "unseen",
            "--split",
            "dev",
            "--predictions",
        ])
        .arg(&out)
        .output()
        .unwrap();
    assert!(
        eval.status.success(),
        "{}",
        String::from_utf8_lossy(&eval.stderr)
    );
    assert!(String::from_utf8_lossy(&eval.stdout).contains("9 predictions"));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn resume_without_a_trajectories_file_is_a_clear_error() {
    let out = bin()
        .args(["run", "--agent", "gold", "--resume", "--quiet"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("--resume needs --out"), "{err}");
}

#[test]
fn the_kv_cache_is_sized_by_the_episodes_that_run_not_the_batch_size() {
    // The tiny LLaMA (bytes are tokens) makes this quick; its prompts pass the context at once,
    // so each episode stops early; what matters is the reservation the report prints.
    let tiny = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/tiny_llama");
    let out = bin()
        .args([
            "run",
            "--model",
            tiny,
            "--zero-shot",
            "--batch-size",
            "100",
            "--limit",
            "2",
            "--quiet",
        ])
        .output()
        .unwrap();
    let text =
        String::from_utf8_lossy(&out.stdout).to_string() + &String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{text}");
    assert!(
        text.contains("reserved for 2 episodes at once"),
        "want the KV cache for the 2 episodes of the run: {text}"
    );
}
