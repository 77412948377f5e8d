//! attention and KvCache against an f64 CPU reference on seeded random inputs: head_dim 1, 5,
//! 64 (and other non-multiples of 4), key lengths 1, 7 and past one 64-key tile, GQA ratios 1
//! and 3, causal and padded, cross-attention, batches of different lengths, packed rows of
//! sequences of different lengths, both variants, keys and values in buffers and in texel
//! tensors (the LLM's cache on CPU adapters).
mod common;

use common::*;
use navagent_gpu::gpu::kernels::attention::{
    attention, attention_packed, attention_with_lse, seq_info, AttentionOptions, KvCache,
};
use navagent_gpu::gpu::{Gpu, Tensor, TexelTensor, Variant};

/// f32 dot products over head_dim <= 64 and a softmax over <= 300 keys of values in [-1, 1):
/// rounding stays near 1e-6 relative; the online rescaling adds no more than a few ulps.
const TOL_F32: f64 = 2e-5;

struct Shape {
    batch: usize,
    q_len: usize,
    n_heads: usize,
    n_kv_heads: usize,
    head_dim: usize,
    kv_cap: usize,
}

/// (out, lse) in f64 with the layouts of the launcher; `seq` = (kv_len, q_offset) per sequence.
fn attention_f64(
    s: &Shape,
    q: &[f32],
    k: &[f32],
    v: &[f32],
    seq: &[(usize, usize)],
    causal: bool,
    scale: f64,
) -> (Vec<f64>, Vec<f64>) {
    let d = s.head_dim;
    let group = s.n_heads / s.n_kv_heads;
    let mut out = vec![0.0; s.batch * s.q_len * s.n_heads * d];
    let mut lse = vec![f64::NEG_INFINITY; s.batch * s.q_len * s.n_heads];
    for (b, &(kv_len, q_off)) in seq.iter().enumerate().take(s.batch) {
        for i in 0..s.q_len {
            let n = if causal {
                kv_len.min(q_off + i + 1)
            } else {
                kv_len
            };
            for h in 0..s.n_heads {
                let row = (b * s.q_len + i) * s.n_heads + h;
                let qr = &q[row * d..(row + 1) * d];
                let kvh = h / group;
                let kv_row = |j: usize| ((b * s.kv_cap + j) * s.n_kv_heads + kvh) * d;
                let scores: Vec<f64> = (0..n)
                    .map(|j| {
                        let kr = &k[kv_row(j)..kv_row(j) + d];
                        scale
                            * qr.iter()
                                .zip(kr)
                                .map(|(&a, &b)| a as f64 * b as f64)
                                .sum::<f64>()
                    })
                    .collect();
                if n == 0 {
                    continue;
                }
                let m = scores.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                let z: f64 = scores.iter().map(|s| (s - m).exp()).sum();
                lse[row] = m + z.ln();
                for (j, sc) in scores.iter().enumerate() {
                    let p = (sc - m).exp() / z;
                    for t in 0..d {
                        out[row * d + t] += p * v[kv_row(j) + t] as f64;
                    }
                }
            }
        }
    }
    (out, lse)
}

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

