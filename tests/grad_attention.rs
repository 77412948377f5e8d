//! attention_backward against central differences of an f64 attention forward written here
//! (softmax(scale · q kᵀ + mask) v, GQA, causal / key-length masks, query offsets) and against
//! analytic float64 gradients from numpy (scripts/reference/grad_attention_fixtures.py), on
//! both variants. The GPU backward is fed the GPU forward's out and lse, as in training.
mod common;

use common::attention::Shape;
use common::grad::{central_difference, weighted_sum, FD_STEP};
use common::*;
use navagent_gpu::gpu::kernels::attention::{attention_with_lse, seq_info, AttentionOptions};
use navagent_gpu::gpu::kernels::attention_backward::attention_backward;
use navagent_gpu::gpu::{Gpu, Tensor, Variant};

/// f32 scores and softmax over <= 70 keys, head_dim <= 64, values in [-1, 1): the forward's
/// out and lse carry ~1e-6 relative error, and ds = p (dp − D) subtracts sums of that size,
/// which can cost a digit or two on small gradients; the f64 differences are exact to ~1e-10.
/// Measured on lavapipe: at most 5e-7 (printed with --nocapture); 10x headroom for adapters
/// with other exp and fma rounding.
const TOL_GRAD: f64 = 5e-6;
/// A gradient that is exactly zero (one visible key: dq = dk = 0) has no relative error to
/// take; the GPU's is f32 rounding of p (dp − D) with p = 1 and dp = D, ~1e-7 of |dO|·|v| ~ 1.
const ZERO_GRAD_ABS: f64 = 1e-5;

/// `assert_close`, or an absolute bound where the reference gradient is zero.
#[track_caller]
fn assert_grad(what: &str, got: &[f32], want: &[f64]) {
    if want.iter().all(|&w| w.abs() < 1e-12) {
        let worst = got.iter().fold(0.0f64, |m, &g| m.max((g as f64).abs()));
        eprintln!("{what}: zero gradient, worst |got| {worst:.2e}");
        assert!(worst <= ZERO_GRAD_ABS, "{what}: want 0, got |{worst:.3e}|");
        return;
    }
    eprintln!("{what}: rel err {:.2e}", rel_frobenius(got, want));
    assert_close(what, got, want, TOL_GRAD);
}

struct Case {
    shape: Shape,
    /// (kv_len, q_offset) per sequence; None runs without a seq tensor (all keys, offset 0).
    seq: Option<Vec<(usize, usize)>>,
    causal: bool,
    /// None is 1/sqrt(head_dim), as in AttentionOptions.
    scale: Option<f32>,
}

/// The forward's output in f64: query row i of sequence b sees keys j < kv_len and, when
/// causal, j <= q_offset + i; head h reads KV head h / (n_heads / n_kv_heads).
fn attention_f64(c: &Case, q: &[f64], k: &[f64], v: &[f64]) -> Vec<f64> {
    let s = &c.shape;
    let d = s.head_dim;
    let group = s.n_heads / s.n_kv_heads;
    let scale = c.scale.map_or(1.0 / (d as f64).sqrt(), |x| x as f64);
    let mut out = vec![0.0; q.len()];
    for b in 0..s.batch {
        let (kv_len, q_off) = c.seq.as_ref().map_or((s.kv_cap, 0), |sq| sq[b]);
        for i in 0..s.q_len {
            let n = match c.causal {
                true => kv_len.min(q_off + i + 1),
                false => kv_len,
            };
            for h in 0..s.n_heads {
                let row = ((b * s.q_len + i) * s.n_heads + h) * d;
                let kv = |j: usize| ((b * s.kv_cap + j) * s.n_kv_heads + h / group) * d;
                let scores: Vec<f64> = (0..n)
                    .map(|j| scale * (0..d).map(|t| q[row + t] * k[kv(j) + t]).sum::<f64>())
                    .collect();
                let m = scores.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                let z: f64 = scores.iter().map(|x| (x - m).exp()).sum();
                for (j, x) in scores.iter().enumerate() {
                    let p = (x - m).exp() / z;
                    for t in 0..d {
                        out[row + t] += p * v[kv(j) + t];
                    }
                }
            }
        }
    }
    out
}

