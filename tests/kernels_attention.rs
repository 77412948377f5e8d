//! attention and KvCache against an f64 CPU reference on seeded random inputs: head_dim 1, 5,
//! 64 (and other non-multiples of 4), key lengths 1, 7 and past one 64-key tile, GQA ratios 1
//! and 3, causal and padded, cross-attention, batches of different lengths, every device
//! setup, keys and values in buffers and in texel tensors (the LLM's cache on CPU adapters).
//! Packed rows of sequences of different lengths: tests/kernels_attention_packed.rs.
mod common;

use common::attention::{attention_f64, shape, Shape};
use common::*;
use navagent_gpu::gpu::kernels::attention::{
    attention, attention_with_lse, seq_info, AttentionOptions, KvCache,
};
use navagent_gpu::gpu::{Gpu, Tensor, TexelTensor, Variant};

/// f32 dot products over head_dim <= 64 and a softmax over <= 300 keys of values in [-1, 1):
/// rounding stays near 1e-6 relative; the online rescaling adds no more than a few ulps.
const TOL_F32: f64 = 2e-5;

struct Case {
    shape: Shape,
    /// (kv_len, q_offset) per sequence; None runs without a seq tensor (full kv_cap, offset 0).
    seq: Option<Vec<(usize, usize)>>,
    causal: bool,
}

fn run_case(variant: Setup, c: &Case, seed: u64) {
    let gpu = gpu_with(variant);
    let s = &c.shape;
    let q_shape = [s.batch, s.q_len, s.n_heads, s.head_dim];
    let kv_shape = [s.batch, s.kv_cap, s.n_kv_heads, s.head_dim];
    let q = random(seed, q_shape.iter().product());
    let k = random(seed + 1, kv_shape.iter().product());
    let v = random(seed + 2, kv_shape.iter().product());
    let seq = c
        .seq
        .clone()
        .unwrap_or_else(|| vec![(s.kv_cap, 0); s.batch]);
    let scale = 1.0 / (s.head_dim as f64).sqrt();
    let (want, want_lse) = attention_f64(s, &q, &k, &v, &seq, c.causal, scale);
    let tq = Tensor::from_f32(&gpu, &q_shape, &q).unwrap();
    let tk = Tensor::from_f32(&gpu, &kv_shape, &k).unwrap();
    let tv = Tensor::from_f32(&gpu, &kv_shape, &v).unwrap();
    let tseq = c.seq.as_ref().map(|sq| {
        let lens: Vec<usize> = sq.iter().map(|x| x.0).collect();
        let offs: Vec<usize> = sq.iter().map(|x| x.1).collect();
        seq_info(&gpu, &lens, &offs).unwrap()
    });
    let opts = AttentionOptions {
        causal: c.causal,
        scale: None,
        max_keys: None,
    };
    let (out, lse) = gpu
        .record(|rec| attention_with_lse(rec, &tq, &tk, &tv, tseq.as_ref(), opts))
        .unwrap();
    assert_eq!(out.shape(), &q_shape);
    let label = format!(
        "attention[{}] batch {} q_len {} heads {}/{} head_dim {} kv_cap {} seq {:?} causal {}",
        variant.name(),
        s.batch,
        s.q_len,
        s.n_heads,
        s.n_kv_heads,
        s.head_dim,
        s.kv_cap,
        c.seq,
        c.causal
    );
    check_output(&gpu, &label, &out, &lse, &want, &want_lse);
    // The same keys and values in texel tensors, as the LLM's cache on CPU adapters.
    if s.head_dim.is_multiple_of(4) {
        let tk = TexelTensor::from_f32(&gpu, &kv_shape, &k).unwrap();
        let tv = TexelTensor::from_f32(&gpu, &kv_shape, &v).unwrap();
        let (out, lse) = gpu
            .record(|rec| attention_with_lse(rec, &tq, &tk, &tv, tseq.as_ref(), opts))
            .unwrap();
        check_output(
            &gpu,
            &format!("{label}, k/v in textures"),
            &out,
            &lse,
            &want,
            &want_lse,
        );
    }
}

fn check_output(
    gpu: &Gpu,
    label: &str,
    out: &Tensor,
    lse: &Tensor,
    want: &[f64],
    want_lse: &[f64],
) {
    assert_close(label, &out.read_f32(gpu).unwrap(), want, TOL_F32);
    // Rows that see no key have lse = -inf by contract; compare the others.
    let got_lse = lse.read_f32(gpu).unwrap();
    let (g, w): (Vec<f32>, Vec<f64>) = got_lse
        .iter()
        .zip(want_lse)
        .filter(|(_, w)| w.is_finite())
        .map(|(&g, &w)| (g, w))
        .unzip();
    assert_close(&format!("{label} lse"), &g, &w, TOL_F32);
    for (i, (g, w)) in got_lse.iter().zip(want_lse).enumerate() {
        if !w.is_finite() {
            assert!(
                *g == f32::NEG_INFINITY,
                "{label}: lse[{i}] = {g}, want -inf"
            );
        }
    }
}

