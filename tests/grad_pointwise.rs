//! Backward kernels of the pointwise families (RMSNorm, RoPE, SwiGLU) against central
//! differences of f64 forwards written here (tests/common/grad.rs), on every device setup;
//! plus the numpy fixtures and the guards of these and of the losses (whose central-difference
//! tests are in tests/grad_loss.rs). L = Σ w·y with seeded w fed as dY.
mod common;

use common::grad::{central_difference, read, run, upload, weighted_sum, FD_STEP};
use common::*;
use navagent_gpu::gpu::kernels::elementwise::{squared_error, swiglu_backward};
use navagent_gpu::gpu::kernels::norm::rms_norm_backward;
use navagent_gpu::gpu::kernels::rope::{rope_backward, RopeLayout, RopeOptions};
use navagent_gpu::gpu::kernels::softmax::{cross_entropy, cross_entropy_host_targets};
use navagent_gpu::gpu::{GpuResult, Tensor, Variant};

/// The central differences are exact to ~1e-9 here, so each tolerance is the kernel's f32
/// error: sums of <= 576 terms and inverseSqrt's ulps, ~1e-6 relative (seen <= 3e-7).
const TOL_RMS: f64 = 1e-5;
/// d = 1: dx = w·dy·eps/(x² + eps) is the difference of two numbers that agree to within
/// eps/x² ~ 3e-5, so f32 keeps only ~1e-3 of it (seen <= 7e-4).
const TOL_RMS_D1: f64 = 3e-3;
/// Positions < 64: the f32 angle is off by ~pos·1e-7 rad, as in tests/kernels_rope.rs (seen
/// <= 8e-8).
const TOL_ROPE: f64 = 1e-5;
/// exp and a few products per element: a few ulps (seen <= 5e-7).
const TOL_SWIGLU: f64 = 1e-5;
/// exp(l − m)/s with s summed in f32 over <= 49152/64 terms per thread: ~1e-6 (seen <= 5e-8).
const TOL_CE: f64 = 1e-5;
/// f32 sum of <= 4099 squares over 256 threads, then a tree: ~1e-6 (seen <= 7e-8); d_a is one
/// f32 subtraction.
const TOL_SE: f64 = 1e-5;
/// SmolLM2's rms_norm_eps.
const EPS: f32 = 1e-5;

// ---------------------------------------------------------------- f64 forwards

fn rms_forward(x: &[f64], weight: &[f32], d: usize, eps: f64) -> Vec<f64> {
    let mut y = Vec::with_capacity(x.len());
    for row in x.chunks(d) {
        let inv = 1.0 / (row.iter().map(|v| v * v).sum::<f64>() / d as f64 + eps).sqrt();
        y.extend(row.iter().zip(weight).map(|(v, &g)| v * inv * g as f64));
    }
    y
}

/// x [tokens, heads, head_dim] rotated with exact f64 angles.
fn rope_forward(
    x: &[f64],
    pos: &[u32],
    heads: usize,
    head_dim: usize,
    opts: RopeOptions,
) -> Vec<f64> {
    let rot = opts.rotary_dim.unwrap_or(head_dim);
    let half = rot / 2;
    let mut y = x.to_vec();
    for (t, &p) in pos.iter().enumerate() {
        for h in 0..heads {
            let base = (t * heads + h) * head_dim;
            for i in 0..half {
                let angle = p as f64 * (opts.theta as f64).powf(-((2 * i) as f64) / rot as f64);
                let (s, c) = angle.sin_cos();
                let (a, b) = match opts.layout {
                    RopeLayout::Interleaved => (base + 2 * i, base + 2 * i + 1),
                    RopeLayout::HalfSplit => (base + i, base + i + half),
                };
                y[a] = x[a] * c - x[b] * s;
                y[b] = x[b] * c + x[a] * s;
            }
        }
    }
    y
}

/// gate_up = [gate (n), up (n)]; y = silu(gate)·up.
fn swiglu_forward(gate_up: &[f64]) -> Vec<f64> {
    let (g, u) = gate_up.split_at(gate_up.len() / 2);
    g.iter()
        .zip(u)
        .map(|(g, u)| g / (1.0 + (-g).exp()) * u)
        .collect()
}