fn options(c: &Case) -> AttentionOptions {
    AttentionOptions {
        causal: c.causal,
        scale: c.scale,
        max_keys: None,
    }
}

/// (dq, dk, dv) from the GPU: forward with lse, then the backward fed d_out = w.
fn gpu_grads(gpu: &Gpu, c: &Case, q: &[f32], k: &[f32], v: &[f32], w: &[f32]) -> [Vec<f32>; 3] {
    let s = &c.shape;
    let tq = Tensor::from_f32(gpu, &s.q_shape(), q).unwrap();
    let tk = Tensor::from_f32(gpu, &s.kv_shape(), k).unwrap();
    let tv = Tensor::from_f32(gpu, &s.kv_shape(), v).unwrap();
    let tw = Tensor::from_f32(gpu, &s.q_shape(), w).unwrap();
    let tseq = c.seq.as_ref().map(|sq| {
        let lens: Vec<usize> = sq.iter().map(|x| x.0).collect();
        let offs: Vec<usize> = sq.iter().map(|x| x.1).collect();
        seq_info(gpu, &lens, &offs).unwrap()
    });
    let opts = options(c);
    let (dq, dk, dv) = gpu
        .record(|rec| {
            let (out, lse) = attention_with_lse(rec, &tq, &tk, &tv, tseq.as_ref(), opts)?;
            attention_backward(rec, &tq, &tk, &tv, &out, &lse, &tw, tseq.as_ref(), opts)
        })
        .unwrap();
    assert_eq!(dq.shape(), &s.q_shape());
    assert_eq!(dk.shape(), &s.kv_shape());
    assert_eq!(dv.shape(), &s.kv_shape());
    [dq, dk, dv].map(|t| t.read_f32(gpu).unwrap())
}

/// Both variants against central differences of L = Σ w · attention_f64(q, k, v).
fn check_fd(c: &Case, seed: u64) {
    check_fd_rows(c, seed, None);
}

/// [`check_fd`] for the elements of some rows only (`rows` = (query rows, key rows) of
/// sequence 0, every head and dim), where differences of every element would be slow: the
/// harness's differences of L as a function of just those elements.
fn check_fd_rows(c: &Case, seed: u64, rows: Option<(&[usize], &[usize])>) {
    let s = &c.shape;
    let q = random(seed, s.q_shape().iter().product());
    let k = random(seed + 1, s.kv_shape().iter().product());
    let v = random(seed + 2, s.kv_shape().iter().product());
    let w = random(seed + 3, q.len());
    let (q64, k64, v64) = (to_f64(&q), to_f64(&k), to_f64(&v));
    // Flat indices of the chosen rows' elements (all of them without `rows`).
    let pick = |n: usize, row_len: usize, chosen: Option<&[usize]>| -> Vec<usize> {
        match chosen {
            None => (0..n).collect(),
            Some(r) => r
                .iter()
                .flat_map(|&i| i * row_len..(i + 1) * row_len)
                .collect(),
        }
    };
    let q_idx = pick(q.len(), s.n_heads * s.head_dim, rows.map(|r| r.0));
    let kv_idx = pick(k.len(), s.n_kv_heads * s.head_dim, rows.map(|r| r.1));
    // ∂L/∂x at x[idx], x being input `which` (0 q, 1 k, 2 v) of the forward.
    let fd = |which: usize, idx: &[usize]| -> Vec<f64> {
        let base = [&q64, &k64, &v64][which];
        let at: Vec<f64> = idx.iter().map(|&i| base[i]).collect();
        let loss = |sub: &[f64]| {
            let mut x = base.clone();
            for (&i, &val) in idx.iter().zip(sub) {
                x[i] = val;
            }
            let mut inputs = [&q64, &k64, &v64];
            inputs[which] = &x;
            weighted_sum(&attention_f64(c, inputs[0], inputs[1], inputs[2]), &w)
        };
        central_difference(&loss, &at, FD_STEP)
    };
    let want = [fd(0, &q_idx), fd(1, &kv_idx), fd(2, &kv_idx)];
    for variant in VARIANTS {
        let gpu = gpu_with(variant);
        let got = gpu_grads(&gpu, c, &q, &k, &v, &w);
        let label = format!(
            "attention_backward[{}] {s:?} seq {:?} causal {} scale {:?}",
            variant.name(),
            c.seq,
            c.causal,
            c.scale
        );
        for (n, name) in ["dq", "dk", "dv"].iter().enumerate() {
            let idx = if n == 0 { &q_idx } else { &kv_idx };
            let g: Vec<f32> = idx.iter().map(|&i| got[n][i]).collect();
            assert_grad(&format!("{label} {name}"), &g, &want[n]);
        }
    }
}

