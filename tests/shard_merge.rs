//! `run --shard K/N` and `merge` (issue 16): the gold and random agents in 3 shards merge to
//! the unsharded run's file record for record (and byte for byte), with the same metrics; the
//! partition composes with --limit, --resume and any batch size; merge refuses duplicate or
//! missing ids, missing shards and parts of other runs, naming them, and writes nothing then.
//! No model or adapter is needed.
mod common;

use common::cli::{err, ok, scratch};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn bin() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_navagent-gpu"));
    c.env_remove("NAVAGENT_DATA_DIR");
    c
}

fn run(args: &[&str], out: &Path) -> Output {
    bin()
        .arg("run")
        .args(args)
        .args(["--quiet", "--out"])
        .arg(out)
        .output()
        .unwrap()
}

fn merge(parts: &[&Path], out: &Path, extra: &[&str]) -> Output {
    bin()
        .arg("merge")
        .arg("--out")
        .arg(out)
        .args(extra)
        .args(parts)
        .output()
        .unwrap()
}

fn read(p: &Path) -> String {
    std::fs::read_to_string(p).unwrap()
}

fn ids(p: &Path) -> Vec<String> {
    read(p)
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()["id"].to_string())
        .collect()
}

/// The metric table (the last two lines) of `eval` or `merge` output.
fn table(stdout: &str) -> String {
    let lines: Vec<&str> = stdout.lines().collect();
    lines[lines.len() - 2..].join("\n")
}

/// Three shards at different batch sizes, merged in scrambled order, against one run.
fn shards_merge_to_the_whole(dir: &Path, agent: &[&str], limit: &[&str]) {
    let tag = format!("{}{}", agent.join(""), limit.join("")).replace('-', "");
    let base: Vec<&str> = [agent, limit].concat();
    let whole = dir.join(format!("{tag}-whole.jsonl"));
    let whole_metrics = dir.join(format!("{tag}-whole-metrics.json"));
    ok(&run(
        &[
            &base[..],
            &["--metrics-out", whole_metrics.to_str().unwrap()],
        ]
        .concat(),
        &whole,
    ));
    let sample = navagent_gpu::nav::sample::map2seq_sample();
    let parts: Vec<PathBuf> = (0..3)
        .map(|k| dir.join(format!("{tag}-{k}.jsonl")))
        .collect();
    for (k, part) in parts.iter().enumerate() {
        let shard = format!("{k}/3");
        let batch = ["1", "64", "5"][k];
        ok(&run(
            &[&base[..], &["--shard", &shard, "--batch-size", batch]].concat(),
            part,
        ));
        for id in ids(part) {
            let position = sample
                .instances
                .iter()
                .position(|i| i.id == id.trim_matches('"'))
                .unwrap();
            assert_eq!(position % 3, k, "{id} is not in shard {shard}");
        }
    }
    let merged = dir.join(format!("{tag}-merged.jsonl"));
    let merged_metrics = dir.join(format!("{tag}-merged-metrics.json"));
    let printed = ok(&merge(
        &[&parts[2], &parts[0], &parts[1]],
        &merged,
        &["--metrics-out", merged_metrics.to_str().unwrap()],
    ));
    assert_eq!(
        read(&merged),
        read(&whole),
        "{tag}: merged file differs from the whole run"
    );
    let json = |p: &Path| serde_json::from_str::<serde_json::Value>(&read(p)).unwrap();
    assert_eq!(
        json(&merged_metrics),
        json(&whole_metrics),
        "{tag}: metrics differ"
    );
    let eval = ok(&bin()
        .args(["eval", "--predictions"])
        .arg(&whole)
        .output()
        .unwrap());
    assert_eq!(
        table(&printed),
        table(&eval),
        "{tag}: merge prints eval's metrics"
    );
    assert!(
        printed.contains(&format!("{} predictions", ids(&whole).len())),
        "{printed}"
    );
}

