//! RMSNorm and LayerNorm against f64 CPU references on seeded inputs (including rows with a
//! large mean against their spread), both variants; plus the numpy fixtures.
mod common;

use common::*;
use navagent_gpu::gpu::kernels::norm::{layer_norm, rms_norm};
use navagent_gpu::gpu::{Tensor, Variant};

/// A sum of d <= 1000 squares in f32 and inverseSqrt's 2 ulp: ~1e-6 relative.
const TOL_F32: f64 = 1e-5;
/// Rows offset by 100 against a spread of ~0.6: the mean is held in f32 (abs error ~4e-6), and
/// x - mean carries that against the spread; seen up to 5e-6 here.
const TOL_F32_OFFSET: f64 = 5e-5;

/// (rows, d): 1s, odd sizes, non-multiples of 4 (vec4) and of 256 (workgroup threads).
const SHAPES: &[(usize, usize)] = &[
    (1, 1),
    (1, 4),
    (3, 7),
    (5, 64),
    (2, 33),
    (65, 100),
    (4, 257),
    (2, 1000),
];

fn rms_ref(x: &[f32], w: &[f32], d: usize, eps: f32) -> Vec<f64> {
    let mut out = Vec::with_capacity(x.len());
    for row in x.chunks(d) {
        let ms = row.iter().map(|&v| v as f64 * v as f64).sum::<f64>() / d as f64;
        let inv = 1.0 / (ms + eps as f64).sqrt();
        out.extend(row.iter().zip(w).map(|(&v, &g)| v as f64 * inv * g as f64));
    }
    out
}

fn layer_ref(x: &[f32], w: &[f32], b: &[f32], d: usize, eps: f32) -> Vec<f64> {
    let mut out = Vec::with_capacity(x.len());
    for row in x.chunks(d) {
        let mean = row.iter().map(|&v| v as f64).sum::<f64>() / d as f64;
        let var = row.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / d as f64;
        let inv = 1.0 / (var + eps as f64).sqrt();
        out.extend(
            row.iter()
                .zip(w.iter().zip(b))
                .map(|(&v, (&g, &c))| (v as f64 - mean) * inv * g as f64 + c as f64),
        );
    }
    out
}

fn run_case(variant: Variant, rows: usize, d: usize, offset: f32, seed: u64) {
    let gpu = gpu_with(variant);
    let x: Vec<f32> = random(seed, rows * d).iter().map(|v| v + offset).collect();
    let w: Vec<f32> = random(seed + 1, d).iter().map(|v| 1.0 + 0.5 * v).collect();
    let b = random(seed + 2, d);
    let tx = Tensor::from_f32(&gpu, &[rows, d], &x).unwrap();
    let tw = Tensor::from_f32(&gpu, &[d], &w).unwrap();
    let tb = Tensor::from_f32(&gpu, &[d], &b).unwrap();
    let label = |op| format!("{op}[{}] rows {rows} d {d} offset {offset}", variant.name());
    let tol = if offset == 0.0 {
        TOL_F32
    } else {
        TOL_F32_OFFSET
    };

    let eps = 1e-6;
    let got = gpu.record(|rec| rms_norm(rec, &tx, &tw, eps)).unwrap();
    assert_eq!(got.shape(), &[rows, d]);
    assert_close(
        &label("rms_norm"),
        &got.read_f32(&gpu).unwrap(),
        &rms_ref(&x, &w, d, eps),
        TOL_F32,
    );

    let eps = 1e-5;
    let got = gpu
        .record(|rec| layer_norm(rec, &tx, &tw, &tb, eps))
        .unwrap();
    assert_close(
        &label("layer_norm"),
        &got.read_f32(&gpu).unwrap(),
        &layer_ref(&x, &w, &b, d, eps),
        tol,
    );
}

fn sweep(variant: Variant) {
    let mut seed = 700;
    for &(rows, d) in SHAPES {
        for offset in [0.0, 100.0] {
            seed += 10;
            run_case(variant, rows, d, offset, seed);
        }
    }
}

#[test]
fn norm_register_variant_matches_f64_reference() {
    sweep(Variant::Register);
}

#[test]
fn norm_workgroup_variant_matches_f64_reference() {
    sweep(Variant::Workgroup);
}

#[test]
fn norm_matches_numpy_fixtures() {
    for variant in VARIANTS {
        let gpu = gpu_with(variant);
        for case in fixture_cases("norm_rope_softmax.json", "rmsnorm") {
            let shape = json_usize(&case, "shape");
            let tx = Tensor::from_f32(&gpu, &shape, &json_f32(&case, "x")).unwrap();
            let tw = Tensor::from_f32(&gpu, &[shape[1]], &json_f32(&case, "weight")).unwrap();
            let eps = case["eps"].as_f64().unwrap() as f32;
            let got = gpu.record(|rec| rms_norm(rec, &tx, &tw, eps)).unwrap();
            let label = format!("rms_norm fixture {} [{}]", case["name"], variant.name());
            assert_close(
                &label,
                &got.read_f32(&gpu).unwrap(),
                &json_f64(&case, "expected"),
                TOL_F32,
            );
        }
        for case in fixture_cases("norm_rope_softmax.json", "layernorm") {
            let shape = json_usize(&case, "shape");
            let tx = Tensor::from_f32(&gpu, &shape, &json_f32(&case, "x")).unwrap();
            let tw = Tensor::from_f32(&gpu, &[shape[1]], &json_f32(&case, "weight")).unwrap();
            let tb = Tensor::from_f32(&gpu, &[shape[1]], &json_f32(&case, "bias")).unwrap();
            let eps = case["eps"].as_f64().unwrap() as f32;
            let got = gpu
                .record(|rec| layer_norm(rec, &tx, &tw, &tb, eps))
                .unwrap();
            let label = format!("layer_norm fixture {} [{}]", case["name"], variant.name());
            assert_close(
                &label,
                &got.read_f32(&gpu).unwrap(),
                &json_f64(&case, "expected"),
                TOL_F32,
            );
        }
    }
}

#[test]
fn norm_rejects_a_weight_of_the_wrong_size() {
    let gpu = gpu_with(Variant::Register);
    let x = Tensor::from_f32(&gpu, &[2, 8], &[0.0; 16]).unwrap();
    let w = Tensor::from_f32(&gpu, &[7], &[1.0; 7]).unwrap();
    let msg = gpu
        .record(|rec| rms_norm(rec, &x, &w, 1e-6))
        .unwrap_err()
        .to_string();
    assert!(msg.contains("d = 8") && msg.contains("[7]"), "{msg}");
    assert!(
        msg.contains("kernels_norm.rs"),
        "error should name the caller: {msg}"
    );
    let w8 = Tensor::from_f32(&gpu, &[8], &[1.0; 8]).unwrap();
    let msg = gpu
        .record(|rec| layer_norm(rec, &x, &w8, &w, 1e-5))
        .unwrap_err()
        .to_string();
    assert!(msg.contains("bias") && msg.contains("[7]"), "{msg}");
}
