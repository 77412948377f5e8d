//! add, mul (same shape and broadcast row), scale, activations and SwiGLU (two tensors and the
//! fused [rows, 2d] layout) against f64 references on seeded inputs; plus the numpy fixtures.
mod common;

use common::*;
use navagent_gpu::gpu::kernels::elementwise::{activation, add, mul, scale, swiglu, swiglu_fused};
use navagent_gpu::gpu::kernels::{erf_f64, Activation};
use navagent_gpu::gpu::{Tensor, Variant};

/// add, mul and scale round once per element in f32: ~6e-8 relative.
const TOL_EXACT: f64 = 1e-6;
/// exp/tanh are a few ulp and the shader's erf (A&S 7.1.26) is off by <= 1.5e-7 absolute.
const TOL_ACT: f64 = 1e-5;
/// GELU forms 1 + erf(..) or 1 + tanh(..), which cancels for negative x: erf's 1.5e-7 or
/// tanh's ulp of 1 is ~4e-5 relative to a lone small output such as GELU(-2.6) = -4.5e-3.
const TOL_GELU: f64 = 1e-4;

/// Element counts: 1, odd, non-multiples of 4 (vec4) and of 64 (workgroup size).
const SIZES: &[usize] = &[1, 3, 4, 7, 64, 257, 1000, 4099];
/// (rows, d) for the broadcast and SwiGLU cases.
const ROWS: &[(usize, usize)] = &[(1, 1), (3, 5), (7, 8), (65, 33), (2, 1000)];

fn act_ref(act: Activation, x: f64) -> f64 {
    match act {
        Activation::None => x,
        Activation::Silu => x / (1.0 + (-x).exp()),
        Activation::GeluErf => 0.5 * x * (1.0 + erf_f64(x / 2f64.sqrt())),
        Activation::GeluTanh => {
            0.5 * x
                * (1.0 + ((2.0 / std::f64::consts::PI).sqrt() * (x + 0.044715 * x.powi(3))).tanh())
        }
        Activation::Relu => x.max(0.0),
        Activation::Relu6 => x.clamp(0.0, 6.0),
    }
}

fn silu(x: f64) -> f64 {
    x / (1.0 + (-x).exp())
}

#[test]
fn add_and_mul_match_reference_same_shape_and_broadcast() {
    let gpu = gpu_with(Variant::Register);
    let mut seed = 2000;
    let mut cases: Vec<(Vec<usize>, Vec<usize>)> =
        SIZES.iter().map(|&n| (vec![n], vec![n])).collect();
    cases.extend(ROWS.iter().map(|&(r, d)| (vec![r, d], vec![d])));
    cases.push((vec![2, 3, 4], vec![4]));
    for (a_shape, b_shape) in cases {
        seed += 10;
        let n: usize = a_shape.iter().product();
        let bn: usize = b_shape.iter().product();
        let a = random(seed, n);
        let b = random(seed + 1, bn);
        let ta = Tensor::from_f32(&gpu, &a_shape, &a).unwrap();
        let tb = Tensor::from_f32(&gpu, &b_shape, &b).unwrap();
        let (sum, prod) = gpu
            .record(|rec| Ok((add(rec, &ta, &tb)?, mul(rec, &ta, &tb)?)))
            .unwrap();
        assert_eq!(sum.shape(), a_shape.as_slice());
        let want_sum: Vec<f64> = (0..n).map(|i| a[i] as f64 + b[i % bn] as f64).collect();
        let want_prod: Vec<f64> = (0..n).map(|i| a[i] as f64 * b[i % bn] as f64).collect();
        let label = |op| format!("{op} a {a_shape:?} b {b_shape:?}");
        assert_close(
            &label("add"),
            &sum.read_f32(&gpu).unwrap(),
            &want_sum,
            TOL_EXACT,
        );
        assert_close(
            &label("mul"),
            &prod.read_f32(&gpu).unwrap(),
            &want_prod,
            TOL_EXACT,
        );
    }
}

#[test]
fn scale_and_activations_match_reference() {
    let gpu = gpu_with(Variant::Register);
    let acts = [
        Activation::None,
        Activation::Silu,
        Activation::GeluErf,
        Activation::GeluTanh,
        Activation::Relu,
        Activation::Relu6,
    ];
    let mut seed = 2500;
    for &n in SIZES {
        seed += 10;
        // Inputs in [-8, 8): both ReLU6 clamps, GELU's tails and SiLU's saturation. Tiny cases
        // stay in [-3, 3): a lone GELU(-7.7) ~ -1e-14 makes a relative error meaningless.
        let range = if n < 8 { 3.0 } else { 8.0 };
        let x: Vec<f32> = random(seed, n).iter().map(|v| range * v).collect();
        let tx = Tensor::from_f32(&gpu, &[n], &x).unwrap();
        let s = -2.5;
        let got = gpu.record(|rec| scale(rec, &tx, s)).unwrap();
        let want: Vec<f64> = x.iter().map(|&v| s as f64 * v as f64).collect();
        assert_close(
            &format!("scale n {n}"),
            &got.read_f32(&gpu).unwrap(),
            &want,
            TOL_EXACT,
        );
        for act in acts {
            let got = gpu.record(|rec| activation(rec, &tx, act)).unwrap();
            let want: Vec<f64> = x.iter().map(|&v| act_ref(act, v as f64)).collect();
            let tol = match act {
                Activation::None => TOL_EXACT,
                Activation::GeluErf | Activation::GeluTanh => TOL_GELU,
                _ => TOL_ACT,
            };
            assert_close(
                &format!("{act:?} n {n}"),
                &got.read_f32(&gpu).unwrap(),
                &want,
                tol,
            );
        }
    }
}

