//! The LLaMA decoder on a tiny random-weight model in the Hugging Face layout
//! (tests/fixtures/tiny_llama, made by `python3 scripts/reference/llama_reference.py tiny`):
//! every logit against the float64 numpy reference, for a whole-prompt prefill, token-by-token
//! decode, a batch of sequences of different lengths, prefix embeddings and LoRA (unmerged and
//! merged).
mod common;

use std::path::{Path, PathBuf};
use std::sync::Arc;

use common::{assert_close, gpu_with, json_f64};
use navagent_gpu::gpu::{Gpu, Variant};
use navagent_gpu::model::llama::{Llama, LoadOptions, LogitRows, Prefix, SeqInput};

fn dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tiny_llama")
}

fn expected() -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(dir().join("expected.json")).unwrap()).unwrap()
}

fn tokens(e: &serde_json::Value, key: &str) -> Vec<u32> {
    e[key]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap() as u32)
        .collect()
}

fn gpu() -> Arc<Gpu> {
    gpu_with(Variant::Register)
}

fn load(opts: &LoadOptions) -> Llama {
    Llama::load(gpu(), &dir(), opts).unwrap_or_else(|e| panic!("{e}"))
}

// f32 arithmetic against f64 over two layers: relative Frobenius error ~1e-6 expected.
const TOL: f64 = 2e-5;

#[test]
fn prefill_matches_reference_every_logit() {
    let e = expected();
    let m = load(&LoadOptions::default());
    for name in ["a", "b"] {
        let toks = tokens(&e, &format!("tokens_{name}"));
        let mut cache = m.new_cache(1, 32).unwrap();
        let got = m
            .forward(&mut cache, &[SeqInput::tokens(&toks)], LogitRows::All, None)
            .unwrap();
        assert_close(
            &format!("prefill {name}"),
            &got[0],
            &json_f64(&e, &format!("logits_{name}")),
            TOL,
        );
        assert_eq!(cache.lens(), &[toks.len()]);
    }
}

/// Both cache placements: texel tensors (what CPU adapters get) and storage buffers.
const PLACEMENTS: [bool; 2] = [true, false];

#[test]
fn decode_token_by_token_matches_reference() {
    let m = load(&LoadOptions::default());
    for textures in PLACEMENTS {
        decode_token_by_token(&m, textures);
    }
}

fn decode_token_by_token(m: &Llama, textures: bool) {
    let e = expected();
    let toks = tokens(&e, "tokens_a");
    let want = json_f64(&e, "logits_a");
    let v = m.config.vocab;
    let mut cache = m.new_cache_with_textures(1, toks.len(), textures).unwrap();
    assert_eq!(cache.in_textures(), textures);
    // A prefill of 5, then one token per step.
    let first = m
        .forward(
            &mut cache,
            &[SeqInput::tokens(&toks[..5])],
            LogitRows::Last,
            None,
        )
        .unwrap();
    assert_close("prefill last row", &first[0], &want[4 * v..5 * v], TOL);
    for i in 5..toks.len() {
        let got = m
            .forward(
                &mut cache,
                &[SeqInput::tokens(&toks[i..i + 1])],
                LogitRows::Last,
                None,
            )
            .unwrap();
        assert_close(
            &format!("decode {i} (cache in textures: {textures})"),
            &got[0],
            &want[i * v..(i + 1) * v],
            TOL,
        );
    }
}

#[test]
fn batch_of_different_lengths_in_one_forward() {
    let m = load(&LoadOptions::default());
    for textures in PLACEMENTS {
        batch_of_different_lengths(&m, textures);
    }
}

fn batch_of_different_lengths(m: &Llama, textures: bool) {
    let e = expected();
    let (a, b) = (tokens(&e, "tokens_a"), tokens(&e, "tokens_b"));
    let (wa, wb) = (json_f64(&e, "logits_a"), json_f64(&e, "logits_b"));
    let v = m.config.vocab;
    let mut cache = m.new_cache_with_textures(3, 16, textures).unwrap();
    assert_eq!(cache.in_textures(), textures);
    // Sequence 1 sits the prefill out, then joins: three independent streams.
    let got = m
        .forward(
            &mut cache,
            &[
                SeqInput::tokens(&a[..7]),
                SeqInput::default(),
                SeqInput::tokens(&b[..3]),
            ],
            LogitRows::All,
            None,
        )
        .unwrap();
    assert_close(
        &format!("batched prefill a (cache in textures: {textures})"),
        &got[0],
        &wa[..7 * v],
        TOL,
    );
    assert!(got[1].is_empty());
    assert_close(
        &format!("batched prefill b (cache in textures: {textures})"),
        &got[2],
        &wb[..3 * v],
        TOL,
    );
    for step in 0..3 {
        let (ia, ib) = (7 + step, 3 + step);
        let inputs = [
            SeqInput::tokens(&a[ia..ia + 1]),
            SeqInput::tokens(&b[step..step + 1]),
            SeqInput::tokens(&b[ib..ib + 1]),
        ];
        let got = m
            .forward(&mut cache, &inputs, LogitRows::Last, None)
            .unwrap();
        assert_close(
            &format!("batched decode a (cache in textures: {textures})"),
            &got[0],
            &wa[ia * v..(ia + 1) * v],
            TOL,
        );
        assert_close(
            &format!("batched decode late b (cache in textures: {textures})"),
            &got[1],
            &wb[step * v..(step + 1) * v],
            TOL,
        );
        assert_close(
            &format!("batched decode b (cache in textures: {textures})"),
            &got[2],
            &wb[ib * v..(ib + 1) * v],
            TOL,
        );
    }
    assert_eq!(cache.lens(), &[10, 3, 6]);
}

