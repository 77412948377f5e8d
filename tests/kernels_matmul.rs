//! matmul and gemv against an f64 CPU reference on seeded random inputs, over shapes that
//! include 1, odd sizes and non-multiples of every tile (4, 8, 32, 64), for both variants.
mod common;

use common::*;
use navagent_gpu::gpu::kernels::gemv::gemv;
use navagent_gpu::gpu::kernels::matmul::{matmul, MatmulOptions};
use navagent_gpu::gpu::kernels::Activation;
use navagent_gpu::gpu::{Tensor, Variant};

/// f32 accumulation over k <= 300 of values in [-1,1) stays near 1e-6 relative.
const TOL_F32: f64 = 2e-5;
/// f16 B is compared against the f16-rounded reference, so only accumulation error remains;
/// against the unrounded f32 inputs the error would be ~1e-3.
const TOL_F16: f64 = 2e-5;

const SHAPES: &[(usize, usize, usize, usize)] = &[
    // (batch, m, k, n)
    (1, 1, 1, 1),
    (1, 2, 3, 5),
    (1, 7, 13, 9),
    (1, 33, 17, 65),
    (1, 64, 64, 64),
    (2, 65, 40, 31),
    (3, 5, 96, 72),
    (1, 129, 257, 67),
];

struct Case {
    batch: usize,
    m: usize,
    k: usize,
    n: usize,
    transpose_b: bool,
    f16_b: bool,
    batched_b: bool,
    bias: bool,
    act: Activation,
}

fn run_case(variant: Setup, c: &Case, seed: u64) {
    let gpu = gpu_with(variant);
    let nb = if c.batched_b { c.batch } else { 1 };
    let a = random(seed, c.batch * c.m * c.k);
    let mut b = random(seed + 1, nb * c.k * c.n); // logical [nb, k, n]
    if c.f16_b {
        b = round_f16(&b);
    }
    let bias = random(seed + 2, c.n);
    // Reference.
    let mut want = Vec::new();
    for z in 0..c.batch {
        let az = to_f64(&a[z * c.m * c.k..(z + 1) * c.m * c.k]);
        let bz_i = if c.batched_b { z } else { 0 };
        let bz = to_f64(&b[bz_i * c.k * c.n..(bz_i + 1) * c.k * c.n]);
        let mut cz = matmul_f64(&az, &bz, c.m, c.k, c.n);
        for (i, v) in cz.iter_mut().enumerate() {
            let x = if c.bias {
                *v + bias[i % c.n] as f64
            } else {
                *v
            };
            *v = c.act.apply_f64(x);
        }
        want.extend(cz);
    }
    // Device layout of B.
    let b_dev: Vec<f32> = if c.transpose_b {
        (0..nb)
            .flat_map(|z| transpose(&b[z * c.k * c.n..(z + 1) * c.k * c.n], c.k, c.n))
            .collect()
    } else {
        b.clone()
    };
    let b_shape: Vec<usize> = match (c.batched_b, c.transpose_b) {
        (true, true) => vec![nb, c.n, c.k],
        (true, false) => vec![nb, c.k, c.n],
        (false, true) => vec![c.n, c.k],
        (false, false) => vec![c.k, c.n],
    };
    let ta = Tensor::from_f32(&gpu, &[c.batch, c.m, c.k], &a).unwrap();
    // As the models upload weights (a texture copy on the register device).
    let tb = if c.f16_b {
        Tensor::from_f32_as_f16(&gpu, &b_shape, &b_dev).unwrap()
    } else {
        Tensor::from_f32(&gpu, &b_shape, &b_dev).unwrap()
    }
    .into_weight(&gpu);
    let tbias = Tensor::from_f32(&gpu, &[c.n], &bias).unwrap();
    let opts = MatmulOptions {
        transpose_b: c.transpose_b,
        activation: c.act,
    };
    let out = gpu
        .record(|rec| matmul(rec, &ta, &tb, c.bias.then_some(&tbias), opts))
        .unwrap();
    assert_eq!(out.shape(), &[c.batch, c.m, c.n]);
    let got = out.read_f32(&gpu).unwrap();
    let tol = if c.f16_b { TOL_F16 } else { TOL_F32 };
    let label = format!(
        "matmul[{}] batch {} m {} k {} n {} transpose_b {} f16 {} batched_b {} bias {} {:?}",
        variant.name(),
        c.batch,
        c.m,
        c.k,
        c.n,
        c.transpose_b,
        c.f16_b,
        c.batched_b,
        c.bias,
        c.act
    );
    assert_close(&label, &got, &want, tol);
}

fn sweep(variant: Setup) {
    let mut seed = 100;
    for &(batch, m, k, n) in SHAPES {
        for transpose_b in [false, true] {
            for f16_b in [false, true] {
                seed += 10;
                let c = Case {
                    batch,
                    m,
                    k,
                    n,
                    transpose_b,
                    f16_b,
                    batched_b: batch > 1 && seed % 20 == 0,
                    bias: false,
                    act: Activation::None,
                };
                run_case(variant, &c, seed);
            }
        }
    }
}

#[test]
fn matmul_register_variant_matches_f64_reference() {
    sweep(Setup::Register);
}

#[test]
fn matmul_workgroup_variant_matches_f64_reference() {
    sweep(Setup::Workgroup);
}

#[test]
fn matmul_register_variant_without_texel_copies_matches_f64_reference() {
    sweep(Setup::RegisterNoTexels);
}

