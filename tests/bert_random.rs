//! A tiny BERT with seeded random weights (written as a safetensors file with the `bert.`
//! prefix a `BertFor*` checkpoint has) against an f64 forward pass written here from the
//! Hugging Face BertModel definition; plus the loader's error cases. Needs no downloaded
//! weights. Sizes are odd on purpose (head_dim 5, intermediate 36) so no vec4 path hides a bug.
mod common;

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use common::*;
use navagent_gpu::gpu::kernels::erf_f64;
use navagent_gpu::gpu::Variant;
use navagent_gpu::model::bert::{BertConfig, BertModel, BertWeights};
use navagent_gpu::model::error::ModelError;

const VOCAB: usize = 41;
const HIDDEN: usize = 20;
const HEADS: usize = 4;
const INTER: usize = 36;
const LAYERS: usize = 2;
const MAX_POS: usize = 16;
const TYPES: usize = 2;
const EPS: f64 = 1e-12;

/// f32 through two layers of width 20: ~1e-6 relative; LayerNorm keeps values O(1).
const TOL: f64 = 2e-5;

fn config_json() -> String {
    format!(
        r#"{{"architectures": ["BertModel"], "model_type": "bert", "vocab_size": {VOCAB},
            "hidden_size": {HIDDEN}, "num_hidden_layers": {LAYERS}, "num_attention_heads": {HEADS},
            "intermediate_size": {INTER}, "max_position_embeddings": {MAX_POS},
            "type_vocab_size": {TYPES}, "layer_norm_eps": 1e-12, "hidden_act": "gelu"}}"#
    )
}

/// Every tensor of the tiny model, keyed by its BertModel name (no prefix). LayerNorm weights
/// sit near 1 so the layers do not wash out.
fn random_tensors(seed: u64) -> Vec<(String, Vec<usize>, Vec<f32>)> {
    let mut out = Vec::new();
    let mut s = seed;
    let mut add = |name: String, shape: Vec<usize>, around_one: bool| {
        s += 1;
        let n: usize = shape.iter().product();
        let mut v = random(s, n);
        if around_one {
            v.iter_mut().for_each(|x| *x = 1.0 + 0.2 * *x);
        }
        out.push((name, shape, v));
    };
    add(
        "embeddings.word_embeddings.weight".into(),
        vec![VOCAB, HIDDEN],
        false,
    );
    add(
        "embeddings.position_embeddings.weight".into(),
        vec![MAX_POS, HIDDEN],
        false,
    );
    add(
        "embeddings.token_type_embeddings.weight".into(),
        vec![TYPES, HIDDEN],
        false,
    );
    add("embeddings.LayerNorm.weight".into(), vec![HIDDEN], true);
    add("embeddings.LayerNorm.bias".into(), vec![HIDDEN], false);
    for l in 0..LAYERS {
        let p = format!("encoder.layer.{l}");
        for (name, out_dim, in_dim) in [
            ("attention.self.query", HIDDEN, HIDDEN),
            ("attention.self.key", HIDDEN, HIDDEN),
            ("attention.self.value", HIDDEN, HIDDEN),
            ("attention.output.dense", HIDDEN, HIDDEN),
            ("intermediate.dense", INTER, HIDDEN),
            ("output.dense", HIDDEN, INTER),
        ] {
            add(format!("{p}.{name}.weight"), vec![out_dim, in_dim], false);
            add(format!("{p}.{name}.bias"), vec![out_dim], false);
        }
        for name in ["attention.output.LayerNorm", "output.LayerNorm"] {
            add(format!("{p}.{name}.weight"), vec![HIDDEN], true);
            add(format!("{p}.{name}.bias"), vec![HIDDEN], false);
        }
    }
    add("pooler.dense.weight".into(), vec![HIDDEN, HIDDEN], false);
    add("pooler.dense.bias".into(), vec![HIDDEN], false);
    out
}

fn safetensors_bytes(tensors: &[(String, Vec<usize>, Vec<f32>)], prefix: &str) -> Vec<u8> {
    let bytes: Vec<(String, Vec<usize>, Vec<u8>)> = tensors
        .iter()
        .map(|(n, s, v)| {
            (
                format!("{prefix}{n}"),
                s.clone(),
                bytemuck::cast_slice(v).to_vec(),
            )
        })
        .collect();
    let views: Vec<(String, safetensors::tensor::TensorView)> = bytes
        .iter()
        .map(|(n, s, b)| {
            let view = safetensors::tensor::TensorView::new(safetensors::Dtype::F32, s.clone(), b)
                .expect("valid view");
            (n.clone(), view)
        })
        .collect();
    safetensors::serialize(views, None).expect("serialize")
}