// ---------------------------------------------------------------- RMSNorm

#[test]
fn rms_norm_backward_matches_central_differences() {
    // d = 1, odd sizes, a non-multiple of 256 (workgroup threads), SmolLM2's 576; 65 rows
    // leave the register variant's second group of 64 rows partial.
    let shapes = [(1, 1), (3, 1), (3, 7), (65, 7), (2, 64), (2, 257), (2, 576)];
    for variant in VARIANTS {
        let gpu = gpu_with(variant);
        for (k, &(rows, d)) in shapes.iter().enumerate() {
            let seed = 9100 + 10 * k as u64;
            let x = random(seed, rows * d);
            let weight: Vec<f32> = random(seed + 1, d).iter().map(|v| 1.0 + 0.5 * v).collect();
            let w = random(seed + 2, rows * d);
            let loss = |xs: &[f64]| weighted_sum(&rms_forward(xs, &weight, d, EPS as f64), &w);
            let want = central_difference(&loss, &to_f64(&x), FD_STEP);
            let (tx, tw, tdy) = (
                upload(&gpu, &[rows, d], &x),
                upload(&gpu, &[d], &weight),
                upload(&gpu, &[rows, d], &w),
            );
            let dx = run(&gpu, |rec| rms_norm_backward(rec, &tx, &tw, &tdy, EPS));
            assert_eq!(dx.shape(), &[rows, d]);
            let tol = if d == 1 { TOL_RMS_D1 } else { TOL_RMS };
            let label = format!("rms_norm_backward[{}] rows {rows} d {d}", variant.name());
            assert_close(&label, &read(&gpu, &dx), &want, tol);
        }
    }
}

// ---------------------------------------------------------------- RoPE

#[test]
fn rope_backward_matches_central_differences_for_both_layouts() {
    // (tokens, heads, head_dim, rotary_dim): a single pair, whole heads, rotary_dim < head_dim,
    // none rotated; 7·3·6 = 126 pairs leave the second group of 64 partial.
    let cases = [
        (1, 1, 2, None),
        (3, 2, 8, None),
        (5, 3, 10, Some(4)),
        (7, 3, 12, Some(8)),
        (2, 1, 6, Some(0)),
    ];
    for variant in VARIANTS {
        let gpu = gpu_with(variant);
        for (k, &(tokens, heads, head_dim, rotary_dim)) in cases.iter().enumerate() {
            for layout in [RopeLayout::Interleaved, RopeLayout::HalfSplit] {
                let seed = 9300 + 10 * k as u64;
                let n = tokens * heads * head_dim;
                let x = random(seed, n);
                let w = random(seed + 1, n);
                let pos: Vec<u32> = random(seed + 2, tokens)
                    .iter()
                    .map(|v| ((v + 1.0) * 32.0) as u32 % 64)
                    .collect();
                let opts = RopeOptions {
                    layout,
                    rotary_dim,
                    ..RopeOptions::default()
                };
                let loss =
                    |xs: &[f64]| weighted_sum(&rope_forward(xs, &pos, heads, head_dim, opts), &w);
                let want = central_difference(&loss, &to_f64(&x), FD_STEP);
                let shape = [tokens, heads, head_dim];
                let tdy = upload(&gpu, &shape, &w);
                let tpos = Tensor::from_u32(&gpu, &[tokens], &pos).unwrap();
                let dx = run(&gpu, |rec| rope_backward(rec, &tdy, &tpos, opts));
                assert_eq!(dx.shape(), &shape);
                let label = format!(
                    "rope_backward[{}] {layout:?} {shape:?} rotary_dim {rotary_dim:?}",
                    variant.name()
                );
                assert_close(&label, &read(&gpu, &dx), &want, TOL_ROPE);
            }
        }
    }
}

// ---------------------------------------------------------------- SwiGLU

