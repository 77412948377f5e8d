//! `navagent-gpu report`: where it writes by default, and its errors for a file from a split
//! the loaded data does not hold or a file with nothing in it.
use std::process::{Command, Output};

fn report(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_navagent-gpu"))
        .env_remove("NAVAGENT_DATA_DIR")
        .arg("report")
        .args(args)
        .output()
        .unwrap()
}

#[test]
fn report_writes_beside_the_trajectories_and_explains_bad_input() {
    let dir = std::env::temp_dir().join(format!("navagent-report-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let sample = navagent_gpu::nav::sample::map2seq_sample();
    let inst = &sample.instances[2];
    let path: Vec<&str> = inst.route.iter().map(|&p| sample.graph.panoid(p)).collect();
    let file = dir.join("shard0.jsonl");
    std::fs::write(
        &file,
        format!("{}\n", serde_json::json!({"id": inst.id, "path": path})),
    )
    .unwrap();
    let out = report(&["--trajectories", file.to_str().unwrap()]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let page = std::fs::read_to_string(dir.join("shard0.report.html")).expect("beside the file");
    assert!(page.contains(&format!("\"id\":\"{}\"", inst.id)) && page.contains("\"success\""));

    // An id of the full split (not in the embedded sample): the error says to give --data-dir.
    std::fs::write(&file, "{\"id\": \"3997\", \"actions\": [\"stop\"]}\n").unwrap();
    let out = report(&["--trajectories", file.to_str().unwrap()]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(err.contains("3997") && err.contains("--data-dir"), "{err}");

    std::fs::write(&file, "\n").unwrap();
    let out = report(&["--trajectories", file.to_str().unwrap()]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("no trajectories"),
        "{err}"
    );
    std::fs::remove_dir_all(&dir).ok();
}
