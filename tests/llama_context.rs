//! The model's context length is enforced before any work (issue 18, item 1): a prompt plus
//! the tokens asked for beyond `context_length` (`max_position_embeddings`) is refused with
//! both lengths named, and no cache is made longer than the context. `generate --max-tokens
//! 1000000` used to size its KV cache for a million tokens (killed at 24 GB on SmolLM2).
mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use common::gpu_with;
use navagent_gpu::gpu::Variant;
use navagent_gpu::model::llama::{GenerateOptions, Llama, LoadOptions};

fn dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tiny_llama")
}

/// The tiny LLaMA with its context cut to `context` tokens (its file says 2048).
fn tiny(context: usize) -> Llama {
    let mut m = Llama::load(gpu_with(Variant::Register), &dir(), &LoadOptions::default())
        .unwrap_or_else(|e| panic!("{e}"));
    m.config.max_positions = context;
    m
}

fn opts(max_tokens: usize) -> GenerateOptions {
    GenerateOptions {
        max_tokens,
        // Token 2 is eos; stop on a token the tiny model never emits so lengths are exact.
        stop: vec![u32::MAX],
        ..Default::default()
    }
}

#[test]
fn prompt_plus_max_tokens_beyond_the_context_is_refused() {
    let m = tiny(16);
    let prompt: Vec<u32> = (10..20).collect();
    let e = m
        .generate(&prompt, &opts(7))
        .expect_err("10 + 7 tokens do not fit a context of 16");
    let msg = e.to_string();
    assert!(
        msg.contains("10") && msg.contains('7') && msg.contains("16"),
        "names both lengths and the context: {msg}"
    );
    assert!(msg.contains("at most 6"), "says what fits: {msg}");
    // Exactly the context fits.
    let g = m.generate(&prompt, &opts(6)).unwrap();
    assert_eq!(g.tokens.len(), 6);
}

#[test]
fn a_prompt_longer_than_the_context_is_refused() {
    let m = tiny(16);
    let prompt: Vec<u32> = (10..27).collect();
    let e = m
        .generate(&prompt, &opts(1))
        .expect_err("a 17-token prompt does not fit a context of 16");
    let msg = e.to_string();
    assert!(msg.contains("17") && msg.contains("16"), "{msg}");
    let e = m
        .score_candidates(&prompt, &[vec![3]], None)
        .expect_err("scoring beyond the context is refused too");
    assert!(e.to_string().contains("16"), "{e}");
}

#[test]
fn no_cache_is_longer_than_the_context() {
    let m = tiny(16);
    let e = m
        .new_cache(1, 17)
        .err()
        .expect("a 17-row cache for a 16-token context");
    let msg = e.to_string();
    assert!(msg.contains("17") && msg.contains("16"), "{msg}");
    assert!(m.new_cache(2, 16).is_ok());
}

#[test]
fn generate_cli_refuses_a_million_tokens_at_once() {
    let mut child = Command::new(env!("CARGO_BIN_EXE_navagent-gpu"))
        .args(["generate", "--model"])
        .arg(dir())
        .args(["--prompt", "hello", "--max-tokens", "1000000"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        if t0.elapsed() > Duration::from_secs(120) {
            child.kill().unwrap();
            child.wait().unwrap();
            panic!("generate --max-tokens 1000000 was still running after 120 s");
        }
        std::thread::sleep(Duration::from_millis(100));
    };
    let out = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(status.code(), Some(1), "an error, not a run: {stderr}");
    assert!(
        stderr.contains("--max-tokens 1000000") && stderr.contains("2048"),
        "names the flag, its value and the context: {stderr}"
    );
}