#[test]
fn swiglu_backward_matches_central_differences() {
    // Scalar (odd) and vec4 sizes, each past one group of 64 but for the first two.
    let shapes = [(1, 1), (3, 7), (2, 33), (5, 64)];
    for variant in VARIANTS {
        let gpu = gpu_with(variant);
        for (k, &(rows, d)) in shapes.iter().enumerate() {
            let seed = 9500 + 10 * k as u64;
            let n = rows * d;
            let mut gate: Vec<f32> = random(seed, n).iter().map(|v| 8.0 * v).collect();
            // Large |gate| at odd slots: exp(-gate) overflows (< -88) or sigmoid rounds to 1.
            for (slot, v) in gate
                .iter_mut()
                .skip(1)
                .step_by(2)
                .zip([-100.0, 100.0, -30.0, 30.0, -89.0, 17.0])
            {
                *slot = v;
            }
            let up: Vec<f32> = random(seed + 1, n).iter().map(|v| 2.0 * v).collect();
            let w = random(seed + 2, n);
            let gate_up: Vec<f64> = to_f64(&gate).into_iter().chain(to_f64(&up)).collect();
            let loss = |gu: &[f64]| weighted_sum(&swiglu_forward(gu), &w);
            let want = central_difference(&loss, &gate_up, FD_STEP);
            let shape = [rows, d];
            let (tg, tu, tdy) = (
                upload(&gpu, &shape, &gate),
                upload(&gpu, &shape, &up),
                upload(&gpu, &shape, &w),
            );
            let (d_gate, d_up) = run(&gpu, |rec| swiglu_backward(rec, &tg, &tu, &tdy));
            let label = |what| format!("swiglu_backward[{}] {what} {shape:?}", variant.name());
            assert_close(
                &label("d_gate"),
                &read(&gpu, &d_gate),
                &want[..n],
                TOL_SWIGLU,
            );
            assert_close(&label("d_up"), &read(&gpu, &d_up), &want[n..], TOL_SWIGLU);
        }
    }
}

// ---------------------------------------------------------------- numpy fixtures

const FIXTURE: &str = "grad_pointwise.json";

fn json_u32(case: &serde_json::Value, key: &str) -> Vec<u32> {
    json_usize(case, key).iter().map(|&v| v as u32).collect()
}

#[test]
fn pointwise_backwards_match_numpy_fixtures() {
    // The numpy gradients are analytic f64 from f32-rounded inputs: the same kernel tolerances.
    for variant in VARIANTS {
        let gpu = gpu_with(variant);
        let field = |case: &serde_json::Value, key: &str, shape: &[usize]| {
            upload(&gpu, shape, &json_f32(case, key))
        };
        // The device result `got` against the fixture's field `key`.
        let check = |case: &serde_json::Value, key: &str, got: &Tensor, tol: f64| {
            let label = format!("fixture {} {key} [{}]", case["name"], variant.name());
            assert_close(&label, &read(&gpu, got), &json_f64(case, key), tol);
        };
        for case in fixture_cases(FIXTURE, "rms_norm_backward") {
            let shape = json_usize(&case, "shape");
            let [tx, tdy] = ["x", "dy"].map(|k| field(&case, k, &shape));
            let tw = field(&case, "weight", &shape[1..]);
            let eps = case["eps"].as_f64().unwrap() as f32;
            let dx = run(&gpu, |rec| rms_norm_backward(rec, &tx, &tw, &tdy, eps));
            check(&case, "dx", &dx, TOL_RMS);
        }
        for case in fixture_cases(FIXTURE, "rope_backward") {
            let shape = json_usize(&case, "shape");
            let pos = json_u32(&case, "positions");
            let half_split = case["layout"] == "half_split";
            let opts = RopeOptions {
                layout: [RopeLayout::Interleaved, RopeLayout::HalfSplit][half_split as usize],
                theta: case["theta"].as_f64().unwrap() as f32,
                rotary_dim: Some(case["rotary_dim"].as_u64().unwrap() as usize),
            };
            let tdy = field(&case, "dy", &shape);
            let tpos = Tensor::from_u32(&gpu, &[shape[0]], &pos).unwrap();
            let dx = run(&gpu, |rec| rope_backward(rec, &tdy, &tpos, opts));
            check(&case, "dx", &dx, TOL_ROPE);
        }
        for case in fixture_cases(FIXTURE, "swiglu_backward") {
            let shape = json_usize(&case, "shape");
            let [tg, tu, tdy] = ["gate", "up", "dy"].map(|k| field(&case, k, &shape));
            let (d_gate, d_up) = run(&gpu, |rec| swiglu_backward(rec, &tg, &tu, &tdy));
            check(&case, "d_gate", &d_gate, TOL_SWIGLU);
            check(&case, "d_up", &d_up, TOL_SWIGLU);
        }
        for case in fixture_cases(FIXTURE, "cross_entropy") {
            let shape = json_usize(&case, "shape");
            let targets = json_u32(&case, "targets");
            let tl = field(&case, "logits", &shape);
            let weights = json_f32(&case, "row_weight");
            let (loss, d) = run(&gpu, |rec| {
                cross_entropy_host_targets(rec, &tl, &targets, &weights)
            });
            check(&case, "loss", &loss, TOL_CE);
            check(&case, "d_logits", &d, TOL_CE);
        }
        for case in fixture_cases(FIXTURE, "squared_error") {
            let n = json_f64(&case, "a").len();
            let [ta, tb] = ["a", "b"].map(|k| field(&case, k, &[n]));
            let (loss, d_a) = run(&gpu, |rec| squared_error(rec, &ta, &tb));
            check(&case, "loss", &loss, TOL_SE);
            check(&case, "d_a", &d_a, TOL_SE);
        }
    }
}