fn shape(
    batch: usize,
    q_len: usize,
    n_heads: usize,
    n_kv_heads: usize,
    head_dim: usize,
    kv_cap: usize,
) -> Shape {
    Shape {
        batch,
        q_len,
        n_heads,
        n_kv_heads,
        head_dim,
        kv_cap,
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

/// Packed rows (sequences with 5, 0, 1 and 3 new rows back to back, no padding; then 13, 1,
/// 20 and 6, enough rows for the subgroup kernel, whose 8-lane groups then straddle sequences)
/// equal the padded f64 reference row for row, in both variants; a bad row table is refused.
#[test]
fn packed_rows_of_different_lengths_match_padded_reference() {
    packed_case([5, 0, 1, 3], [2, 7, 70, 0]);
    packed_case([13, 1, 20, 6], [2, 7, 50, 0]);
}

fn packed_case(new_rows: [usize; 4], old_lens: [usize; 4]) {
    let s = Shape {
        batch: 4,
        q_len: *new_rows.iter().max().unwrap(),
        n_heads: 6,
        n_kv_heads: 2,
        head_dim: 64,
        kv_cap: 80,
    };
    let (h, d) = (s.n_heads, s.head_dim);
    let q_pad = random(31, s.batch * s.q_len * h * d);
    let k = random(32, s.batch * s.kv_cap * s.n_kv_heads * d);
    let v = random(33, k.len());
    let seq: Vec<(usize, usize)> = old_lens
        .iter()
        .zip(&new_rows)
        .map(|(&o, &n)| (o + n, o))
        .collect();
    let (want_pad, _) = attention_f64(&s, &q_pad, &k, &v, &seq, true, 1.0 / 8.0);
    let (mut q, mut want, mut table) = (Vec::new(), Vec::new(), Vec::new());
    for (b, &n) in new_rows.iter().enumerate() {
        for i in 0..n {
            let r = (b * s.q_len + i) * h * d;
            q.extend_from_slice(&q_pad[r..r + h * d]);
            want.extend_from_slice(&want_pad[r..r + h * d]);
            table.extend([b as u32, i as u32]);
        }
    }
    let rows = table.len() / 2;
    let kv_shape = [s.batch, s.kv_cap, s.n_kv_heads, d];
    for variant in VARIANTS {
        let gpu = gpu_with(variant);
        let tq = Tensor::from_f32(&gpu, &[rows, h, d], &q).unwrap();
        let tk = Tensor::from_f32(&gpu, &kv_shape, &k).unwrap();
        let tv = Tensor::from_f32(&gpu, &kv_shape, &v).unwrap();
        let lens: Vec<usize> = seq.iter().map(|x| x.0).collect();
        let offs: Vec<usize> = seq.iter().map(|x| x.1).collect();
        let tseq = seq_info(&gpu, &lens, &offs).unwrap();
        let trows = Tensor::from_u32(&gpu, &[rows, 2], &table).unwrap();
        let opts = AttentionOptions {
            causal: true,
            scale: None,
            max_keys: None,
        };
        let out = gpu
            .record(|rec| attention_packed(rec, &tq, &tk, &tv, &tseq, &trows, opts))
            .unwrap();
        assert_eq!(out.shape(), &[rows, h, d]);
        let label = format!("packed attention[{}] {new_rows:?}", variant.name());
        assert_close(&label, &out.read_f32(&gpu).unwrap(), &want, TOL_F32);
        let short = Tensor::from_u32(&gpu, &[rows - 1, 2], &table[2..]).unwrap();
        let err = gpu
            .record(|rec| attention_packed(rec, &tq, &tk, &tv, &tseq, &short, opts))
            .unwrap_err()
            .to_string();
        assert!(err.contains("row_seq"), "{err}");
    }
}

/// `max_keys` sizes the few-rows path's score rows; a row that sees more keys than the bound
/// comes out NaN (never a plausible wrong answer), the others exact.
#[test]
fn a_max_keys_bound_below_a_rows_keys_gives_nan_not_a_wrong_answer() {
    let gpu = gpu_with(Variant::Register);
    let (heads, kv_heads, d, cap) = (6, 2, 16, 24);
    let kv_shape = [2, cap, kv_heads, d];
    let q = random(91, 2 * heads * d);
    let k = random(92, kv_shape.iter().product());
    let v = random(93, kv_shape.iter().product());
    let seq = [(5, 4), (20, 19)];
    let shape = shape(2, 1, heads, kv_heads, d, cap);
    let (want, _) = attention_f64(&shape, &q, &k, &v, &seq, true, 1.0 / (d as f64).sqrt());
    let tq = Tensor::from_f32(&gpu, &[2, 1, heads, d], &q).unwrap();
    let tk = Tensor::from_f32(&gpu, &kv_shape, &k).unwrap();
    let tv = Tensor::from_f32(&gpu, &kv_shape, &v).unwrap();
    let tseq = seq_info(&gpu, &[5, 20], &[4, 19]).unwrap();
    for (max_keys, long_row_ok) in [(20, true), (8, false)] {
        let opts = AttentionOptions {
            causal: true,
            scale: None,
            max_keys: Some(max_keys),
        };
        let out = gpu
            .record(|rec| attention(rec, &tq, &tk, &tv, Some(&tseq), opts))
            .unwrap()
            .read_f32(&gpu)
            .unwrap();
        let row = heads * d;
        let label = format!("max_keys {max_keys}");
        assert_close(
            &format!("{label}: 5-key row"),
            &out[..row],
            &want[..row],
            TOL_F32,
        );
        if long_row_ok {
            assert_close(
                &format!("{label}: 20-key row"),
                &out[row..],
                &want[row..],
                TOL_F32,
            );
        } else {
            assert!(
                out[row..].iter().all(|x| x.is_nan()),
                "{label}: the 20-key row must be NaN, got {:?}",
                &out[row..row + 4]
            );
        }
    }
}