#[test]
fn prefix_embeddings_replace_placeholder_rows() {
    let e = expected();
    let m = load(&LoadOptions::default());
    let a = tokens(&e, "tokens_a");
    let pre: Vec<f32> = json_f64(&e, "prefix_embeddings")
        .iter()
        .map(|&x| x as f32)
        .collect();
    let at = e["prefix_at"].as_u64().unwrap() as usize;
    let mut cache = m.new_cache(1, 32).unwrap();
    let input = SeqInput {
        tokens: &a,
        prefix: Some(Prefix {
            at,
            embeddings: &pre,
        }),
    };
    let got = m
        .forward(&mut cache, &[input], LogitRows::All, None)
        .unwrap();
    assert_close("prefix", &got[0], &json_f64(&e, "prefix_logits_a"), TOL);
}

#[test]
fn lora_unmerged_per_request_and_merged() {
    let e = expected();
    let opts = LoadOptions {
        adapters: vec![("nav".into(), dir().join("lora"))],
        merge_lora: false,
    };
    let m = load(&opts);
    assert_eq!(m.adapter_names(), ["nav"]);
    for name in ["a", "b"] {
        let toks = tokens(&e, &format!("tokens_{name}"));
        // Adapter chosen per request: the same model gives base and adapted logits.
        let mut cache = m.new_cache(1, 32).unwrap();
        let got = m
            .forward(
                &mut cache,
                &[SeqInput::tokens(&toks)],
                LogitRows::All,
                Some("nav"),
            )
            .unwrap();
        assert_close(
            &format!("lora {name}"),
            &got[0],
            &json_f64(&e, &format!("lora_logits_{name}")),
            TOL,
        );
        let mut cache = m.new_cache(1, 32).unwrap();
        let got = m
            .forward(&mut cache, &[SeqInput::tokens(&toks)], LogitRows::All, None)
            .unwrap();
        assert_close(
            &format!("base {name}"),
            &got[0],
            &json_f64(&e, &format!("logits_{name}")),
            TOL,
        );
    }
    let merged = load(&LoadOptions {
        merge_lora: true,
        ..opts
    });
    let toks = tokens(&e, "tokens_a");
    let mut cache = merged.new_cache(1, 32).unwrap();
    let got = merged
        .forward(&mut cache, &[SeqInput::tokens(&toks)], LogitRows::All, None)
        .unwrap();
    assert_close("merged lora", &got[0], &json_f64(&e, "lora_logits_a"), TOL);
    assert!(m
        .forward(
            &mut m.new_cache(1, 4).unwrap(),
            &[SeqInput::tokens(&toks[..1])],
            LogitRows::Last,
            Some("nope")
        )
        .is_err());
}

#[test]
fn scoring_and_greedy_generation_agree_with_the_reference() {
    let e = expected();
    let m = load(&LoadOptions::default());
    let a = tokens(&e, "tokens_a");
    let want = json_f64(&e, "logits_a");
    let v = m.config.vocab;
    let logp = |row: usize, tok: u32| {
        let r = &want[row * v..(row + 1) * v];
        let mx = r.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        r[tok as usize] - mx - r.iter().map(|x| (x - mx).exp()).sum::<f64>().ln()
    };
    // Candidates after a[..6]: a[6..9] (3 tokens), a[6..7], and a different first token.
    let prompt = &a[..6];
    let cands = vec![
        a[6..9].to_vec(),
        a[6..7].to_vec(),
        vec![(a[6] + 1) % 256, a[7]],
    ];
    let got = m.score_candidates(prompt, &cands, None).unwrap();
    let w0 = logp(5, a[6]) + logp(6, a[7]) + logp(7, a[8]);
    let w1 = logp(5, a[6]);
    assert!(
        (got[0] - w0).abs() < 1e-3,
        "candidate 0: {} vs {w0}",
        got[0]
    );
    assert!(
        (got[1] - w1).abs() < 1e-3,
        "candidate 1: {} vs {w1}",
        got[1]
    );
    assert!(got[2].is_finite() && got[2] < 0.0);
    // Greedy: the first generated token is the reference's argmax after the prompt.
    let g = m
        .generate(
            prompt,
            &navagent_gpu::model::llama::GenerateOptions {
                max_tokens: 1,
                ..Default::default()
            },
        )
        .unwrap();
    let row = &want[5 * v..6 * v];
    let best = (0..v).max_by(|&i, &j| row[i].total_cmp(&row[j])).unwrap() as u32;
    assert_eq!(g.tokens, vec![best]);
}

#[test]
fn tokenizer_json_round_trip() {
    let m = load(&LoadOptions::default());
    let tok = m
        .tokenizer
        .as_ref()
        .expect("tokenizer.json is in the fixture");
    let ids = tok.encode("Turn left at 5th Ave.").unwrap();
    assert_eq!(
        ids,
        "Turn left at 5th Ave."
            .bytes()
            .map(|b| b as u32)
            .collect::<Vec<_>>()
    );
    assert_eq!(tok.decode(&ids).unwrap(), "Turn left at 5th Ave.");
}
