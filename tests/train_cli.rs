//! `navagent-gpu train` killed with SIGKILL mid-run and continued with `--resume` ends exactly
//! where an uninterrupted run ends: the same loss rows in log.csv and the same adapter bytes
//! (the tiny LLaMA on real Map2seq seen episodes, so it takes seconds).
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

const DATA: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../shared/data");

fn train(out: &Path, resume: bool) -> Command {
    let tiny = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/tiny_llama");
    let mut c = Command::new(env!("CARGO_BIN_EXE_navagent-gpu"));
    c.args([
        "train",
        "--data-dir",
        DATA,
        "--model",
        tiny,
        "--limit",
        "4",
        "--train-layers",
        "1",
        "--epochs",
        "2",
        "--batch-size",
        "1",
        "--lr",
        "1e-2",
        "--warmup",
        "1",
        "--max-context",
        "2048",
        "--checkpoint-every",
        "1",
        "--quiet",
        "--out",
    ])
    .arg(out);
    if resume {
        c.arg("--resume");
    }
    c
}

/// log.csv without the timing columns (tokens/s and elapsed differ run to run).
fn loss_rows(out: &Path) -> Vec<String> {
    std::fs::read_to_string(out.join("log.csv"))
        .unwrap()
        .lines()
        .skip(1)
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            [&f[..6], &f[8..]].concat().join(",")
        })
        .collect()
}

fn adapter(out: &Path) -> Vec<u8> {
    std::fs::read(out.join("lora/adapter_model.safetensors")).unwrap()
}

/// Start a run in `out` and SIGKILL it once log.csv has `rows` rows (before it ends).
fn kill_after_rows(out: &Path, rows: usize) {
    let mut child = train(out, false)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    loop {
        let done_rows = std::fs::read_to_string(out.join("log.csv"))
            .map(|t| t.lines().count().saturating_sub(1))
            .unwrap_or(0);
        if done_rows >= rows {
            break;
        }
        assert!(
            child.try_wait().unwrap().is_none(),
            "the run ended before it was killed"
        );
        assert!(
            t0.elapsed() < Duration::from_secs(600),
            "no progress in log.csv"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    child.kill().unwrap(); // SIGKILL on Unix
    child.wait().unwrap();
    assert!(
        !out.join("lora").exists(),
        "killed before the end: no final adapter yet"
    );
}

/// A scratch folder `base` with an uninterrupted run in `base/whole` and the path for the
/// interrupted one, `base/killed`; None (the test skips) without the public splits.
fn uninterrupted_run(name: &str) -> Option<(PathBuf, PathBuf, PathBuf)> {
    if !Path::new(DATA).join("map2seq_seen").exists() {
        // The public splits live beside the repository (../shared/data); without them there
        // is nothing to train on, and train_run.rs's leakage test reports the same.
        eprintln!("skipping: {DATA} is not present");
        return None;
    }
    let base = std::env::temp_dir().join(format!("{name}-{}", std::process::id()));
    let (whole, killed) = (base.join("whole"), base.join("killed"));
    let done = train(&whole, false).output().unwrap();
    assert!(
        done.status.success(),
        "{}",
        String::from_utf8_lossy(&done.stderr)
    );
    Some((base, whole, killed))
}

#[test]
fn a_killed_training_run_resumes_to_the_uninterrupted_result() {
    let Some((base, whole, killed)) = uninterrupted_run("train-kill") else {
        return;
    };
    let want_rows = loss_rows(&whole);
    assert_eq!(want_rows.len(), 8, "4 examples, batch 1, 2 epochs");

    kill_after_rows(&killed, 3);

    let resumed = train(&killed, true).output().unwrap();
    assert!(
        resumed.status.success(),
        "{}",
        String::from_utf8_lossy(&resumed.stderr)
    );
    assert_eq!(loss_rows(&killed), want_rows, "the resumed log differs");
    assert_eq!(
        adapter(&killed),
        adapter(&whole),
        "the resumed adapter differs"
    );
    std::fs::remove_dir_all(&base).ok();
}

/// Killed while a checkpoint replaced the previous one (the old folder moved aside, the new
/// one not yet in place): `--resume` takes the previous checkpoint and still ends where an
/// uninterrupted run ends.
#[test]
fn a_run_killed_between_the_checkpoint_renames_resumes_from_the_previous_one() {
    let Some((base, whole, killed)) = uninterrupted_run("train-swap") else {
        return;
    };
    kill_after_rows(&killed, 3);
    // The moment inside the swap: no checkpoint/, the previous one as checkpoint.old and a
    // half-written checkpoint.partial.
    let (checkpoint, old) = (killed.join("checkpoint"), killed.join("checkpoint.old"));
    if checkpoint.join("state.json").is_file() {
        std::fs::remove_dir_all(&old).ok();
        std::fs::rename(&checkpoint, &old).unwrap();
    }
    assert!(old.join("state.json").is_file(), "a checkpoint was written");
    std::fs::create_dir_all(killed.join("checkpoint.partial")).unwrap();
    std::fs::write(killed.join("checkpoint.partial/state.json"), "{\"step\": 9").unwrap();

    let resumed = train(&killed, true).output().unwrap();
    assert!(
        resumed.status.success(),
        "{}",
        String::from_utf8_lossy(&resumed.stderr)
    );
    assert_eq!(
        loss_rows(&killed),
        loss_rows(&whole),
        "the resumed log differs"
    );
    assert_eq!(
        adapter(&killed),
        adapter(&whole),
        "the resumed adapter differs"
    );
    assert!(
        !killed.join("checkpoint.old").exists(),
        "the previous checkpoint is cleaned up"
    );
    std::fs::remove_dir_all(&base).ok();
}
