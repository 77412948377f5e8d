//! The shipped decision adapter (weights/navagent-lora) means to PEFT what it means to the
//! engine. scripts/reference/peft_adapter_reference.py (float64 numpy) turns the GGUF weights
//! back into the Hugging Face checkpoint (q/k rows un-permuted, half-split RoPE) and applies the
//! adapter as PEFT's LoRA layer does; tests/fixtures/navagent_lora_peft.json holds its logits.
//! The engine runs the GGUF layout with the adapter's q/k rows permuted on load, so an adapter
//! saved (or read) in the wrong row order fails here though the engine alone would not notice.
mod common;

use std::path::Path;

use common::{fetched, fixture_doc, gpu_with, json_f64, json_usize};
use navagent_gpu::gpu::Variant;
use navagent_gpu::model::llama::{GenerateOptions, Llama, LoadOptions, LogitRows, SeqInput};

/// f32 on the device against float64 over 30 layers: 3e-5 on lavapipe, with room left for other
/// adapters' summation orders. The adapter moves the top logits by up to 12.5 (the fixture says),
/// and the same adapter with B's q/k rows in the other order would move them by 5.4 more.
const LOGIT_TOL: f64 = 0.01;

fn ids(fx: &serde_json::Value, key: &str) -> Vec<u32> {
    json_usize(fx, key).into_iter().map(|t| t as u32).collect()
}

/// (token, logit) pairs of the reference's top entries.
fn top(v: &serde_json::Value) -> Vec<(usize, f64)> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|p| (p[0].as_u64().unwrap() as usize, p[1].as_f64().unwrap()))
        .collect()
}

fn argmax(v: &[f32]) -> usize {
    (0..v.len()).max_by(|&a, &b| v[a].total_cmp(&v[b])).unwrap()
}

/// The largest difference over the reference's top entries, each within the tolerance.
fn assert_top_logits(what: &str, got: &[f32], want: &[(usize, f64)]) -> f64 {
    let mut worst = 0f64;
    for &(token, logit) in want {
        let diff = (got[token] as f64 - logit).abs();
        assert!(
            diff < LOGIT_TOL,
            "{what}: token {token} logit {} against the reference's {logit} (diff {diff})",
            got[token]
        );
        worst = worst.max(diff);
    }
    assert_eq!(argmax(got), want[0].0, "{what}: the top token");
    worst
}

#[test]
fn shipped_adapter_gives_the_logits_peft_would() {
    let fx = fixture_doc("navagent_lora_peft.json");
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join(fx["adapter"].as_str().unwrap());
    let gguf = fetched(
        "weights/cache/SmolLM2-135M-Instruct-Q4_1.gguf",
        "fetch_smollm2.sh",
    );
    let m = Llama::load(
        gpu_with(Variant::Register),
        &gguf,
        &LoadOptions {
            adapters: vec![("nav".into(), dir)],
            merge_lora: false,
        },
    )
    .unwrap_or_else(|e| panic!("{e}"));
    let prompt = ids(&fx, "prompt_ids");
    // The engine's tokenizer lays the prompt out as the reference's BPE does.
    assert_eq!(
        m.tokenizer
            .as_ref()
            .unwrap()
            .encode_piece(fx["prompt"].as_str().unwrap())
            .unwrap(),
        prompt
    );
    let change = fx["adapter_max_logit_change"].as_f64().unwrap();
    assert!(
        change > 20.0 * LOGIT_TOL,
        "the adapter barely moves the logits ({change})"
    );

    for (adapter, key) in [(None, "base_top"), (Some("nav"), "adapted_top")] {
        let mut cache = m.new_cache(1, prompt.len()).unwrap();
        let got = m
            .forward(
                &mut cache,
                &[SeqInput::tokens(&prompt)],
                LogitRows::Last,
                adapter,
            )
            .unwrap();
        let worst = assert_top_logits(key, &got[0], &top(&fx[key]));
        eprintln!("{key}: largest difference from the reference {worst:.2e}");
    }

    // The adapter's greedy continuation (every step's top-2 margin is well over the tolerance).
    let want = ids(&fx, "adapted_continuation");
    let margins = json_f64(&fx, "continuation_margins");
    assert!(margins.iter().all(|&x| x > 4.0 * LOGIT_TOL), "{margins:?}");
    let out = m
        .generate(
            &prompt,
            &GenerateOptions {
                max_tokens: want.len(),
                stop: vec![u32::MAX],
                adapter: Some("nav".into()),
                ..Default::default()
            },
        )
        .unwrap();
    assert_eq!(out.tokens, want, "greedy continuation with the adapter");
}