fn shape(q_len: usize, heads: usize, kv_heads: usize, d: usize, kv_cap: usize) -> Shape {
    Shape {
        batch: 1,
        q_len,
        n_heads: heads,
        n_kv_heads: kv_heads,
        head_dim: d,
        kv_cap,
    }
}

fn plain(shape: Shape, causal: bool) -> Case {
    Case {
        shape,
        seq: None,
        causal,
        scale: None,
    }
}

/// q_len = kv_len = 1, 5, 33, 70: one key, a partial vec4 group, and past one 64-key tile
/// (and 64-invocation workgroup); head_dim 5 takes the scalar-load path.
#[test]
fn causal_self_attention_gradients_match_finite_differences() {
    for (n, &(q_len, heads, kv_heads, d)) in [
        (1, 1, 1, 8),
        (5, 2, 2, 8),
        (33, 2, 1, 8),
        (70, 2, 1, 8),
        (7, 2, 1, 5),
    ]
    .iter()
    .enumerate()
    {
        check_fd(
            &plain(shape(q_len, heads, kv_heads, d, q_len), true),
            9100 + 10 * n as u64,
        );
    }
}

/// Grouped-query heads (6 over 2, 3 over 1), head_dim 8 and 64 (SmolLM2's), causal and not.
#[test]
fn gqa_gradients_match_finite_differences() {
    for (n, &(q_len, heads, kv_heads, d, causal)) in [
        (9, 6, 2, 8, true),
        (6, 3, 1, 8, false),
        (6, 3, 1, 64, true),
        (4, 6, 2, 64, false),
    ]
    .iter()
    .enumerate()
    {
        check_fd(
            &plain(shape(q_len, heads, kv_heads, d, q_len), causal),
            9200 + 10 * n as u64,
        );
    }
}

/// Past one 64-row block with head_dim 32 and 64 (the register variant's shared loads) and
/// GQA: differences of the rows at the block edges, every head and dim.
#[test]
fn long_causal_gradients_at_block_edges_match_finite_differences() {
    let rows: &[usize] = &[0, 63, 64, 69];
    check_fd_rows(
        &plain(shape(70, 2, 1, 32, 70), true),
        9500,
        Some((rows, rows)),
    );
    check_fd_rows(
        &plain(shape(66, 3, 1, 64, 66), true),
        9510,
        Some((&[1, 65], &[0, 64])),
    );
}

/// Cross-attention (3 queries over 17 keys, no mask) in a batch of 2, and with a given scale.
#[test]
fn cross_attention_gradients_match_finite_differences() {
    let s = Shape {
        batch: 2,
        ..shape(3, 2, 1, 8, 17)
    };
    check_fd(&plain(s, false), 9300);
    let c = Case {
        scale: Some(0.3),
        ..plain(shape(3, 3, 3, 5, 17), false)
    };
    check_fd(&c, 9310);
}

