//! `navagent-gpu generate` on the tiny HF fixture, and the sampler: greedy is deterministic,
//! a seed fixes a sampled continuation, top-k 1 is greedy, top-p keeps the nucleus.
mod common;

use std::path::Path;
use std::process::Command;

use navagent_gpu::model::llama::sampling::argmax;
use navagent_gpu::model::llama::{Sampler, Sampling};

fn generate(args: &[&str]) -> (String, String) {
    let model = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tiny_llama");
    let out = Command::new(env!("CARGO_BIN_EXE_navagent-gpu"))
        .arg("generate")
        .arg("--model")
        .arg(&model)
        .args(["--prompt", "Turn left at the bakery", "--max-tokens", "6"])
        .args(args)
        .output()
        .unwrap();
    let (stdout, stderr) = (
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    );
    assert!(out.status.success(), "generate failed: {stderr}");
    (stdout, stderr)
}

#[test]
fn cli_greedy_is_deterministic_and_reports_speed() {
    let (a, err) = generate(&["--temperature", "0"]);
    let (b, _) = generate(&["--temperature", "0"]);
    assert_eq!(a, b);
    assert!(
        err.contains("prefill") && err.contains("decode") && err.contains("tokens/s"),
        "{err}"
    );
    let (s1, _) = generate(&["--temperature", "1.5", "--seed", "7"]);
    let (s2, _) = generate(&["--temperature", "1.5", "--seed", "7"]);
    assert_eq!(s1, s2, "the same seed gives the same text");
}

#[test]
fn sampler_modes() {
    let logits: Vec<f32> = (0..50).map(|i| ((i * 37) % 50) as f32 / 10.0).collect();
    let best = argmax(&logits);
    let mut greedy = Sampler::new(Sampling::default());
    assert_eq!(greedy.sample(&logits), best);
    let mut top1 = Sampler::new(Sampling {
        temperature: 1.0,
        top_k: 1,
        ..Default::default()
    });
    assert_eq!(top1.sample(&logits), best);
    // top-p 0.5 at temperature 1: only tokens of the smallest set reaching 50% appear.
    let mut probs: Vec<(f64, usize)> = {
        let mx = logits.iter().cloned().fold(f32::MIN, f32::max) as f64;
        let e: Vec<f64> = logits.iter().map(|&l| (l as f64 - mx).exp()).collect();
        let s: f64 = e.iter().sum();
        e.iter().enumerate().map(|(i, p)| (p / s, i)).collect()
    };
    probs.sort_by(|a, b| b.0.total_cmp(&a.0));
    let mut cum = 0.0;
    let nucleus: Vec<usize> = probs
        .iter()
        .take_while(|(p, _)| {
            let keep = cum < 0.5;
            cum += p;
            keep
        })
        .map(|&(_, i)| i)
        .collect();
    let mut s = Sampler::new(Sampling {
        temperature: 1.0,
        top_p: 0.5,
        seed: 3,
        ..Default::default()
    });
    let mut seen = std::collections::BTreeSet::new();
    for _ in 0..300 {
        let t = s.sample(&logits) as usize;
        assert!(
            nucleus.contains(&t),
            "token {t} outside the nucleus {nucleus:?}"
        );
        seen.insert(t);
    }
    assert!(seen.len() > 1, "sampling at temperature 1 should vary");
}