#[test]
fn swiglu_matches_reference_for_both_layouts() {
    let gpu = gpu_with(Variant::Register);
    let mut seed = 2800;
    for &(rows, d) in ROWS {
        seed += 10;
        let g: Vec<f32> = random(seed, rows * d).iter().map(|v| 4.0 * v).collect();
        let u = random(seed + 1, rows * d);
        let want: Vec<f64> = g
            .iter()
            .zip(&u)
            .map(|(&g, &u)| silu(g as f64) * u as f64)
            .collect();
        let tg = Tensor::from_f32(&gpu, &[rows, d], &g).unwrap();
        let tu = Tensor::from_f32(&gpu, &[rows, d], &u).unwrap();
        let got = gpu.record(|rec| swiglu(rec, &tg, &tu)).unwrap();
        assert_eq!(got.shape(), &[rows, d]);
        assert_close(
            &format!("swiglu rows {rows} d {d}"),
            &got.read_f32(&gpu).unwrap(),
            &want,
            TOL_ACT,
        );
        // The same values as one [rows, 2d] tensor: gate then up in each row.
        let fused: Vec<f32> = (0..rows)
            .flat_map(|r| {
                g[r * d..(r + 1) * d]
                    .iter()
                    .chain(&u[r * d..(r + 1) * d])
                    .copied()
            })
            .collect();
        let tf = Tensor::from_f32(&gpu, &[rows, 2 * d], &fused).unwrap();
        let got = gpu.record(|rec| swiglu_fused(rec, &tf)).unwrap();
        assert_eq!(got.shape(), &[rows, d]);
        assert_close(
            &format!("swiglu_fused rows {rows} d {d}"),
            &got.read_f32(&gpu).unwrap(),
            &want,
            TOL_ACT,
        );
    }
}

#[test]
fn elementwise_matches_numpy_fixtures() {
    let gpu = gpu_with(Variant::Register);
    for (kind, act) in [
        ("gelu_erf", Activation::GeluErf),
        ("gelu_tanh", Activation::GeluTanh),
        ("silu", Activation::Silu),
    ] {
        for case in fixture_cases("norm_rope_softmax.json", kind) {
            let x = json_f32(&case, "x");
            let tx = Tensor::from_f32(&gpu, &[x.len()], &x).unwrap();
            let got = gpu.record(|rec| activation(rec, &tx, act)).unwrap();
            let label = format!("fixture {}", case["name"]);
            assert_close(
                &label,
                &got.read_f32(&gpu).unwrap(),
                &json_f64(&case, "expected"),
                TOL_ACT,
            );
        }
    }
    for case in fixture_cases("norm_rope_softmax.json", "swiglu_fused") {
        let shape = json_usize(&case, "shape");
        let tx = Tensor::from_f32(&gpu, &shape, &json_f32(&case, "gate_up")).unwrap();
        let got = gpu.record(|rec| swiglu_fused(rec, &tx)).unwrap();
        let label = format!("fixture {}", case["name"]);
        assert_close(
            &label,
            &got.read_f32(&gpu).unwrap(),
            &json_f64(&case, "expected"),
            TOL_ACT,
        );
    }
}

#[test]
fn elementwise_rejects_mismatched_shapes_with_the_sizes_named() {
    let gpu = gpu_with(Variant::Register);
    let a = Tensor::from_f32(&gpu, &[2, 3], &[0.0; 6]).unwrap();
    let b = Tensor::from_f32(&gpu, &[2, 4], &[0.0; 8]).unwrap();
    let msg = gpu.record(|rec| add(rec, &a, &b)).unwrap_err().to_string();
    assert!(
        msg.contains("[2, 3]") && msg.contains("[2, 4]") && msg.contains("[3]"),
        "{msg}"
    );
    assert!(
        msg.contains("kernels_elementwise.rs"),
        "error should name the caller: {msg}"
    );
    let msg = gpu
        .record(|rec| swiglu(rec, &a, &b))
        .unwrap_err()
        .to_string();
    assert!(msg.contains("[2, 3]") && msg.contains("[2, 4]"), "{msg}");
    let odd = Tensor::from_f32(&gpu, &[2, 3], &[0.0; 6]).unwrap();
    let msg = gpu
        .record(|rec| swiglu_fused(rec, &odd))
        .unwrap_err()
        .to_string();
    assert!(msg.contains("even") && msg.contains("[2, 3]"), "{msg}");
}
