//! `navagent-gpu landmarks --shard K/N` (issue 16): each shard extracts only its instances
//! (positions K modulo N after --limit, as `run --shard`), and on a shared cache an unsharded
//! run afterwards writes the whole file from the cache, equal to the shards' union.
mod common;

use std::path::{Path, PathBuf};

use navagent_gpu::agent::landmarks::LandmarkFile;

fn landmarks(model: &Path, cache: &Path, out: &Path, extra: &[&str]) -> String {
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_navagent-gpu"))
        .args([
            "landmarks",
            "--limit",
            "3",
            "--max-tokens",
            "16",
            "--quiet",
            "--model",
        ])
        .arg(model)
        .arg("--out")
        .arg(out)
        .arg("--cache-dir")
        .arg(cache)
        .args(extra)
        .env_remove("NAVAGENT_DATA_DIR")
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout).into_owned();
    assert!(
        o.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    stdout
}

#[test]
fn shards_extract_their_instances_and_fill_one_cache() {
    let model = common::fetched(
        "weights/cache/SmolLM2-135M-Instruct-Q4_1.gguf",
        "fetch_smollm2.sh",
    );
    let dir: PathBuf =
        std::env::temp_dir().join(format!("navagent-landmarks-shard-{}", std::process::id()));
    std::fs::remove_dir_all(&dir).ok();
    std::fs::create_dir_all(&dir).unwrap();
    let cache = dir.join("cache");
    let sample = navagent_gpu::nav::sample::map2seq_sample();
    let mut union = std::collections::BTreeMap::new();
    for k in 0..2 {
        let out = dir.join(format!("shard-{k}.json"));
        let printed = landmarks(&model, &cache, &out, &["--shard", &format!("{k}/2")]);
        // Of the first 3 instances, shard 0/2 holds positions 0 and 2, shard 1/2 position 1.
        let positions: Vec<usize> = (k..3).step_by(2).collect();
        let n = positions.len();
        assert!(
            printed.contains(&format!("{n} instructions (0 from the cache)")),
            "{printed}"
        );
        let f = LandmarkFile::read(&out).unwrap();
        let mut want: Vec<&str> = positions
            .iter()
            .map(|&p| sample.instances[p].id.as_str())
            .collect();
        want.sort();
        let got: Vec<&str> = f.instances.keys().map(String::as_str).collect();
        assert_eq!(got, want, "shard {k}/2 holds positions {positions:?}");
        union.extend(f.instances);
    }
    let whole = dir.join("whole.json");
    let printed = landmarks(&model, &cache, &whole, &[]);
    assert!(
        printed.contains("3 instructions (3 from the cache)"),
        "{printed}"
    );
    assert_eq!(LandmarkFile::read(&whole).unwrap().instances, union);
    std::fs::remove_dir_all(&dir).ok();
}