/// Batches with seq (kv_len, q_offset): queries past a cached prefix, padded keys beyond
/// kv_len (zero gradients), and a sequence that sees no key at all (zero everywhere); head_dim
/// 32 takes the register variant's subgroup-shared loads where the adapter has them.
#[test]
fn seq_offsets_and_padding_gradients_match_finite_differences() {
    for (n, (seq, causal, d)) in [
        (vec![(9, 5), (6, 2)], true, 8),
        (vec![(3, 0), (9, 0)], false, 8),
        (vec![(0, 0), (7, 3)], true, 8),
        (vec![(9, 5), (0, 0)], true, 32),
        (vec![(3, 0), (9, 0)], false, 32),
    ]
    .into_iter()
    .enumerate()
    {
        let c = Case {
            shape: Shape {
                batch: 2,
                ..shape(4, 4, 2, d, 9)
            },
            seq: Some(seq),
            causal,
            scale: None,
        };
        check_fd(&c, 9400 + 10 * n as u64);
    }
}

/// numpy's analytic float64 gradients (tests/fixtures/grad_attention.json); the backward run
/// twice must also give bit-identical results (no atomics, fixed summation order).
#[test]
fn attention_backward_matches_numpy_fixture_and_is_deterministic() {
    for case in fixture_cases("grad_attention.json", "attention_backward") {
        let dims = json_usize(&case, "shape");
        let shape = Shape {
            batch: dims[0],
            q_len: dims[1],
            n_heads: dims[2],
            n_kv_heads: dims[3],
            head_dim: dims[4],
            kv_cap: dims[5],
        };
        let lens = json_usize(&case, "kv_lens");
        let offs = json_usize(&case, "q_offsets");
        let c = Case {
            shape,
            seq: case["has_seq"]
                .as_bool()
                .unwrap()
                .then(|| lens.into_iter().zip(offs).collect()),
            causal: case["causal"].as_bool().unwrap(),
            scale: case["scale"].as_f64().map(|x| x as f32),
        };
        let [q, k, v, w] = ["q", "k", "v", "d_out"].map(|key| json_f32(&case, key));
        for variant in VARIANTS {
            let gpu = gpu_with(variant);
            let got = gpu_grads(&gpu, &c, &q, &k, &v, &w);
            let label = format!("fixture {} [{}]", case["name"], variant.name());
            for (name, g) in ["dq", "dk", "dv"].iter().zip(&got) {
                let want = json_f64(&case, name);
                assert_grad(&format!("{label} {name}"), g, &want);
            }
            let again = gpu_grads(&gpu, &c, &q, &k, &v, &w);
            assert!(got == again, "{label}: a second run differs");
        }
    }
}

#[test]
fn attention_backward_rejects_a_wrong_lse_shape_naming_it() {
    let gpu = gpu_with(Variant::Register);
    let q = Tensor::from_f32(&gpu, &[1, 3, 4, 8], &[0.0; 96]).unwrap();
    let k = Tensor::from_f32(&gpu, &[1, 5, 2, 8], &[0.0; 80]).unwrap();
    let lse_bad = Tensor::from_f32(&gpu, &[1, 4, 3], &[0.0; 12]).unwrap();
    let lse = Tensor::from_f32(&gpu, &[1, 3, 4], &[0.0; 12]).unwrap();
    let d_out_bad = Tensor::from_f32(&gpu, &[1, 3, 4, 4], &[0.0; 48]).unwrap();
    let opts = AttentionOptions::default();
    let err = gpu
        .record(|rec| attention_backward(rec, &q, &k, &k, &q, &lse_bad, &q, None, opts))
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("lse must be f32 [batch, q_len, n_heads] = [1, 3, 4]")
            && err.contains("[1, 4, 3]"),
        "{err}"
    );
    assert!(err.contains("grad_attention.rs"), "{err}");
    let err = gpu
        .record(|rec| attention_backward(rec, &q, &k, &k, &q, &lse, &d_out_bad, None, opts))
        .unwrap_err()
        .to_string();
    assert!(err.contains("d_out must be"), "{err}");
}