fn sweep(variant: Setup) {
    let mut seed = 7000;
    // Self-attention over the whole cache, no seq tensor: head_dim and key lengths vary.
    for &(q_len, heads, kv_heads, d) in &[
        (1, 1, 1, 1),
        (7, 3, 1, 5),
        (7, 2, 2, 8),
        (100, 3, 1, 64),
        (130, 2, 1, 12),
        (65, 6, 2, 7),
    ] {
        for causal in [false, true] {
            seed += 10;
            let c = Case {
                shape: shape(1, q_len, heads, kv_heads, d, q_len),
                seq: None,
                causal,
            };
            run_case(variant, &c, seed);
        }
    }
    // Cross-attention: query and key lengths differ.
    for &(q_len, kv, d) in &[(5, 130, 64), (33, 1, 5), (1, 257, 16)] {
        seed += 10;
        let c = Case {
            shape: shape(2, q_len, 3, 3, d, kv),
            seq: None,
            causal: false,
        };
        run_case(variant, &c, seed);
    }
    // Padded batch (key-length mask) and causal prefixes of different lengths.
    for causal in [false, true] {
        for &d in &[1, 5, 64] {
            seed += 10;
            let c = Case {
                shape: shape(3, 9, 6, 2, d, 140),
                seq: Some(vec![(1, 0), (7, 0), (140, 131)]),
                causal,
            };
            run_case(variant, &c, seed);
        }
    }
    // A sequence with no keys writes zeros (and lse -inf).
    seed += 10;
    let c = Case {
        shape: shape(2, 3, 2, 1, 4, 10),
        seq: Some(vec![(0, 0), (10, 7)]),
        causal: true,
    };
    run_case(variant, &c, seed);
}

#[test]
fn attention_register_variant_matches_f64_reference() {
    sweep(Setup::Register);
}

#[test]
fn attention_workgroup_variant_matches_f64_reference() {
    sweep(Setup::Workgroup);
}

#[test]
fn attention_register_variant_without_texel_copies_matches_f64_reference() {
    sweep(Setup::RegisterNoTexels);
}

/// Eight sequences of different lengths decode one token each in one dispatch.
#[test]
fn batched_decode_of_eight_sequences_matches_reference() {
    for variant in VARIANTS {
        for &(heads, kv_heads, d) in &[(9, 3, 64), (4, 4, 5)] {
            let lens = [1usize, 7, 100, 3, 64, 65, 129, 20];
            let s = shape(8, 1, heads, kv_heads, d, 130);
            let c = Case {
                seq: Some(lens.iter().map(|&l| (l, l - 1)).collect()),
                shape: s,
                causal: true,
            };
            run_case(variant, &c, 8100 + d as u64);
        }
    }
}

/// Prefill then several decode steps through a KvCache give, at every step, the rows of one
/// causal attention over the whole sequence.
#[test]
fn kv_cache_appended_over_steps_equals_full_attention() {
    for variant in VARIANTS {
        let gpu = gpu_with(variant);
        let (batch, heads, kv_heads, d, max_len) = (2, 6, 2, 8, 24);
        let prefill = [5usize, 2];
        let steps = 4;
        let total = prefill[0].max(prefill[1]) + steps;
        // Whole sequences [batch, total, heads, d] for q and [batch, total, kv_heads, d] for k, v.
        let q = random(8200, batch * total * heads * d);
        let k = random(8201, batch * total * kv_heads * d);
        let v = random(8202, batch * total * kv_heads * d);
        let full = shape(batch, total, heads, kv_heads, d, total);
        let scale = 1.0 / (d as f64).sqrt();
        let (want_full, _) =
            attention_f64(&full, &q, &k, &v, &vec![(total, 0); batch], true, scale);
        // Rows [start, start + n) of sequence b from a [batch, total, w] array (w per row).
        let rows = |x: &[f32], w: usize, starts: &[usize], n: usize| -> Vec<f32> {
            let mut o = vec![0.0; batch * n * w];
            for b in 0..batch {
                for r in 0..n {
                    let src = (b * total + starts[b] + r.min(total - 1 - starts[b])) * w;
                    o[(b * n + r) * w..(b * n + r + 1) * w].copy_from_slice(&x[src..src + w]);
                }
            }
            o
        };
        let mut cache = KvCache::new(&gpu, batch, max_len, kv_heads, d).unwrap();
        let mut pos = [0usize; 2];
        // Step 0: prefill (padded to the longer prompt), then one token per step.
        let mut plan: Vec<[usize; 2]> = vec![prefill];
        plan.extend(std::iter::repeat_n([1, 1], steps));
        for (step, new) in plan.iter().enumerate() {
            let t = new[0].max(new[1]);
            let tq = Tensor::from_f32(&gpu, &[batch, t, heads, d], &rows(&q, heads * d, &pos, t))
                .unwrap();
            let tk = Tensor::from_f32(
                &gpu,
                &[batch, t, kv_heads, d],
                &rows(&k, kv_heads * d, &pos, t),
            )
            .unwrap();
            let tv = Tensor::from_f32(
                &gpu,
                &[batch, t, kv_heads, d],
                &rows(&v, kv_heads * d, &pos, t),
            )
            .unwrap();
            let out = gpu
                .record(|rec| {
                    let seq = cache.append(rec, &tk, &tv, new)?;
                    let opts = AttentionOptions {
                        causal: true,
                        scale: None,
                        max_keys: None,
                    };
                    attention(rec, &tq, &cache.k, &cache.v, Some(&seq), opts)
                })
                .unwrap();
            let got = out.read_f32(&gpu).unwrap();
            // Every step here has at most 10 query rows: on the register variant they take the
            // few-rows passes, which also write a texel copy of the output where the device
            // keeps texel activations.
            let want_texels =
                variant.variant() == Variant::Register && gpu.registry.texel_activations();
            assert_eq!(
                out.texels().is_some(),
                want_texels,
                "step {step}: texel copy"
            );
            if let Some(texels) = out.texels() {
                assert_eq!(
                    texels.read_f32(&gpu).unwrap(),
                    got,
                    "step {step}: texel copy differs from the buffer"
                );
            }
            for b in 0..batch {
                let w = heads * d;
                let g = &got[b * t * w..(b * t + new[b]) * w];
                let want = &want_full[(b * total + pos[b]) * w..(b * total + pos[b] + new[b]) * w];
                let label = format!("kv cache[{}] step {step} sequence {b}", variant.name());
                assert_close(&label, g, want, TOL_F32);
                pos[b] += new[b];
            }
            assert_eq!(cache.lens(), &pos);
        }
    }
}