#[test]
fn gold_and_random_in_three_shards_merge_to_the_unsharded_run() {
    let dir = scratch("shard-merge");
    shards_merge_to_the_whole(&dir, &["--agent", "gold"], &[]);
    shards_merge_to_the_whole(&dir, &["--agent", "random", "--seed", "7"], &[]);
    shards_merge_to_the_whole(
        &dir,
        &["--agent", "random", "--seed", "7"],
        &["--limit", "20"],
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_shard_resumes_with_a_larger_limit_to_the_same_file() {
    let dir = scratch("shard-resume");
    let direct = dir.join("direct.jsonl");
    ok(&run(
        &[
            "--agent", "random", "--seed", "2", "--limit", "20", "--shard", "1/3",
        ],
        &direct,
    ));
    let resumed = dir.join("resumed.jsonl");
    ok(&run(
        &[
            "--agent", "random", "--seed", "2", "--limit", "10", "--shard", "1/3",
        ],
        &resumed,
    ));
    assert_eq!(ids(&resumed).len(), 3);
    let text = ok(&run(
        &[
            "--agent", "random", "--seed", "2", "--limit", "20", "--shard", "1/3", "--resume",
        ],
        &resumed,
    ));
    assert!(text.contains("3 episodes done, 4 to run"), "{text}");
    assert_eq!(read(&resumed), read(&direct));
    // Another shard, or another seed, is refused with both named.
    let e = err(&run(
        &[
            "--agent", "random", "--seed", "2", "--shard", "2/3", "--resume",
        ],
        &resumed,
    ));
    assert!(e.contains("--shard 2/3 vs --shard 1/3"), "{e}");
    let e = err(&run(
        &[
            "--agent", "random", "--seed", "3", "--shard", "1/3", "--resume",
        ],
        &resumed,
    ));
    assert!(
        e.contains("agent configuration") && e.contains("\"seed\":3"),
        "{e}"
    );
    assert_eq!(
        read(&resumed),
        read(&direct),
        "a refused resume leaves the file"
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_malformed_shard_is_refused_with_the_form_to_use() {
    for bad in ["3/3", "1", "a/b", "0/0", "-1/2"] {
        let dir = scratch("shard-bad");
        let e = err(&run(
            &["--agent", "gold", &format!("--shard={bad}")],
            &dir.join("x.jsonl"),
        ));
        assert!(e.contains("K/N"), "{bad}: {e}");
    }
}

/// Shards 0..3 of a gold run over the sample, in `dir`.
fn gold_shards(dir: &Path, extra: &[&str]) -> Vec<PathBuf> {
    (0..3)
        .map(|k| {
            let p = dir.join(format!("gold-{k}.jsonl"));
            let shard = format!("{k}/3");
            ok(&run(
                &[&["--agent", "gold", "--shard", &shard], extra].concat(),
                &p,
            ));
            p
        })
        .collect()
}

/// `merge` fails with a message holding every `needle`, and writes neither file.
fn refused(parts: &[&Path], out: &Path, needles: &[&str]) {
    let e = err(&merge(parts, out, &[]));
    for n in needles {
        assert!(e.contains(n), "expected {n:?} in: {e}");
    }
    assert!(!out.exists(), "{} was written", out.display());
    let meta = PathBuf::from(format!("{}.meta.json", out.display()));
    assert!(!meta.exists(), "{} was written", meta.display());
}

#[test]
fn merge_refuses_duplicates_missing_ids_missing_shards_and_mixed_runs() {
    let dir = scratch("shard-refuse");
    let p = gold_shards(&dir, &[]);
    let out = dir.join("merged.jsonl");
    let s = |p: &PathBuf| p.to_str().unwrap().to_string();

    // A duplicate id: shard 0's first line copied into shard 1.
    let dup = dir.join("dup-1.jsonl");
    let first = read(&p[0]).lines().next().unwrap().to_string();
    std::fs::write(&dup, format!("{}{first}\n", read(&p[1]))).unwrap();
    std::fs::copy(
        dir.join("gold-1.jsonl.meta.json"),
        dir.join("dup-1.jsonl.meta.json"),
    )
    .unwrap();
    let id = serde_json::from_str::<serde_json::Value>(&first).unwrap()["id"].to_string();
    refused(
        &[&p[0], &dup, &p[2]],
        &out,
        &["appears twice", id.trim_matches('"'), &s(&p[0]), &s(&dup)],
    );

    // A missing id: a shard whose run was cut short (its last line gone).
    let short = dir.join("short-2.jsonl");
    let text = read(&p[2]);
    let lines: Vec<&str> = text.lines().collect();
    let (kept, lost) = lines.split_at(lines.len() - 1);
    std::fs::write(&short, format!("{}\n", kept.join("\n"))).unwrap();
    std::fs::copy(
        dir.join("gold-2.jsonl.meta.json"),
        dir.join("short-2.jsonl.meta.json"),
    )
    .unwrap();
    let lost_id = serde_json::from_str::<serde_json::Value>(lost[0]).unwrap()["id"].to_string();
    refused(
        &[&p[0], &p[1], &short],
        &out,
        &[
            "1 instances",
            "no trajectory",
            lost_id.trim_matches('"'),
            "shard 2/3",
            "--resume",
        ],
    );

    // A missing shard, and the same shard twice.
    refused(&[&p[0], &p[2]], &out, &["shard 1/3 is missing"]);
    refused(&[&p[0], &p[1], &p[1], &p[2]], &out, &["both shard 1/3"]);

    // Mixed splits: a Touchdown shard among Map2seq ones.
    let td = dir.join("td-2.jsonl");
    ok(&run(
        &[
            "--agent",
            "gold",
            "--dataset",
            "touchdown",
            "--shard",
            "2/3",
        ],
        &td,
    ));
    refused(
        &[&p[0], &p[1], &td],
        &out,
        &["does not belong", "dataset", "touchdown"],
    );

    // Mixed configurations: another agent, another --limit, another shard count.
    let rnd = dir.join("random-1.jsonl");
    ok(&run(&["--agent", "random", "--shard", "1/3"], &rnd));
    refused(
        &[&p[0], &rnd, &p[2]],
        &out,
        &["does not belong", "agent configuration"],
    );
    let lim = dir.join("limit-1.jsonl");
    ok(&run(
        &["--agent", "gold", "--shard", "1/3", "--limit", "12"],
        &lim,
    ));
    refused(&[&p[0], &lim, &p[2]], &out, &["does not belong", "--limit"]);
    let four = dir.join("four-1.jsonl");
    ok(&run(&["--agent", "gold", "--shard", "1/4"], &four));
    refused(&[&p[0], &four, &p[2]], &out, &["does not belong", "1/4"]);

    // A part without its record, an unsharded part, and --out among the parts.
    let bare = dir.join("bare.jsonl");
    std::fs::copy(&p[1], &bare).unwrap();
    refused(
        &[&p[0], &bare, &p[2]],
        &out,
        &["bare.jsonl.meta.json", "--resume"],
    );
    let whole = dir.join("whole.jsonl");
    ok(&run(&["--agent", "gold"], &whole));
    refused(&[&p[0], &whole, &p[2]], &out, &["without --shard"]);
    let e = err(&merge(&[&p[0], &p[1], &p[2]], &p[1], &[]));
    assert!(e.contains("also one of the parts"), "{e}");

    // And the intact parts still merge.
    ok(&merge(&[&p[0], &p[1], &p[2]], &out, &[]));
    assert_eq!(read(&out), read(&whole));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn the_weights_digest_is_sha256() {
    use navagent_gpu::nav::shard::{digest_paths, sha256_hex};
    assert_eq!(
        sha256_hex(b""),
        "e3b0c44298fc1c149afbf4c8996fb92427ae41e4649b934ca495991b7852b855"
    );
    assert_eq!(
        sha256_hex(b"abc"),
        "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
    );
    // Lengths around the 55/56/64-byte padding edges, against sha256sum where it exists.
    let dir = scratch("shard-sha");
    for n in [55usize, 56, 63, 64, 65, 1000] {
        let bytes: Vec<u8> = (0..n).map(|i| (i * 7 + 3) as u8).collect();
        let f = dir.join(format!("b{n}"));
        std::fs::write(&f, &bytes).unwrap();
        if let Ok(o) = Command::new("sha256sum").arg(&f).output() {
            let want = String::from_utf8_lossy(&o.stdout)
                .split_whitespace()
                .next()
                .unwrap()
                .to_string();
            assert_eq!(sha256_hex(&bytes), want, "{n} bytes");
        }
    }
    // A folder's digest covers its files' names and bytes.
    let a = digest_paths(&[&dir]).unwrap();
    std::fs::write(dir.join("b55"), b"changed").unwrap();
    assert_ne!(digest_paths(&[&dir]).unwrap(), a);
    std::fs::remove_dir_all(&dir).ok();
}
