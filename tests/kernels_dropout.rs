//! Dropout (PEFT's `lora_dropout`): the mask and values against the numpy fixture
//! (scripts/reference/dropout_fixtures.py), the backward (the same call on dY) against central
//! differences of an f64 forward, the keep rate, and the guards.
mod common;

use common::grad::{central_difference, weighted_sum, FD_STEP};
use common::*;
use navagent_gpu::gpu::kernels::dropout::{dropout, DropoutMask};
use navagent_gpu::gpu::{GpuError, Tensor};

/// One f32 multiply (and one add when accumulating) per element.
const TOL: f64 = 1e-6;

#[test]
fn masks_and_values_match_numpy() {
    for setup in VARIANTS {
        let gpu = gpu_with(setup);
        for case in fixture_cases("dropout.json", "dropout") {
            let name = format!("{} ({})", case["name"].as_str().unwrap(), setup.name());
            let seed: u64 = case["seed"].as_str().unwrap().parse().unwrap();
            let p = case["p"].as_f64().unwrap() as f32;
            let mask = DropoutMask::new(p, seed);
            assert_eq!(
                mask.key as u64,
                case["key"].as_u64().unwrap(),
                "{name}: key"
            );
            let x_host = json_f32(&case, "x");
            let kept = json_usize(&case, "kept");
            for (i, &k) in kept.iter().enumerate() {
                assert_eq!(
                    mask.factor(i as u32) != 0.0,
                    k == 1,
                    "{name}: host mask at {i}"
                );
            }
            let x = Tensor::from_f32(&gpu, &[x_host.len()], &x_host).unwrap();
            let into = case.get("into").map(|_| {
                let y0 = json_f32(&case, "into");
                Tensor::from_f32(&gpu, &[y0.len()], &y0).unwrap()
            });
            let y = gpu
                .record(|rec| dropout(rec, &x, mask, into.as_ref()))
                .unwrap()
                .read_f32(&gpu)
                .unwrap();
            assert_close(&name, &y, &json_f64(&case, "y"), TOL);
            if into.is_none() {
                for (i, (&v, &k)) in y.iter().zip(&kept).enumerate() {
                    assert_eq!(v != 0.0, k == 1, "{name}: device mask at {i}");
                }
            }
        }
    }
}

/// L = Σ w·dropout(x): its gradient is dropout(w) with the same mask, as the backward uses.
#[test]
fn backward_is_the_same_mask_by_central_differences() {
    let gpu = gpu_with(VARIANTS[0]);
    let n = 203;
    let mask = DropoutMask::new(0.25, 99);
    let x = to_f64(&random(1, n));
    let w = random(2, n);
    let forward = |x: &[f64]| -> f64 {
        let y: Vec<f64> = (0..n)
            .map(|i| x[i] * mask.factor(i as u32) as f64)
            .collect();
        weighted_sum(&y, &w)
    };
    let want = central_difference(&forward, &x, FD_STEP);
    let dy = Tensor::from_f32(&gpu, &[n], &w).unwrap();
    let dx = gpu
        .record(|rec| dropout(rec, &dy, mask, None))
        .unwrap()
        .read_f32(&gpu)
        .unwrap();
    assert_close("dropout backward", &dx, &want, 1e-5);
}

#[test]
fn keeps_one_minus_p_and_keys_differ() {
    let gpu = gpu_with(VARIANTS[0]);
    let n = 1 << 18;
    let ones = Tensor::from_f32(&gpu, &[n], &vec![1.0; n]).unwrap();
    let run = |mask| {
        gpu.record(|rec| dropout(rec, &ones, mask, None))
            .unwrap()
            .read_f32(&gpu)
            .unwrap()
    };
    for p in [0.05f32, 0.1, 0.5] {
        let y = run(DropoutMask::new(p, 5));
        let kept = y.iter().filter(|&&v| v != 0.0).count() as f64 / n as f64;
        let sigma = ((p * (1.0 - p)) as f64 / n as f64).sqrt();
        assert!(
            (kept - (1.0 - p as f64)).abs() < 5.0 * sigma,
            "p {p}: kept {kept}"
        );
        // Inverted dropout keeps the expectation: the mean stays 1 within the same bound.
        let mean = y.iter().map(|&v| v as f64).sum::<f64>() / n as f64;
        assert!(
            (mean - 1.0).abs() < 5.0 * sigma / (1.0 - p as f64),
            "p {p}: mean {mean}"
        );
    }
    let a = run(DropoutMask::new(0.1, 5));
    let b = run(DropoutMask::new(0.1, 6));
    let c = run(DropoutMask::new(0.1, 5 | 1 << 40));
    let same = |u: &[f32], v: &[f32]| u.iter().zip(v).filter(|(x, y)| x == y).count();
    assert_eq!(same(&a, &run(DropoutMask::new(0.1, 5))), n);
    // Two independent masks at p = 0.1 agree on ~82 % of elements, not all.
    for other in [&b, &c] {
        let agree = same(&a, other) as f64 / n as f64;
        assert!((agree - 0.82).abs() < 0.01, "agreement {agree}");
    }
}

#[test]
fn p_zero_is_the_input_and_bad_arguments_are_refused() {
    let gpu = gpu_with(VARIANTS[0]);
    let x = Tensor::from_f32(&gpu, &[2, 3], &[1.0, -2.0, 3.0, 4.0, 5.0, 6.0]).unwrap();
    let y = gpu
        .record(|rec| dropout(rec, &x, DropoutMask::new(0.0, 1), None))
        .unwrap();
    assert_eq!(y.read_f32(&gpu).unwrap(), x.read_f32(&gpu).unwrap());
    for p in [1.0f32, -0.1, f32::NAN, 1.5] {
        let e = gpu
            .record(|rec| dropout(rec, &x, DropoutMask::new(p, 1), None))
            .unwrap_err();
        assert!(
            matches!(
                &e,
                GpuError::Shape {
                    kernel: "dropout",
                    ..
                }
            ) && e.to_string().contains("[0, 1)"),
            "p {p}: {e}"
        );
    }
    let wrong = Tensor::from_f32(&gpu, &[3, 2], &[0.0; 6]).unwrap();
    let e = gpu
        .record(|rec| dropout(rec, &x, DropoutMask::new(0.5, 1), Some(&wrong)))
        .unwrap_err();
    assert!(
        e.to_string().contains("into must be f32 of x's shape"),
        "{e}"
    );
}