/// A fresh directory under the system temp dir for one test.
fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("navagent-bert-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn config() -> BertConfig {
    BertConfig::from_json(&config_json(), Path::new("config.json")).unwrap()
}

fn load(variant: impl Into<Setup>, file: &Path) -> Result<BertModel, ModelError> {
    let gpu = gpu_with(variant);
    let weights = BertWeights::load(&gpu, &config(), file)?;
    BertModel::new(gpu, config(), weights)
}

// ------------------------------------------------------------------ f64 reference
struct Ref {
    t: HashMap<String, Vec<f64>>,
}

impl Ref {
    fn get(&self, name: &str) -> &[f64] {
        &self.t[name]
    }

    /// y[r] = x[r] · Wᵀ + b for W [out, in].
    fn linear(&self, x: &[f64], name: &str, inp: usize, out: usize) -> Vec<f64> {
        let w = self.get(&format!("{name}.weight"));
        let b = self.get(&format!("{name}.bias"));
        let rows = x.len() / inp;
        let mut y = vec![0.0; rows * out];
        for r in 0..rows {
            for o in 0..out {
                let mut acc = b[o];
                for i in 0..inp {
                    acc += x[r * inp + i] * w[o * inp + i];
                }
                y[r * out + o] = acc;
            }
        }
        y
    }

    fn layer_norm(&self, x: &[f64], name: &str) -> Vec<f64> {
        let w = self.get(&format!("{name}.weight"));
        let b = self.get(&format!("{name}.bias"));
        let mut y = Vec::with_capacity(x.len());
        for row in x.chunks(HIDDEN) {
            let mean = row.iter().sum::<f64>() / HIDDEN as f64;
            let var = row.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / HIDDEN as f64;
            let inv = 1.0 / (var + EPS).sqrt();
            y.extend(
                row.iter()
                    .enumerate()
                    .map(|(i, v)| (v - mean) * inv * w[i] + b[i]),
            );
        }
        y
    }

    /// Last hidden state [n, HIDDEN] of one unpadded sequence.
    fn forward(&self, ids: &[u32]) -> Vec<f64> {
        let n = ids.len();
        let hd = HIDDEN / HEADS;
        let (word, pos, typ) = (
            self.get("embeddings.word_embeddings.weight"),
            self.get("embeddings.position_embeddings.weight"),
            self.get("embeddings.token_type_embeddings.weight"),
        );
        let mut x = Vec::with_capacity(n * HIDDEN);
        for (p, &id) in ids.iter().enumerate() {
            for d in 0..HIDDEN {
                x.push(word[id as usize * HIDDEN + d] + pos[p * HIDDEN + d] + typ[d]);
            }
        }
        let mut x = self.layer_norm(&x, "embeddings.LayerNorm");
        for l in 0..LAYERS {
            let p = format!("encoder.layer.{l}");
            let q = self.linear(&x, &format!("{p}.attention.self.query"), HIDDEN, HIDDEN);
            let k = self.linear(&x, &format!("{p}.attention.self.key"), HIDDEN, HIDDEN);
            let v = self.linear(&x, &format!("{p}.attention.self.value"), HIDDEN, HIDDEN);
            let mut ctx = vec![0.0; n * HIDDEN];
            for h in 0..HEADS {
                for i in 0..n {
                    let scores: Vec<f64> = (0..n)
                        .map(|j| {
                            (0..hd)
                                .map(|d| q[i * HIDDEN + h * hd + d] * k[j * HIDDEN + h * hd + d])
                                .sum::<f64>()
                                / (hd as f64).sqrt()
                        })
                        .collect();
                    let m = scores.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                    let e: Vec<f64> = scores.iter().map(|s| (s - m).exp()).collect();
                    let z: f64 = e.iter().sum();
                    for d in 0..hd {
                        ctx[i * HIDDEN + h * hd + d] =
                            (0..n).map(|j| e[j] / z * v[j * HIDDEN + h * hd + d]).sum();
                    }
                }
            }
            let a = self.linear(&ctx, &format!("{p}.attention.output.dense"), HIDDEN, HIDDEN);
            let res: Vec<f64> = a.iter().zip(&x).map(|(a, x)| a + x).collect();
            x = self.layer_norm(&res, &format!("{p}.attention.output.LayerNorm"));
            let inter: Vec<f64> = self
                .linear(&x, &format!("{p}.intermediate.dense"), HIDDEN, INTER)
                .into_iter()
                .map(|u| 0.5 * u * (1.0 + erf_f64(u / std::f64::consts::SQRT_2)))
                .collect();
            let o = self.linear(&inter, &format!("{p}.output.dense"), INTER, HIDDEN);
            let res: Vec<f64> = o.iter().zip(&x).map(|(o, x)| o + x).collect();
            x = self.layer_norm(&res, &format!("{p}.output.LayerNorm"));
        }
        x
    }