#[test]
fn matmul_batched_b_and_epilogues_match_reference() {
    let acts = [
        Activation::None,
        Activation::Silu,
        Activation::GeluErf,
        Activation::GeluTanh,
        Activation::Relu,
        Activation::Relu6,
    ];
    for variant in VARIANTS {
        for (i, act) in acts.iter().enumerate() {
            let c = Case {
                batch: 3,
                m: 9,
                k: 20,
                n: 12,
                transpose_b: i % 2 == 1,
                f16_b: false,
                batched_b: true,
                bias: true,
                act: *act,
            };
            run_case(variant, &c, 900 + i as u64);
            // A Linear layer (shared B [n, k], k a multiple of 32): the register device sends
            // it to the qmatmul kernel with the bias/activation epilogue.
            let linear = Case {
                batch: 2,
                m: 9,
                k: 64,
                n: 12,
                transpose_b: true,
                f16_b: i % 2 == 1,
                batched_b: false,
                bias: true,
                act: *act,
            };
            run_case(variant, &linear, 950 + i as u64);
        }
    }
}

#[test]
fn gemv_matches_reference_for_every_layout() {
    for variant in VARIANTS {
        let gpu = gpu_with(variant);
        let mut seed = 5000;
        for &(k, n) in &[(1, 1), (3, 7), (16, 5), (64, 300), (257, 129), (576, 1536)] {
            for transpose_b in [false, true] {
                for f16_b in [false, true] {
                    seed += 3;
                    let x = random(seed, k);
                    let mut b = random(seed + 1, k * n);
                    if f16_b {
                        b = round_f16(&b);
                    }
                    let bias = random(seed + 2, n);
                    let mut want = matmul_f64(&to_f64(&x), &to_f64(&b), 1, k, n);
                    for (j, v) in want.iter_mut().enumerate() {
                        *v = Activation::Silu.apply_f64(*v + bias[j] as f64);
                    }
                    let (b_dev, shape) = if transpose_b {
                        (transpose(&b, k, n), [n, k])
                    } else {
                        (b.clone(), [k, n])
                    };
                    let tb = if f16_b {
                        Tensor::from_f32_as_f16(&gpu, &shape, &b_dev)
                    } else {
                        Tensor::from_f32(&gpu, &shape, &b_dev)
                    }
                    .unwrap();
                    let tx = Tensor::from_f32(&gpu, &[k], &x).unwrap();
                    let tbias = Tensor::from_f32(&gpu, &[n], &bias).unwrap();
                    let opts = MatmulOptions {
                        transpose_b,
                        activation: Activation::Silu,
                    };
                    let out = gpu
                        .record(|rec| gemv(rec, &tx, &tb, Some(&tbias), opts))
                        .unwrap();
                    assert_eq!(out.shape(), &[n]);
                    let label = format!(
                        "gemv[{}] k {k} n {n} transpose_b {transpose_b} f16 {f16_b}",
                        variant.name()
                    );
                    assert_close(&label, &out.read_f32(&gpu).unwrap(), &want, TOL_F32);
                }
            }
        }
    }
}

#[test]
fn matmul_rejects_mismatched_shapes_with_the_sizes_named() {
    let gpu = gpu_with(Variant::Register);
    let a = Tensor::from_f32(&gpu, &[2, 3], &[0.0; 6]).unwrap();
    let b = Tensor::from_f32(&gpu, &[4, 5], &[0.0; 20]).unwrap();
    let err = gpu
        .record(|rec| matmul(rec, &a, &b, None, MatmulOptions::default()))
        .unwrap_err();
    let msg = err.to_string();
    assert!(msg.contains("k = 3") && msg.contains("k = 4"), "{msg}");
    assert!(
        msg.contains("kernels_matmul.rs"),
        "error should name the caller: {msg}"
    );
}

#[test]
fn matmul_and_gemv_match_numpy_fixtures() {
    for variant in VARIANTS {
        let gpu = gpu_with(variant);
        for c in fixture_cases("matmul_gemv.json", "matmul") {
            let dims = |k: &str| c[k].as_u64().unwrap() as usize;
            let flag = |k: &str| c[k].as_bool().unwrap();
            let (batch, m, k, n) = (dims("batch"), dims("m"), dims("k"), dims("n"));
            let (transpose_b, f16_b, batched_b) =
                (flag("transpose_b"), flag("f16_b"), flag("batched_b"));
            let act = match c["activation"].as_str().unwrap() {
                "none" => Activation::None,
                "silu" => Activation::Silu,
                "gelu_erf" => Activation::GeluErf,
                "gelu_tanh" => Activation::GeluTanh,
                "relu" => Activation::Relu,
                "relu6" => Activation::Relu6,
                other => panic!("unknown activation {other}"),
            };
            let mut b_shape = if transpose_b { vec![n, k] } else { vec![k, n] };
            if batched_b {
                b_shape.insert(0, batch);
            }
            let a = Tensor::from_f32(&gpu, &[batch, m, k], &json_f32(&c, "a")).unwrap();
            let b_vals = json_f32(&c, "b");
            let b = if f16_b {
                Tensor::from_f32_as_f16(&gpu, &b_shape, &b_vals)
            } else {
                Tensor::from_f32(&gpu, &b_shape, &b_vals)
            }
            .unwrap()
            .into_weight(&gpu);
            let bias = Tensor::from_f32(&gpu, &[n], &json_f32(&c, "bias_values")).unwrap();
            let opts = MatmulOptions {
                transpose_b,
                activation: act,
            };
            let out = gpu
                .record(|rec| matmul(rec, &a, &b, flag("bias").then_some(&bias), opts))
                .unwrap();
            let label = format!("numpy fixture {} [{}]", c["name"], variant.name());
            assert_close(
                &label,
                &out.read_f32(&gpu).unwrap(),
                &json_f64(&c, "out"),
                TOL_F32,
            );
        }
    }
}
