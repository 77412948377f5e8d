//! `run --panoramas`: a panorama that cannot be loaded either stops the run naming the file
//! (default) or, with `--missing-panorama blind`, runs that step without vision and says so in
//! the report: never silently scored as if it had been seen. Uses the tiny LLaMA fixture for
//! decisions and the real recognizer models (weights/fetch_efficientnet.sh, fetch_minilm.sh).
mod common;

use std::process::Command;

fn run_with_panoramas(extra: &[&str]) -> std::process::Output {
    let root = env!("CARGO_MANIFEST_DIR");
    // Fetched on first use, as on a fresh clone.
    common::fetch_recognizer_weights();
    let dir = std::env::temp_dir().join(format!(
        "navagent-vision-{}-{}",
        std::process::id(),
        extra.len()
    ));
    let panos = dir.join("panoramas");
    std::fs::create_dir_all(&panos).unwrap();
    // A VELMA-format landmark file for the first sample instance (Map2seq id 6918); its first
    // observation is at the route's second panorama, after Map2seq's automatic forward.
    let marks = dir.join("landmarks.json");
    std::fs::write(
        &marks,
        r#"{"model": "test", "prompt_template": "", "max_tokens": 0, "instances": {"6918": {"id": 6918, "instructions_id": 11913, "instructions": "", "unfiltered": ["a bus", "a mailbox"]}}}"#,
    )
    .unwrap();
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_navagent-gpu"));
    cmd.current_dir(root)
        .args([
            "run",
            "--limit",
            "1",
            "--batch",
            "1",
            "--quiet",
            "--max-context",
            "2048",
        ])
        .arg("--model")
        .arg(format!("{root}/tests/fixtures/tiny_llama"))
        .arg("--panoramas")
        .arg(&panos)
        .arg("--landmarks")
        .arg(&marks)
        .arg("--out")
        .arg(dir.join("traj.jsonl"))
        .arg("--plot")
        .arg(dir.join("plot.png"))
        .args(extra);
    let out = cmd.output().unwrap();
    std::fs::remove_dir_all(&dir).ok();
    out
}

#[test]
fn a_missing_panorama_stops_the_run_naming_the_file() {
    let out = run_with_panoramas(&[]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("panorama 3uea79Ynb01VFrYFHvcT0w"), "{err}");
    assert!(
        err.contains("3uea79Ynb01VFrYFHvcT0w.jpg") && err.contains("--missing-panorama blind"),
        "{err}"
    );
}

#[test]
fn blind_mode_runs_without_vision_and_reports_every_blind_step() {
    let out = run_with_panoramas(&["--missing-panorama", "blind"]);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{text}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let steps: usize = text
        .lines()
        .find_map(|l| {
            l.split(" steps in ")
                .next()?
                .rsplit(' ')
                .next()?
                .parse()
                .ok()
        })
        .expect("a steps line");
    assert!(steps > 0);
    assert!(
        text.contains(&format!(
            "steps observed without vision (unusable panoramas): {steps}"
        )),
        "every one of the {steps} steps had no panorama: {text}"
    );
}
