//! attention_backward against central differences of an f64 attention forward written here
//! (softmax(scale · q kᵀ + mask) v, GQA, causal / key-length masks, query offsets) and against
//! analytic float64 gradients from numpy (scripts/reference/grad_attention_fixtures.py), on
//! both variants. The GPU backward is fed the GPU forward's out and lse, as in training.
mod common;

use common::grad::{central_difference, weighted_sum, FD_STEP};
use common::*;
use navagent_gpu::gpu::kernels::attention::{attention_with_lse, seq_info, AttentionOptions};
use navagent_gpu::gpu::kernels::attention_backward::attention_backward;
use navagent_gpu::gpu::{Gpu, Tensor, Variant};

/// f32 scores and softmax over <= 70 keys, head_dim <= 64, values in [-1, 1): the forward's
/// out and lse carry ~1e-6 relative error, and ds = p (dp − D) subtracts sums of that size,
/// which can cost a digit or two on small gradients; the f64 differences are exact to ~1e-10.
/// Measured errors stay below 1e-5 (see the report printed with --nocapture).
const TOL_GRAD: f64 = 1e-4;

#[derive(Clone, Copy, Debug)]
struct Shape {
    batch: usize,
    q_len: usize,
    n_heads: usize,
    n_kv_heads: usize,
    head_dim: usize,
    kv_cap: usize,
}

impl Shape {
    fn q_shape(&self) -> [usize; 4] {
        [self.batch, self.q_len, self.n_heads, self.head_dim]
    }
    fn kv_shape(&self) -> [usize; 4] {
        [self.batch, self.kv_cap, self.n_kv_heads, self.head_dim]
    }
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
fn gpu_grads(
    gpu: &Gpu,
    c: &Case,
    q: &[f32],
    k: &[f32],
    v: &[f32],
    w: &[f32],
) -> [Vec<f32>; 3] {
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
    let s = &c.shape;
    let q = random(seed, s.q_shape().iter().product());
    let k = random(seed + 1, s.kv_shape().iter().product());
    let v = random(seed + 2, s.kv_shape().iter().product());
    let w = random(seed + 3, q.len());
    let (q64, k64, v64) = (to_f64(&q), to_f64(&k), to_f64(&v));
    let loss_q = |x: &[f64]| weighted_sum(&attention_f64(c, x, &k64, &v64), &w);
    let loss_k = |x: &[f64]| weighted_sum(&attention_f64(c, &q64, x, &v64), &w);
    let loss_v = |x: &[f64]| weighted_sum(&attention_f64(c, &q64, &k64, x), &w);
    let want = [
        central_difference(&loss_q, &q64, FD_STEP),
        central_difference(&loss_k, &k64, FD_STEP),
        central_difference(&loss_v, &v64, FD_STEP),
    ];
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
        for ((name, g), want) in ["dq", "dk", "dv"].iter().zip(&got).zip(&want) {
            eprintln!("{label} {name}: rel err {:.2e}", rel_frobenius(g, want));
            assert_close(&format!("{label} {name}"), g, want, TOL_GRAD);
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
        check_fd(&plain(shape(q_len, heads, kv_heads, d, q_len), true), 9100 + 10 * n as u64);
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
/// kv_len (zero gradients), and a sequence that sees no key at all (zero everywhere).
#[test]
fn seq_offsets_and_padding_gradients_match_finite_differences() {
    for (n, (seq, causal)) in [
        (vec![(9, 5), (6, 2)], true),
        (vec![(3, 0), (9, 0)], false),
        (vec![(0, 0), (7, 3)], true),
    ]
    .into_iter()
    .enumerate()
    {
        let c = Case {
            shape: Shape {
                batch: 2,
                ..shape(4, 4, 2, 8, 9)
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
                eprintln!("{label} {name}: rel err {:.2e}", rel_frobenius(g, &want));
                assert_close(&format!("{label} {name}"), g, &want, TOL_GRAD);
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
        err.contains("lse must be f32 [batch, q_len, n_heads] = [1, 3, 4]") && err.contains("[1, 4, 3]"),
        "{err}"
    );
    assert!(err.contains("grad_attention.rs"), "{err}");
    let err = gpu
        .record(|rec| attention_backward(rec, &q, &k, &k, &q, &lse, &d_out_bad, None, opts))
        .unwrap_err()
        .to_string();
    assert!(err.contains("d_out must be"), "{err}");
}

#[test]
#[ignore]
fn tmp_timing() {
    let only: Option<usize> = std::env::var("L").ok().map(|x| x.parse().unwrap());
    for variant in [Variant::Register] {
    let gpu = gpu_with(variant);
    gpu.set_profiling(true).unwrap();
    for &l in &[256usize, 512] {
        if only.is_some_and(|o| o != l) { continue; }
        let c = plain(shape(l, 9, 3, 64, l), true);
        let s = &c.shape;
        let q = random(1, s.q_shape().iter().product());
        let k = random(2, s.kv_shape().iter().product());
        let tq = Tensor::from_f32(&gpu, &s.q_shape(), &q).unwrap();
        let tk = Tensor::from_f32(&gpu, &s.kv_shape(), &k).unwrap();
        let opts = options(&c);
        for _ in 0..2 {
            gpu.kernel_times(true);
            let (out, lse) = gpu.record(|rec| attention_with_lse(rec, &tq, &tk, &tk, None, opts)).unwrap();
            let _ = gpu.record(|rec| attention_backward(rec, &tq, &tk, &tk, &out, &lse, &tq, None, opts)).unwrap();
            gpu.wait_idle().unwrap();
        }
        eprintln!("L {l}\n{}", navagent_gpu::gpu::format_kernel_times(&gpu.kernel_times(true)));
    }
    }
}