#[test]
fn attention_rejects_mismatched_shapes_with_the_sizes_named() {
    let gpu = gpu_with(Variant::Register);
    let q = Tensor::from_f32(&gpu, &[1, 2, 4, 8], &[0.0; 64]).unwrap();
    let k = Tensor::from_f32(&gpu, &[1, 3, 3, 8], &[0.0; 72]).unwrap();
    let k5 = Tensor::from_f32(&gpu, &[1, 3, 2, 5], &[0.0; 30]).unwrap();
    let opts = AttentionOptions::default();
    let err = gpu
        .record(|rec| attention(rec, &q, &k, &k, None, opts))
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("n_heads = 4") && err.contains("n_kv_heads = 3"),
        "{err}"
    );
    assert!(err.contains("kernels_attention.rs"), "{err}");
    let err = gpu
        .record(|rec| attention(rec, &q, &k5, &k5, None, opts))
        .unwrap_err()
        .to_string();
    assert!(err.contains("has 8") && err.contains("has 5"), "{err}");
    let mut cache = KvCache::new(&gpu, 1, 2, 2, 8).unwrap();
    let kn = Tensor::from_f32(&gpu, &[1, 3, 2, 8], &[0.0; 48]).unwrap();
    let err = gpu
        .record(|rec| cache.append(rec, &kn, &kn, &[3]))
        .unwrap_err()
        .to_string();
    assert!(err.contains("max_len = 2"), "{err}");
}

/// The numpy fixture (scripts/reference/attention_gcn_lora_fixtures.py) through both variants.
#[test]
fn attention_matches_numpy_fixture() {
    let text = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/attention_gcn_lora.json"
    ))
    .unwrap();
    let fx: serde_json::Value = serde_json::from_str(&text).unwrap();
    assert!(fx["made_by"].as_str().unwrap().contains("numpy"));
    for case in fx["attention"].as_array().unwrap() {
        let dims = |key: &str| -> Vec<usize> {
            case[key]
                .as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_u64().unwrap() as usize)
                .collect()
        };
        let floats = |key: &str| -> Vec<f32> {
            case[key]
                .as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_f64().unwrap() as f32)
                .collect()
        };
        let (q_shape, kv_shape) = (dims("q_shape"), dims("kv_shape"));
        let (kv_lens, q_offsets) = (dims("kv_lens"), dims("q_offsets"));
        let want: Vec<f64> = floats("out").iter().map(|&x| x as f64).collect();
        let causal = case["causal"].as_bool().unwrap();
        for variant in VARIANTS {
            let gpu = gpu_with(variant);
            let tq = Tensor::from_f32(&gpu, &q_shape, &floats("q")).unwrap();
            let tk = Tensor::from_f32(&gpu, &kv_shape, &floats("k")).unwrap();
            let tv = Tensor::from_f32(&gpu, &kv_shape, &floats("v")).unwrap();
            let seq = seq_info(&gpu, &kv_lens, &q_offsets).unwrap();
            let opts = AttentionOptions {
                causal,
                scale: None,
                max_keys: None,
            };
            let out = gpu
                .record(|rec| attention(rec, &tq, &tk, &tv, Some(&seq), opts))
                .unwrap();
            let label = format!(
                "attention fixture {}[{}]",
                case["name"].as_str().unwrap(),
                variant.name()
            );
            // The fixture holds f64 values printed to 17 digits; inputs round to f32 here.
            assert_close(&label, &out.read_f32(&gpu).unwrap(), &want, TOL_F32);
        }
    }
}
