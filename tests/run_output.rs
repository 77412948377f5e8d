//! `navagent-gpu run` loses no finished work (issue 18, item 2): each episode is appended and
//! flushed as it ends (a SIGKILL leaves them for --resume), a write cut off by a full disk (a
//! file-size limit here) never damages lines already saved, an unwritable --out stops the run
//! before the first episode, a resume with another --limit says so, and kept lines are copied
//! byte for byte. The gold and random agents need no model or adapter.
mod common;

use common::cli::{err, ok, scratch};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant};

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_navagent-gpu"))
}

fn run(args: &[&str], out: &Path) -> Output {
    bin()
        .arg("run")
        .args(args)
        .arg("--quiet")
        .arg("--out")
        .arg(out)
        .output()
        .unwrap()
}

fn read(p: &Path) -> String {
    std::fs::read_to_string(p).unwrap()
}

/// `run` under a file-size limit of `kib` KiB with SIGXFSZ ignored, so a write past it fails
/// like a full disk (EFBIG) after writing what fits.
fn run_with_file_limit(kib: u64, args: &[&str], out: &Path) -> Output {
    Command::new("bash")
        .arg("-c")
        .arg(format!("ulimit -f {kib}; trap '' XFSZ; exec \"$0\" \"$@\""))
        .arg(env!("CARGO_BIN_EXE_navagent-gpu"))
        .arg("run")
        .args(args)
        .arg("--quiet")
        .arg("--out")
        .arg(out)
        .output()
        .unwrap()
}

/// A data dir holding the sample's Map2seq graph and its 30 instances `copies` times over (ids
/// made unique): a random-agent run long enough to be killed in the middle.
fn big_split(dir: &Path, copies: usize) -> PathBuf {
    let sample = Path::new(env!("CARGO_MANIFEST_DIR")).join("data/sample/map2seq_unseen");
    let root = dir.join("data");
    let ds = root.join("map2seq_unseen");
    std::fs::create_dir_all(ds.join("graph")).unwrap();
    std::fs::create_dir_all(ds.join("data")).unwrap();
    for f in ["nodes.txt", "links.txt"] {
        std::fs::copy(sample.join("graph").join(f), ds.join("graph").join(f)).unwrap();
    }
    let mut text = String::new();
    for c in 0..copies {
        for l in read(&sample.join("data/dev.json"))
            .lines()
            .filter(|l| !l.trim().is_empty())
        {
            let mut v: serde_json::Value = serde_json::from_str(l).unwrap();
            v["id"] = format!("copy{c}-{}", v["id"]).into();
            text.push_str(&v.to_string());
            text.push('\n');
        }
    }
    std::fs::write(ds.join("data/dev.json"), text).unwrap();
    root
}