    fn embedding(features: &[f64]) -> Vec<f64> {
        let n = features.len() / HIDDEN;
        let mean: Vec<f64> = (0..HIDDEN)
            .map(|d| (0..n).map(|r| features[r * HIDDEN + d]).sum::<f64>() / n as f64)
            .collect();
        let norm = mean.iter().map(|v| v * v).sum::<f64>().sqrt();
        mean.iter().map(|v| v / norm).collect()
    }
}

fn reference(tensors: &[(String, Vec<usize>, Vec<f32>)]) -> Ref {
    Ref {
        t: tensors
            .iter()
            .map(|(n, _, v)| (n.clone(), to_f64(v)))
            .collect(),
    }
}

#[test]
fn tiny_bert_matches_f64_reference_in_a_padded_batch() {
    let tensors = random_tensors(500);
    let dir = scratch("tiny");
    let file = dir.join("model.safetensors");
    std::fs::write(&file, safetensors_bytes(&tensors, "bert.")).unwrap();
    let want = reference(&tensors);
    // Lengths 1, 7, 16 (= max_position_embeddings) and 3 in one batch: padding to 16.
    let mut rng = navagent_gpu::rng::SplitMix64::new(77);
    let batch: Vec<Vec<u32>> = [1usize, 7, MAX_POS, 3]
        .iter()
        .map(|&n| (0..n).map(|_| rng.below(VOCAB) as u32).collect())
        .collect();
    for variant in VARIANTS {
        let model = load(variant, &file).unwrap_or_else(|e| panic!("{e}"));
        let out = model
            .forward(&batch, true)
            .unwrap_or_else(|e| panic!("{e}"));
        for (b, ids) in batch.iter().enumerate() {
            let feats = want.forward(ids);
            let what = format!("{} seq {b} (len {})", variant.name(), ids.len());
            assert_close(
                &format!("{what} token features"),
                &out.token_features[b],
                &feats,
                TOL,
            );
            assert_close(
                &format!("{what} embedding"),
                &out.embeddings[b],
                &Ref::embedding(&feats),
                TOL,
            );
        }
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn unprefixed_names_load_too_and_give_the_same_output() {
    let tensors = random_tensors(900);
    let dir = scratch("plain");
    let (plain, prefixed) = (dir.join("plain.safetensors"), dir.join("bert.safetensors"));
    std::fs::write(&plain, safetensors_bytes(&tensors, "")).unwrap();
    std::fs::write(&prefixed, safetensors_bytes(&tensors, "bert.")).unwrap();
    let ids = vec![vec![2u32, 9, 30, 4, 1]];
    let a = load(Variant::Register, &plain)
        .unwrap()
        .forward(&ids, false)
        .unwrap();
    let b = load(Variant::Register, &prefixed)
        .unwrap()
        .forward(&ids, false)
        .unwrap();
    assert_eq!(a.embeddings, b.embeddings);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn missing_tensor_is_named() {
    let mut tensors = random_tensors(1);
    tensors.retain(|(n, _, _)| n != "encoder.layer.1.intermediate.dense.bias");
    let dir = scratch("missing");
    let file = dir.join("model.safetensors");
    std::fs::write(&file, safetensors_bytes(&tensors, "bert.")).unwrap();
    let err = load(Variant::Register, &file)
        .err()
        .expect("load must fail");
    let msg = err.to_string();
    assert!(
        matches!(&err, ModelError::MissingTensor { tensor, .. } if tensor == "encoder.layer.1.intermediate.dense.bias"),
        "{msg}"
    );
    // The message names the file, the tensor, the spellings also tried and what the file is not.
    assert!(
        msg.contains("encoder.layer.1.intermediate.dense.bias")
            && msg.contains("model.safetensors")
            && msg.contains("\"bert.\" prefix")
            && msg.contains("BertModel checkpoint"),
        "{msg}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn shape_disagreeing_with_config_is_named() {
    let mut tensors = random_tensors(2);
    for (n, s, v) in tensors.iter_mut() {
        if n == "encoder.layer.0.attention.self.key.weight" {
            *s = vec![HIDDEN, HIDDEN - 1];
            v.truncate(HIDDEN * (HIDDEN - 1));
        }
    }
    let dir = scratch("shape");
    let file = dir.join("model.safetensors");
    std::fs::write(&file, safetensors_bytes(&tensors, "")).unwrap();
    let err = load(Variant::Register, &file)
        .err()
        .expect("load must fail");
    let msg = err.to_string();
    assert!(
        matches!(&err, ModelError::ShapeMismatch { tensor, got, want, .. }
            if tensor == "encoder.layer.0.attention.self.key.weight"
                && got == &[HIDDEN, HIDDEN - 1] && want == &[HIDDEN, HIDDEN]),
        "{msg}"
    );
    assert!(
        msg.contains("encoder.layer.0.attention.self.key.weight")
            && msg.contains("[20, 19]")
            && msg.contains("[20, 20]"),
        "{msg}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn truncated_file_is_reported_with_its_path() {
    let tensors = random_tensors(3);
    let dir = scratch("truncated");
    let file = dir.join("model.safetensors");
    let bytes = safetensors_bytes(&tensors, "");
    for cut in [bytes.len() - 7, 5] {
        std::fs::write(&file, &bytes[..cut]).unwrap();
        let err = load(Variant::Register, &file)
            .err()
            .expect("load must fail");
        let msg = err.to_string();
        assert!(
            matches!(err, ModelError::Truncated { len, needed, .. }
                if len == cut as u64 && needed > len),
            "cut at {cut}: {msg}"
        );
        assert!(
            msg.contains("model.safetensors") && msg.contains("truncated"),
            "{msg}"
        );
    }
    let err = load(Variant::Register, &dir.join("absent.safetensors"))
        .err()
        .unwrap();
    assert!(matches!(err, ModelError::Io { .. }) && err.to_string().contains("absent.safetensors"));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn over_long_and_empty_sequences_are_refused_before_any_work() {
    let tensors = random_tensors(4);
    let dir = scratch("long");
    let file = dir.join("model.safetensors");
    std::fs::write(&file, safetensors_bytes(&tensors, "")).unwrap();
    let model = load(Variant::Register, &file).unwrap();
    let err = model
        .forward(&[vec![1; 3], vec![1; MAX_POS + 1]], false)
        .unwrap_err();
    assert!(
        matches!(
            err,
            ModelError::SequenceTooLong {
                index: 1,
                tokens: 17,
                max: 16
            }
        ),
        "{err}"
    );
    let err = model.forward(&[vec![]], false).unwrap_err();
    assert!(
        matches!(err, ModelError::EmptySequence { index: 0 }),
        "{err}"
    );
    // An id past the vocabulary is refused by the embedding launcher, not read out of bounds.
    let err = model.forward(&[vec![1, VOCAB as u32]], false).unwrap_err();
    assert!(err.to_string().contains("out of range"), "{err}");
    assert!(model.forward(&[], false).unwrap().embeddings.is_empty());
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn bad_configs_are_refused() {
    let bad = config_json().replace("\"num_attention_heads\": 4", "\"num_attention_heads\": 3");
    let err = BertConfig::from_json(&bad, Path::new("dir/config.json")).unwrap_err();
    assert!(
        err.to_string().contains("dir/config.json") && err.to_string().contains("multiple"),
        "{err}"
    );
    let bad = config_json().replace("\"gelu\"", "\"mish\"");
    let err = BertConfig::from_json(&bad, Path::new("config.json")).unwrap_err();
    assert!(err.to_string().contains("mish"), "{err}");
    let err = BertConfig::from_json("{\"hidden_size\": 8}", Path::new("config.json")).unwrap_err();
    assert!(err.to_string().contains("vocab_size"), "{err}");
}

#[test]
fn long_input_lists_split_into_several_forwards_with_the_same_result() {
    let tensors = random_tensors(31);
    let dir = scratch("chunks");
    let file = dir.join("model.safetensors");
    std::fs::write(&file, safetensors_bytes(&tensors, "")).unwrap();
    let mut model = load(Variant::Register, &file).unwrap();
    let mut rng = navagent_gpu::rng::SplitMix64::new(5);
    let ids: Vec<Vec<u32>> = (0..9)
        .map(|i| {
            (0..1 + (i * 5) % MAX_POS)
                .map(|_| rng.below(VOCAB) as u32)
                .collect()
        })
        .collect();
    let whole = model.forward(&ids, true).unwrap();
    model.max_grid_rows = 20; // some batches of 1 (len 16), some of several
    let split = model.forward(&ids, true).unwrap();
    assert_eq!(split.token_ids, ids);
    for b in 0..ids.len() {
        assert_close(
            &format!("seq {b} features"),
            &split.token_features[b],
            &to_f64(&whole.token_features[b]),
            1e-6,
        );
        assert_close(
            &format!("seq {b} embedding"),
            &split.embeddings[b],
            &to_f64(&whole.embeddings[b]),
            1e-6,
        );
    }
    let mut bad = ids.clone();
    bad[7] = vec![1; MAX_POS + 1];
    let err = model.forward(&bad, false).unwrap_err();
    assert!(
        matches!(err, ModelError::SequenceTooLong { index: 7, .. }),
        "{err}"
    );
    std::fs::remove_dir_all(&dir).ok();
}
