//! all-MiniLM-L6-v2 (real weights) against tests/fixtures/minilm_reference.json, made by
//! scripts/reference/bert_reference.py: a float64 numpy forward pass with its own WordPiece
//! tokenizer. Needs the weights that weights/fetch_minilm.sh puts in weights/cache/minilm/.
mod common;

use std::path::PathBuf;
use std::sync::{Arc, Mutex};

use common::*;
use navagent_gpu::gpu::Variant;
use navagent_gpu::model::bert::{BertEncoder, BertTokenizer};
use navagent_gpu::model::error::ModelError;

/// f32 on the device vs float64: six post-norm layers of width 384 keep token features within
/// ~2e-5 absolute of the reference; 1e-4 leaves room for other adapters' rounding.
const TOL_ABS: f64 = 1e-4;

fn model_dir() -> PathBuf {
    // Fetched on first use (weights/fetch_minilm.sh), as on a fresh clone.
    let dir = fetched("weights/cache/minilm/tokenizer.json", "fetch_minilm.sh")
        .parent()
        .map(PathBuf::from)
        .unwrap();
    for f in ["config.json", "model.safetensors", "tokenizer.json"] {
        assert!(
            dir.join(f).is_file(),
            "all-MiniLM-L6-v2 weights not found ({} is missing): run weights/fetch_minilm.sh first",
            dir.join(f).display()
        );
    }
    dir
}

fn encoder(variant: impl Into<Setup>) -> Arc<BertEncoder> {
    static ENCODERS: Mutex<Vec<(Setup, Arc<BertEncoder>)>> = Mutex::new(Vec::new());
    let variant = variant.into();
    let mut encoders = ENCODERS.lock().unwrap();
    if let Some((_, enc)) = encoders.iter().find(|(s, _)| *s == variant) {
        return enc.clone();
    }
    let enc = {
        let enc =
            BertEncoder::load(gpu_with(variant), &model_dir()).unwrap_or_else(|e| panic!("{e}"));
        Arc::new(enc)
    };
    encoders.push((variant, enc.clone()));
    enc
}

struct Case {
    text: String,
    ids: Vec<u32>,
    dims: usize,
    features_head: Vec<f64>,
    embedding: Vec<f64>,
}

fn cases() -> Vec<Case> {
    let path =
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/minilm_reference.json");
    let doc: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    assert!(doc.get("made_by").is_some(), "fixture has no made_by");
    doc["cases"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| Case {
            text: c["text"].as_str().unwrap().to_string(),
            ids: json_usize(c, "token_ids")
                .into_iter()
                .map(|v| v as u32)
                .collect(),
            dims: c["feature_dims"].as_u64().unwrap() as usize,
            features_head: json_f64(c, "token_features_head"),
            embedding: json_f64(c, "embedding"),
        })
        .collect()
}

#[track_caller]
fn assert_abs(what: &str, got: &[f32], want: &[f64], tol: f64) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    let (i, d) = got
        .iter()
        .zip(want)
        .map(|(&g, &w)| {
            if g.is_finite() {
                (g as f64 - w).abs()
            } else {
                f64::INFINITY
            }
        })
        .enumerate()
        .fold((0, 0.0), |acc, (i, d)| if d > acc.1 { (i, d) } else { acc });
    assert!(
        d <= tol,
        "{what}: element {i} got {} want {} (|diff| {d:.2e} > {tol:.0e})",
        got[i],
        want[i]
    );
}

/// The first `dims` columns of each row of [rows, hidden].
fn head(features: &[f32], hidden: usize, dims: usize) -> Vec<f32> {
    features
        .chunks(hidden)
        .flat_map(|r| r[..dims].to_vec())
        .collect()
}

#[test]
fn token_ids_equal_the_reference_wordpiece() {
    let tok = BertTokenizer::from_file(&model_dir().join("tokenizer.json")).unwrap();
    for c in cases() {
        assert_eq!(
            tok.encode(&c.text).unwrap(),
            c.ids,
            "token ids of {:?}",
            c.text
        );
    }
    // Numbers, symbols, accents, CJK and control characters (tokenizer-only fixture cases).
    let path =
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/minilm_reference.json");
    let doc: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    let extra = doc["tokenizer_cases"].as_array().expect("tokenizer_cases");
    assert!(extra.len() >= 5);
    for c in extra {
        let text = c["text"].as_str().unwrap();
        let want: Vec<u32> = json_usize(c, "token_ids")
            .into_iter()
            .map(|v| v as u32)
            .collect();
        assert_eq!(tok.encode(text).unwrap(), want, "token ids of {text:?}");
    }
}