#[test]
fn a_killed_run_leaves_its_finished_episodes_and_resumes_to_the_same_file() {
    let dir = scratch("kill");
    let data = big_split(&dir, 100);
    let data = data.to_str().unwrap();
    let args = [
        "--data-dir",
        data,
        "--agent",
        "random",
        "--seed",
        "5",
        "--batch-size",
        "8",
    ];
    let whole = dir.join("whole.jsonl");
    ok(&run(&args, &whole));
    let total = read(&whole).lines().count();
    assert_eq!(total, 3000);

    let out = dir.join("killed.jsonl");
    let mut child = bin()
        .arg("run")
        .args(args)
        .args(["--quiet", "--out"])
        .arg(&out)
        .stdout(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let started = Instant::now();
    let saved_while_running = loop {
        let lines = std::fs::read_to_string(&out).map_or(0, |t| t.matches('\n').count());
        if lines >= 20 {
            break true;
        }
        if child.try_wait().unwrap().is_some() || started.elapsed() > Duration::from_secs(120) {
            break false;
        }
        std::thread::sleep(Duration::from_millis(2));
    };
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();
    assert!(
        saved_while_running,
        "no finished episode reached {} while the run was going",
        out.display()
    );
    let saved = read(&out);
    let complete = saved.matches('\n').count();
    assert!(
        complete < total,
        "the run ended before the kill; make the split larger"
    );
    let whole_text = read(&whole);
    let whole_lines: std::collections::HashSet<&str> = whole_text.lines().collect();
    for l in saved.lines().take(complete) {
        assert!(
            whole_lines.contains(l),
            "a saved line differs from the whole run's: {l}"
        );
    }

    let text = ok(&run(&[&args[..], &["--resume"]].concat(), &out));
    assert!(
        text.contains(&format!("{complete} episodes done")),
        "{text}"
    );
    assert_eq!(
        read(&out),
        read(&whole),
        "resumed file differs from the uninterrupted run's"
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_write_cut_off_by_a_full_disk_damages_no_saved_line() {
    let dir = scratch("fsize");
    let whole = dir.join("whole.jsonl");
    ok(&run(&["--agent", "gold"], &whole));
    let whole_text = read(&whole);
    assert_eq!(whole_text.lines().count(), 30);

    // 20 episodes saved, then a resume to 30 that runs out of room half way.
    let out = dir.join("traj.jsonl");
    ok(&run(&["--agent", "gold", "--limit", "20"], &out));
    let twenty = read(&out);
    assert_eq!(twenty.lines().count(), 20);
    let room_kib = (twenty.len() as u64 + (whole_text.len() - twenty.len()) as u64 / 2) / 1024;
    let cut = run_with_file_limit(room_kib, &["--agent", "gold", "--resume"], &out);
    let e = err(&cut);
    assert!(
        e.contains(out.to_str().unwrap()),
        "the error names the file: {e}"
    );
    let after = read(&out);
    assert!(
        after.starts_with(&twenty),
        "the 20 saved lines were damaged:\n{after}"
    );
    let whole_lines: std::collections::HashSet<&str> = whole_text.lines().collect();
    let complete = after.matches('\n').count();
    assert!(complete > 20 && complete < 30, "{complete} lines");
    for l in after.lines().take(complete) {
        assert!(whole_lines.contains(l), "{l}");
    }

    // A fresh run cut off the same way keeps its whole lines; then a resume finishes.
    let fresh = dir.join("fresh.jsonl");
    err(&run_with_file_limit(8, &["--agent", "gold"], &fresh));
    let partial = read(&fresh);
    assert!(
        !partial.ends_with('\n'),
        "the cut-off write leaves a torn last line"
    );
    let text = ok(&run(&["--agent", "gold", "--resume"], &fresh));
    assert!(text.contains("is dropped"), "{text}");
    assert_eq!(read(&fresh), whole_text);
    ok(&run(&["--agent", "gold", "--resume"], &out));
    assert_eq!(read(&out), whole_text);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn an_unwritable_out_stops_the_run_before_the_first_episode() {
    let dir = scratch("unwritable");
    let file = dir.join("a-file");
    std::fs::write(&file, "not a folder\n").unwrap();
    for out in [file.join("traj.jsonl"), dir.clone()] {
        let o = run(&["--agent", "gold"], &out);
        let e = err(&o);
        assert!(e.contains(out.to_str().unwrap()), "{e}");
        assert!(
            e.contains("--out") || e.contains("file name"),
            "the fix is named: {e}"
        );
        let stdout = String::from_utf8_lossy(&o.stdout);
        assert!(
            !stdout.contains("steps in"),
            "episodes ran first:\n{stdout}"
        );
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn resume_with_another_limit_explains_the_limit() {
    let dir = scratch("limit");
    let out = dir.join("traj.jsonl");
    ok(&run(&["--agent", "gold", "--limit", "9"], &out));
    let before = read(&out);
    let e = err(&run(&["--agent", "gold", "--limit", "4", "--resume"], &out));
    assert!(e.contains("--limit 4"), "{e}");
    assert!(e.contains("--limit 9 or more"), "{e}");
    assert!(!e.contains("is not in the split"), "{e}");
    assert_eq!(read(&out), before, "the file is left as it was");
    // A larger limit resumes.
    let text = ok(&run(
        &["--agent", "gold", "--limit", "12", "--resume"],
        &out,
    ));
    assert!(text.contains("9 episodes done, 3 to run"), "{text}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn resume_copies_kept_lines_byte_for_byte() {
    let dir = scratch("bytes");
    let out = dir.join("traj.jsonl");
    ok(&run(
        &["--agent", "random", "--seed", "1", "--limit", "4"],
        &out,
    ));
    // A kept line as another tool might have written it: other key order, spaces, an extra
    // field, a number written as 1.0.
    let lines: Vec<String> = read(&out).lines().map(String::from).collect();
    let v: serde_json::Value = serde_json::from_str(&lines[1]).unwrap();
    let edited = format!(
        "{{ \"stopped\": {},  \"actions\": {}, \"id\": {}, \"note\": \"hand-edited\", \"tc\": {}.0 }}",
        v["stopped"], v["actions"], v["id"], v["tc"]
    );
    let text = format!("{}\n{edited}\n{}\n{}\n", lines[0], lines[2], lines[3]);
    std::fs::write(&out, &text).unwrap();
    ok(&run(
        &[
            "--agent", "random", "--seed", "1", "--limit", "7", "--resume",
        ],
        &out,
    ));
    let after = read(&out);
    assert_eq!(after.lines().count(), 7);
    for kept in text.lines() {
        assert!(
            after.lines().any(|l| l == kept),
            "kept line changed:\n{kept}\nnow:\n{after}"
        );
    }
    std::fs::remove_dir_all(&dir).ok();
}
