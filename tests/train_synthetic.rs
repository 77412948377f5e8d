//! `navagent-gpu train --synthetic N` on the tiny LLaMA: the synthetic episodes are written
//! once to the cache folder, trained on next to the real ones and counted apart in
//! OUT/data.txt, and a second run reads the same file instead of writing it.
use std::path::Path;
use std::process::Command;

const DATA: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../shared/data");

fn train(out: &Path, cache: &Path) -> std::process::Output {
    let tiny = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/tiny_llama");
    Command::new(env!("CARGO_BIN_EXE_navagent-gpu"))
        .args([
            "train",
            "--data-dir",
            DATA,
            "--model",
            tiny,
            "--limit",
            "1",
            "--synthetic",
            "2",
            "--synthetic-seed",
            "5",
            "--train-layers",
            "1",
            "--epochs",
            "1",
            "--batch-size",
            "1",
            "--lr",
            "1e-2",
            "--warmup",
            "1",
            "--max-context",
            "2048",
            "--quiet",
            "--out",
        ])
        .arg(out)
        .arg("--synthetic-cache")
        .arg(cache)
        .output()
        .unwrap()
}

#[test]
fn train_takes_synthetic_episodes_and_reuses_their_file() {
    if !Path::new(DATA).join("map2seq_seen").exists() {
        eprintln!("skipping: {DATA} is not present");
        return;
    }
    let base = std::env::temp_dir().join(format!("train-synthetic-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&base);
    let cache = base.join("cache");
    let first = train(&base.join("a"), &cache);
    assert!(
        first.status.success(),
        "{}",
        String::from_utf8_lossy(&first.stderr)
    );
    let data = std::fs::read_to_string(base.join("a/data.txt")).unwrap();
    assert!(
        data.contains("training on 3 sequences: 1 real, 2 synthetic"),
        "{data}"
    );
    assert!(
        data.contains("2 synthetic episodes (seed 5) written to"),
        "{data}"
    );
    // One optimizer step per sequence (batch 1, one epoch), each with a finite loss.
    let log = std::fs::read_to_string(base.join("a/log.csv")).unwrap();
    let losses: Vec<f64> = log
        .lines()
        .skip(1)
        .map(|l| l.split(',').nth(2).unwrap().parse().unwrap())
        .collect();
    assert_eq!(losses.len(), 3, "{log}");
    assert!(
        losses.iter().all(|l| l.is_finite() && *l > 0.0),
        "{losses:?}"
    );
    let files: Vec<_> = std::fs::read_dir(&cache)
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    assert_eq!(files.len(), 1, "{files:?}");
    let bytes = std::fs::read(&files[0]).unwrap();
    assert_eq!(String::from_utf8_lossy(&bytes).lines().count(), 2);

    let second = train(&base.join("b"), &cache);
    assert!(
        second.status.success(),
        "{}",
        String::from_utf8_lossy(&second.stderr)
    );
    let data = std::fs::read_to_string(base.join("b/data.txt")).unwrap();
    assert!(data.contains("read from"), "{data}");
    assert_eq!(std::fs::read(&files[0]).unwrap(), bytes);
    // The same data and seed: the same loss curve.
    assert_eq!(
        std::fs::read_to_string(base.join("b/log.csv"))
            .unwrap()
            .lines()
            .count(),
        4
    );
    let again: Vec<f64> = std::fs::read_to_string(base.join("b/log.csv"))
        .unwrap()
        .lines()
        .skip(1)
        .map(|l| l.split(',').nth(2).unwrap().parse().unwrap())
        .collect();
    assert_eq!(again, losses);
    std::fs::remove_dir_all(&base).ok();
}

#[test]
fn synth_writes_a_split_file_and_keeps_an_existing_one() {
    if !Path::new(DATA).join("map2seq_seen").exists() {
        eprintln!("skipping: {DATA} is not present");
        return;
    }
    let dir = std::env::temp_dir().join(format!("synth-cli-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let out = dir.join("s.jsonl");
    let synth = |extra: &[&str]| {
        Command::new(env!("CARGO_BIN_EXE_navagent-gpu"))
            .args(["synth", "--data-dir", DATA, "--seed", "2", "--out"])
            .arg(&out)
            .args(extra)
            .output()
            .unwrap()
    };
    let made = synth(&["--count", "4"]);
    assert!(
        made.status.success(),
        "{}",
        String::from_utf8_lossy(&made.stderr)
    );
    let stdout = String::from_utf8_lossy(&made.stdout);
    assert!(stdout.contains("synthetic: 4 routes"), "{stdout}");
    assert!(
        stdout.contains("real (leak-free map2seq_seen dev+test): 1172 routes"),
        "{stdout}"
    );
    let text = std::fs::read_to_string(&out).unwrap();
    let first: serde_json::Value = serde_json::from_str(text.lines().next().unwrap()).unwrap();
    assert_eq!(first["id"], "synthetic-2-0");
    assert!(first["start_heading"].is_i64(), "{first}");
    // An existing file is kept unless --force; --count 0 is refused.
    let again = synth(&["--count", "3"]);
    assert!(!again.status.success());
    assert!(String::from_utf8_lossy(&again.stderr).contains("--force"));
    assert_eq!(std::fs::read_to_string(&out).unwrap(), text);
    let none = synth(&["--count", "0", "--force"]);
    assert!(String::from_utf8_lossy(&none.stderr).contains("--count 0"));
    std::fs::remove_dir_all(&dir).ok();
}