// ---------------------------------------------------------------- guards

/// An Err whose message holds every one of `needles` and names this file (the caller).
#[track_caller]
fn expect_err<T: std::fmt::Debug>(r: GpuResult<T>, needles: &[&str]) {
    let msg = r.unwrap_err().to_string();
    for needle in needles.iter().chain(&["grad_pointwise.rs"]) {
        assert!(msg.contains(needle), "error should say {needle:?}: {msg}");
    }
}

#[test]
fn bad_targets_and_mismatched_shapes_are_errors_not_panics() {
    let gpu = gpu_with(Variant::Register);
    let f = |shape: &[usize]| upload(&gpu, shape, &vec![0.5; shape.iter().product()]);
    let logits = f(&[2, 5]);
    expect_err(
        gpu.record(|rec| cross_entropy_host_targets(rec, &logits, &[1, 5], &[1.0, 1.0])),
        &["target 5 of row 1", "vocab = 5"],
    );
    expect_err(
        gpu.record(|rec| cross_entropy_host_targets(rec, &logits, &[1], &[1.0, 1.0])),
        &["1 targets", "2 rows"],
    );
    expect_err(
        gpu.record(|rec| cross_entropy_host_targets(rec, &logits, &[0, 0], &[1.0, f32::NAN])),
        &["row_weight NaN of row 1"],
    );
    let targets_f32 = f(&[2]);
    expect_err(
        gpu.record(|rec| cross_entropy(rec, &logits, &targets_f32, &f(&[2]))),
        &["targets must be u32 [2]"],
    );
    let targets = Tensor::from_u32(&gpu, &[2], &[0, 1]).unwrap();
    expect_err(
        gpu.record(|rec| cross_entropy(rec, &logits, &targets, &f(&[3]))),
        &["row_weight must be f32 [2]"],
    );
    expect_err(
        gpu.record(|rec| cross_entropy(rec, &f(&[10]), &targets, &f(&[2]))),
        &["logits must be f32 [rows, vocab]"],
    );

    let (x, w) = (f(&[3, 8]), f(&[8]));
    expect_err(
        gpu.record(|rec| rms_norm_backward(rec, &x, &w, &f(&[3, 7]), EPS)),
        &["dy must be f32 of x's shape"],
    );

    let dy = f(&[3, 2, 8]);
    let pos = Tensor::from_u32(&gpu, &[2], &[0, 1]).unwrap();
    expect_err(
        gpu.record(|rec| rope_backward(rec, &dy, &pos, RopeOptions::default())),
        &["positions must be u32 [3]", "dy"],
    );

    expect_err(
        gpu.record(|rec| swiglu_backward(rec, &x, &x, &f(&[3, 9]))),
        &["dy must be f32 of gate's shape"],
    );
    expect_err(
        gpu.record(|rec| swiglu_backward(rec, &x, &f(&[24]), &x)),
        &["up must be f32 of gate's shape"],
    );
    expect_err(
        gpu.record(|rec| squared_error(rec, &x, &f(&[24]))),
        &["b must be f32 of a's shape"],
    );
}
