//! The shipped decision adapter (weights/navagent-lora, weights/README.md): `run` with no
//! arguments uses it, walking exactly as the same adapter named with --lora does; --zero-shot
//! runs the base model, walking exactly as the model named without an adapter does; and the
//! adapter ends every episode with its own stop, as it did when it was measured.
mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

use common::cli::{ok, scratch};

fn model() -> PathBuf {
    common::fetched(
        "weights/cache/SmolLM2-135M-Instruct-Q4_1.gguf",
        "fetch_smollm2.sh",
    )
}

fn shipped() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("weights/navagent-lora")
}

struct Run {
    /// (instance id, actions) per episode, in the file's order.
    actions: Vec<(String, Vec<String>)>,
    stderr: String,
}

/// `run` on the embedded sample's default episodes with `extra` flags.
fn run(dir: &Path, name: &str, extra: &[&str]) -> Run {
    let out = dir.join(format!("{name}.jsonl"));
    let o = Command::new(env!("CARGO_BIN_EXE_navagent-gpu"))
        .env_remove("NAVAGENT_DATA_DIR")
        .arg("run")
        .args(extra)
        .arg("--quiet")
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    ok(&o);
    let actions = std::fs::read_to_string(&out)
        .unwrap()
        .lines()
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).unwrap();
            let id = v["id"].to_string();
            let acts = v["actions"].as_array().unwrap().iter();
            (id, acts.map(|a| a.as_str().unwrap().to_string()).collect())
        })
        .collect();
    Run {
        actions,
        stderr: String::from_utf8_lossy(&o.stderr).into_owned(),
    }
}

#[test]
fn the_default_run_uses_the_shipped_adapter_and_zero_shot_the_base_model() {
    assert!(
        shipped().join("adapter_model.safetensors").exists(),
        "weights/navagent-lora is part of the checkout"
    );
    let dir = scratch("shipped-decisions");
    let gguf = model();
    let gguf = gguf.to_str().unwrap();
    let default = run(&dir, "default", &[]);
    assert!(
        default.stderr.contains("decisions: LoRA adapter")
            && default.stderr.contains("weights/navagent-lora"),
        "{}",
        default.stderr
    );
    assert_eq!(
        default.actions.len(),
        8,
        "the embedded default's 8 episodes"
    );
    let named = run(
        &dir,
        "named",
        &["--model", gguf, "--lora", shipped().to_str().unwrap()],
    );
    assert_eq!(
        default.actions, named.actions,
        "default = the shipped adapter"
    );

    let zero = run(&dir, "zero-shot", &["--zero-shot"]);
    assert!(
        !zero.stderr.contains("decisions: LoRA adapter"),
        "{}",
        zero.stderr
    );
    let base = run(&dir, "base", &["--model", gguf]);
    assert_eq!(zero.actions, base.actions, "--zero-shot = the base model");
    assert_ne!(
        default.actions, zero.actions,
        "the adapter changes decisions"
    );

    // What the adapter learned (weights/README.md): to end each episode with its own stop,
    // which it did in all 150 held-out episodes it was measured on (the base model in 32).
    for (id, actions) in &default.actions {
        assert!(
            actions.last().is_some_and(|a| a == "stop") && actions.len() < 55,
            "episode {id} did not end in the adapter's stop: {actions:?}"
        );
    }
}