#[test]
fn batched_features_and_embeddings_match_the_reference() {
    let cases = cases();
    let texts: Vec<&str> = cases.iter().map(|c| c.text.as_str()).collect();
    for variant in VARIANTS {
        let enc = encoder(variant);
        let h = enc.hidden_size();
        let out = enc.encode(&texts).unwrap_or_else(|e| panic!("{e}"));
        for (b, c) in cases.iter().enumerate() {
            let what = format!("{} {:?}", variant.name(), c.text);
            assert_eq!(out.token_ids[b], c.ids, "{what}");
            assert_eq!(out.token_features[b].len(), c.ids.len() * h, "{what}");
            assert_abs(
                &format!("{what} token features"),
                &head(&out.token_features[b], h, c.dims),
                &c.features_head,
                TOL_ABS,
            );
            assert_abs(
                &format!("{what} embedding"),
                &out.embeddings[b],
                &c.embedding,
                TOL_ABS,
            );
            assert_close(
                &format!("{what} embedding"),
                &out.embeddings[b],
                &c.embedding,
                1e-4,
            );
        }
    }
}

#[test]
fn a_batch_of_mixed_lengths_equals_one_at_a_time() {
    let cases = cases();
    let texts: Vec<&str> = cases.iter().map(|c| c.text.as_str()).collect();
    let enc = encoder(Variant::Register);
    let batched = enc.embed(&texts).unwrap();
    for (b, t) in texts.iter().enumerate() {
        let alone = enc.embed(&[t]).unwrap();
        // Padding keys are masked, not merely small: equal up to reduction-order rounding.
        assert_abs(
            &format!("{t:?} batched vs alone"),
            &batched[b],
            &to_f64(&alone[0]),
            2e-6,
        );
    }
    assert!(enc.embed(&[]).unwrap().is_empty());
}

#[test]
fn landmark_phrases_rank_sensibly() {
    // Not a fixture comparison: a sanity check that the embeddings carry meaning.
    let enc = encoder(Variant::Register);
    let e = enc
        .embed(&["a yellow taxi", "a yellow cab", "a green mailbox"])
        .unwrap();
    let dot = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| x * y).sum::<f32>();
    assert!((dot(&e[0], &e[0]) - 1.0).abs() < 1e-5);
    assert!(
        dot(&e[0], &e[1]) > dot(&e[0], &e[2]) + 0.2,
        "taxi/cab {} taxi/mailbox {}",
        dot(&e[0], &e[1]),
        dot(&e[0], &e[2])
    );
}

#[test]
fn a_phrase_longer_than_the_context_is_named() {
    let enc = encoder(Variant::Register);
    let long = "turn left at the light ".repeat(110); // 550 words + [CLS] + [SEP]
    let err = enc.embed(&["a bus", &long]).unwrap_err();
    let msg = err.to_string();
    assert!(
        matches!(&err, ModelError::PhraseTooLong { tokens: 552, max: 512, phrase } if phrase == &long),
        "{msg}"
    );
    assert!(
        msg.contains("turn left at the light") && msg.contains("552") && msg.contains("512"),
        "{msg}"
    );
    // Exactly max_position_embeddings tokens is fine.
    let fits = "light ".repeat(510);
    assert_eq!(enc.tokenize(&fits).unwrap().len(), 512);
    assert_eq!(enc.embed(&[&fits]).unwrap().len(), 1);
}

#[test]
fn embed_cli_prints_one_json_array_per_text() {
    let cases = cases();
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_navagent-gpu"))
        .arg("embed")
        .arg("--model")
        .arg(model_dir())
        .args([&cases[0].text, &cases[2].text])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "embed failed: {stderr}");
    let lines: Vec<Vec<f32>> = String::from_utf8(out.stdout)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{l:?}: {e}")))
        .collect();
    assert_eq!(lines.len(), 2);
    assert_abs("cli embedding 0", &lines[0], &cases[0].embedding, TOL_ABS);
    assert_abs("cli embedding 1", &lines[1], &cases[2].embedding, TOL_ABS);

    let long = "stop ".repeat(600);
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_navagent-gpu"))
        .args(["embed", "--model"])
        .arg(model_dir())
        .arg(&long)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && out.stdout.is_empty());
    assert!(
        stderr.contains("602 tokens") && stderr.contains("\"stop stop"),
        "{stderr}"
    );
}
