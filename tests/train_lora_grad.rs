//! Whole-model gradient check: the loss of a LoRA-adapted tiny LLaMA and its gradient with
//! respect to every adapter parameter (and to the input embeddings, where the map's prefix
//! enters) against float64 central differences made by
//! scripts/reference/lora_grad_reference.py (numpy), on the tiny fixture's f16 weights; one
//! case with LoRA dropout, its masks re-derived by numpy from the same seed.
mod common;

use std::collections::BTreeMap;
use std::path::PathBuf;

use common::{assert_close, fixture_cases, gpu_with, json_f32, json_f64, json_usize, Setup};
use navagent_gpu::gpu::Tensor;
use navagent_gpu::model::llama::training::{LoraPair, LoraSet, LossTargets, Projection};
use navagent_gpu::model::llama::{Llama, LoadOptions};

/// f32 arithmetic through two layers, softmax over 256 logits and the adapters' products
/// against float64 differences (whose own error is ~1e-9 here): seen ~1e-5 relative.
const TOL_GRAD: f64 = 2e-4;
const TOL_LOSS: f64 = 1e-5;

fn load(variant: impl Into<Setup>) -> Llama {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tiny_llama");
    Llama::load(gpu_with(variant), &dir, &LoadOptions::default()).unwrap()
}

fn check_case(m: &Llama, case: &serde_json::Value, label: &str) {
    let gpu = &m.gpu;
    let rank = case["rank"].as_u64().unwrap() as usize;
    let alpha = case["alpha"].as_f64().unwrap() as f32;
    // LoRA dropout, with the seed numpy drew the same masks from.
    let dropout = case["dropout"].as_f64().unwrap_or(0.0) as f32;
    let dropout_seed: u64 = case["dropout_seed"]
        .as_str()
        .map_or(0, |s| s.parse().unwrap());
    let mut lora = LoraSet {
        rank,
        alpha,
        dropout,
        pairs: BTreeMap::new(),
    };
    let mut grads = LoraSet {
        rank,
        alpha,
        dropout,
        pairs: BTreeMap::new(),
    };
    let mut want = Vec::new();
    for ad in case["adapters"].as_array().unwrap() {
        let layer = ad["layer"].as_u64().unwrap() as usize;
        let p = Projection::parse(ad["module"].as_str().unwrap()).unwrap();
        let (out, inp) = p.shape(&m.config);
        let pair = LoraPair {
            a: Tensor::from_f32(gpu, &[rank, inp], &json_f32(ad, "a")).unwrap(),
            b: Tensor::from_f32(gpu, &[out, rank], &json_f32(ad, "b")).unwrap(),
        };
        let zero = LoraPair {
            a: Tensor::from_f32(gpu, &[rank, inp], &vec![0.0; rank * inp]).unwrap(),
            b: Tensor::from_f32(gpu, &[out, rank], &vec![0.0; out * rank]).unwrap(),
        };
        lora.pairs.insert((layer, p), pair);
        grads.pairs.insert((layer, p), zero);
        want.push(((layer, p), json_f64(ad, "grad_a"), json_f64(ad, "grad_b")));
    }
    let tokens: Vec<u32> = json_usize(case, "tokens")
        .iter()
        .map(|&t| t as u32)
        .collect();
    let rows: Vec<u32> = json_usize(case, "rows").iter().map(|&t| t as u32).collect();
    let targets: Vec<u32> = json_usize(case, "targets")
        .iter()
        .map(|&t| t as u32)
        .collect();
    let weights = json_f32(case, "weights");
    let first = case["first_layer"].as_u64().unwrap() as usize;
    let input = m.frozen_hidden(&tokens, None, first).unwrap();
    let out = m
        .lora_loss_and_grads(
            &input,
            first,
            &lora,
            &grads,
            LossTargets {
                rows: &rows,
                tokens: &targets,
                weights: &weights,
            },
            dropout_seed,
        )
        .unwrap();
    let want_loss = case["loss"].as_f64().unwrap();
    assert!(
        ((out.loss - want_loss) / want_loss).abs() < TOL_LOSS,
        "{label}: loss {} want {want_loss}",
        out.loss
    );
    if case.get("grad_input").is_some() {
        // The gradient the map encoder's prefix embeddings receive.
        assert_close(
            &format!("{label} d_input"),
            &out.d_input.read_f32(gpu).unwrap(),
            &json_f64(case, "grad_input"),
            TOL_GRAD,
        );
    }
    for (key, ga, gb) in want {
        let g = &grads.pairs[&key];
        let what = format!("{label} layer {} {}", key.0, key.1.peft_name());
        assert_close(
            &format!("{what} dA"),
            &g.a.read_f32(gpu).unwrap(),
            &ga,
            TOL_GRAD,
        );
        assert_close(
            &format!("{what} dB"),
            &g.b.read_f32(gpu).unwrap(),
            &gb,
            TOL_GRAD,
        );
    }
}

#[test]
fn lora_gradients_match_float64_finite_differences() {
    for variant in common::VARIANTS {
        let m = load(variant);
        for case in fixture_cases("tiny_llama/lora_grad.json", "lora_grad") {
            let label = format!("{}[{}]", case["name"].as_str().unwrap(), variant.name());
            check_case(&m, &case, &label);
        }
    }
}
