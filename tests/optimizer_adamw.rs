//! The device optimizer: AdamW steps (with and without global-norm clipping, weight decay on
//! and off, a scheduled lr) against an f64 AdamW written here and a float64 numpy fixture;
//! sum_of_squares against f64 and bit-identical on a repeat; fill_zero, add_scaled_in_place,
//! warmup_cosine_lr; guards that refuse bad calls before recording anything.
mod common;

use common::*;
use navagent_gpu::gpu::kernels::optimizer::{
    adamw_step, add_scaled_in_place, fill_zero, sum_of_squares, warmup_cosine_lr, AdamW,
};
use navagent_gpu::gpu::{Gpu, Recorder, Tensor};

/// Five f32 AdamW steps drift from f64 by a few ulp per step (the update is well conditioned:
/// m̂/sqrt(v̂) is O(1) and eps is far below sqrt(v̂) for these gradients). Measured <= 1.6e-7
/// against each tensor's scale (see [`assert_adamw_close`]).
const TOL_ADAMW: f64 = 1e-6;
/// All terms are positive, so the f32 sum's relative error is bounded by its depth (16 serial
/// + 8 tree + final) times 6e-8; in practice ~1e-7.
const TOL_SUMSQ: f64 = 1e-6;
/// y + s1·x1 + s2·x2 rounds twice per element in f32.
const TOL_AXPY: f64 = 1e-6;

/// Odd sizes, a vec4 size, and one past 64·256·4 so several partial sums and workgroups run.
const SIZES: &[usize] = &[1, 63, 1000, 70_001];
const STEPS: usize = 5;

/// One parameter tensor's state in the f64 reference.
#[derive(Clone)]
struct RefState {
    /// The starting parameters: the scale of the rounding in p, whatever p cancels to.
    p0: Vec<f64>,
    p: Vec<f64>,
    m: Vec<f64>,
    v: Vec<f64>,
}

/// torch.optim.AdamW (amsgrad off) on all tensors at 1-based `step`, gradients clipped first by
/// clip_grad_norm_(max_norm) over all of them when `max_norm` is given. Written from the torch
/// documentation's algorithm, in f64.
fn adamw_ref(
    states: &mut [RefState],
    grads: &[Vec<f32>],
    opt: &AdamW,
    lr: f64,
    step: u32,
    max_norm: Option<f64>,
) {
    let norm = grads
        .iter()
        .flatten()
        .map(|&g| (g as f64).powi(2))
        .sum::<f64>()
        .sqrt();
    let clip = max_norm.map_or(1.0, |mx| (mx / (norm + 1e-6)).min(1.0));
    let (b1, b2) = (opt.beta1 as f64, opt.beta2 as f64);
    let (eps, wd) = (opt.eps as f64, opt.weight_decay as f64);
    let bc1 = 1.0 - b1.powi(step as i32);
    let bc2 = 1.0 - b2.powi(step as i32);
    for (s, g) in states.iter_mut().zip(grads) {
        for i in 0..s.p.len() {
            let g = g[i] as f64 * clip;
            s.m[i] = b1 * s.m[i] + (1.0 - b1) * g;
            s.v[i] = b2 * s.v[i] + (1.0 - b2) * g * g;
            s.p[i] -= lr * wd * s.p[i];
            s.p[i] -= lr * (s.m[i] / bc1) / ((s.v[i] / bc2).sqrt() + eps);
        }
    }
}

/// Device tensors of one parameter: (param, grad, m, v).
struct DeviceState {
    p: Tensor,
    g: Tensor,
    m: Tensor,
    v: Tensor,
}

impl DeviceState {
    fn new(gpu: &Gpu, p: &[f32], m: &[f32], v: &[f32]) -> Self {
        let n = p.len();
        Self {
            p: Tensor::from_f32(gpu, &[n], p).unwrap(),
            g: Tensor::from_f32(gpu, &[n], &vec![0.0; n]).unwrap(),
            m: Tensor::from_f32(gpu, &[n], m).unwrap(),
            v: Tensor::from_f32(gpu, &[n], v).unwrap(),
        }
    }

    fn read(&self, gpu: &Gpu) -> [Vec<f32>; 3] {
        [&self.p, &self.m, &self.v].map(|t| t.read_f32(gpu).unwrap())
    }
}

/// One device step: upload grads, then sum_of_squares (when clipping) and adamw_step on every
/// tensor in one submission.
fn device_step(
    gpu: &Gpu,
    states: &[DeviceState],
    grads: &[Vec<f32>],
    opt: &AdamW,
    lr: f32,
    step: u32,
    max_norm: Option<f32>,
) {
    for (s, g) in states.iter().zip(grads) {
        s.g.write_f32(gpu, 0, g).unwrap();
    }
    gpu.record(|rec| {
        let sumsq = match max_norm {
            Some(_) => Some(sum_of_squares(
                rec,
                &states.iter().map(|s| &s.g).collect::<Vec<_>>(),
            )?),
            None => None,
        };
        let clip = sumsq.as_ref().zip(max_norm);
        for s in states {
            adamw_step(rec, &s.p, &s.g, &s.m, &s.v, opt, lr, step, clip)?;
        }
        Ok(())
    })
    .unwrap();
}

/// (weight decay, max_norm): clipping that binds, no clipping, clipping too loose to bind.
const CONFIGS: &[(f32, Option<f32>)] = &[(0.01, Some(1.0)), (0.0, None), (0.1, Some(1e4))];

/// Runs STEPS device steps from seeded state; returns the device's final [p, m, v] per tensor
/// and the f64 reference's.
fn run_adamw(
    gpu: &Gpu,
    seed: u64,
    wd: f32,
    max_norm: Option<f32>,
) -> (Vec<[Vec<f32>; 3]>, Vec<RefState>) {
    let opt = AdamW {
        weight_decay: wd,
        ..AdamW::default()
    };
    let p0: Vec<Vec<f32>> = SIZES
        .iter()
        .enumerate()
        .map(|(k, &n)| random(seed + k as u64, n))
        .collect();
    let zeros = |n: usize| vec![0.0f32; n];
    let dev: Vec<DeviceState> = p0
        .iter()
        .map(|p| DeviceState::new(gpu, p, &zeros(p.len()), &zeros(p.len())))
        .collect();
    let mut refs: Vec<RefState> = p0
        .iter()
        .map(|p| RefState {
            p0: to_f64(p),
            p: to_f64(p),
            m: vec![0.0; p.len()],
            v: vec![0.0; p.len()],
        })
        .collect();
    for s in 0..STEPS {
        // Steps 1..=5 of a 2-step warmup and cosine decay: a different lr every step.
        let lr = warmup_cosine_lr(s + 1, 2, STEPS + 1, 2e-2, 1e-3);
        let grads: Vec<Vec<f32>> = SIZES
            .iter()
            .enumerate()
            .map(|(k, &n)| random(seed + 100 * (s as u64 + 1) + k as u64, n))
            .collect();
        let step = s as u32 + 1;
        device_step(gpu, &dev, &grads, &opt, lr, step, max_norm);
        adamw_ref(
            &mut refs,
            &grads,
            &opt,
            lr as f64,
            step,
            max_norm.map(f64::from),
        );
    }
    (dev.iter().map(|d| d.read(gpu)).collect(), refs)
}

/// ‖got − want‖ / max(‖want‖, ‖scale‖) <= TOL_ADAMW; returns the error. A lone parameter or
/// first moment can cancel to near zero, where a relative error measures the cancellation,
/// not the kernel: f32 rounds at the scale of p0 (for p) and of sqrt(v), the RMS gradient the
/// sign-mixed sums in m are made of (for m).
#[track_caller]
fn assert_adamw_close(what: &str, got: &[f32], want: &[f64], scale: &[f64]) -> f64 {
    let norm = |x: &[f64]| x.iter().map(|v| v * v).sum::<f64>().sqrt();
    let rel = rel_frobenius(got, want);
    let err = rel * norm(want).max(1e-30) / norm(want).max(norm(scale)).max(1e-30);
    if !(err <= TOL_ADAMW) {
        // Reports the first NaN or the worst element.
        assert_close(what, got, want, 0.0);
    }
    err
}

#[test]
fn adamw_five_steps_match_f64_reference() {
    for variant in VARIANTS {
        let gpu = gpu_with(variant);
        for (c, &(wd, max_norm)) in CONFIGS.iter().enumerate() {
            let (got, want) = run_adamw(&gpu, 7000 + 1000 * c as u64, wd, max_norm);
            for ((g, w), n) in got.iter().zip(&want).zip(SIZES) {
                let label = |what| format!("{what} n {n} wd {wd} clip {max_norm:?} {variant:?}");
                let sqrt_v: Vec<f64> = w.v.iter().map(|x| x.sqrt()).collect();
                let e_p = assert_adamw_close(&label("param"), &g[0], &w.p, &w.p0);
                let e_m = assert_adamw_close(&label("m"), &g[1], &w.m, &sqrt_v);
                let e_v = assert_adamw_close(&label("v"), &g[2], &w.v, &w.v);
                eprintln!(
                    "{}: param {e_p:.2e} m {e_m:.2e} v {e_v:.2e}",
                    label("errors")
                );
            }
        }
    }
}

#[test]
fn adamw_is_deterministic() {
    let gpu = gpu_with(VARIANTS[0]);
    let bits = |r: &[[Vec<f32>; 3]]| -> Vec<u32> {
        r.iter().flatten().flatten().map(|x| x.to_bits()).collect()
    };
    let (first, _) = run_adamw(&gpu, 9100, 0.01, Some(1.0));
    let (second, _) = run_adamw(&gpu, 9100, 0.01, Some(1.0));
    assert!(
        bits(&first) == bits(&second),
        "two identical AdamW runs gave different bits"
    );
}

fn sumsq_device(gpu: &Gpu, tensors: &[Tensor]) -> f32 {
    let refs: Vec<&Tensor> = tensors.iter().collect();
    let out = gpu.record(|rec| sum_of_squares(rec, &refs)).unwrap();
    assert_eq!(out.shape(), &[1]);
    out.read_f32(gpu).unwrap()[0]
}

#[test]
fn sum_of_squares_matches_f64_and_repeats_bit_identical() {
    // Odd, vec4 and multi-chunk sizes up to 2M elements in one call; then 200 small tensors.
    let big: &[usize] = &[1, 3, 4, 63, 1000, 4097, 70_001, (1 << 20) + 5, 1 << 21];
    let many: Vec<usize> = (0..200).map(|k| 1 + (k * 37) % 501).collect();
    for variant in VARIANTS {
        let gpu = gpu_with(variant);
        for (c, sizes) in [big, &many[..], &[5][..]].iter().enumerate() {
            let data: Vec<Vec<f32>> = sizes
                .iter()
                .enumerate()
                .map(|(k, &n)| {
                    // Magnitudes from 0.1 to 10 so no one tensor dominates by scale alone.
                    let scale = 10f32.powf(k as f32 % 3.0 - 1.0);
                    let seed = 300 + 1000 * c as u64 + k as u64;
                    random(seed, n).iter().map(|v| v * scale).collect()
                })
                .collect();
            let tensors: Vec<Tensor> = data
                .iter()
                .map(|d| Tensor::from_f32(&gpu, &[d.len()], d).unwrap())
                .collect();
            let want: f64 = data.iter().flatten().map(|&x| (x as f64).powi(2)).sum();
            let got = sumsq_device(&gpu, &tensors);
            let label = format!("sum_of_squares over {} tensors {variant:?}", sizes.len());
            assert_close(&label, &[got], &[want], TOL_SUMSQ);
            eprintln!(
                "{label}: relative error {:.2e}",
                rel_frobenius(&[got], &[want])
            );
            let again = sumsq_device(&gpu, &tensors);
            assert_eq!(got.to_bits(), again.to_bits(), "{label}: repeat differs");
        }
    }
}

#[test]
fn fill_zero_and_add_scaled_in_place() {
    for variant in VARIANTS {
        let gpu = gpu_with(variant);
        for (c, &n) in [1, 7, 64, 1001, 70_001].iter().enumerate() {
            let seed = 500 + 10 * c as u64;
            let (y0, x1, x2) = (random(seed, n), random(seed + 1, n), random(seed + 2, n));
            let (s1, s2) = (0.75f32, -1.5f32);
            let y = Tensor::from_f32(&gpu, &[n], &y0).unwrap();
            // Same element count, another shape: accumulation only needs the count to agree.
            let tx1 = Tensor::from_f32(&gpu, &[1, n], &x1).unwrap();
            let tx2 = Tensor::from_f32(&gpu, &[n], &x2).unwrap();
            gpu.record(|rec| {
                add_scaled_in_place(rec, &y, &tx1, s1)?;
                add_scaled_in_place(rec, &y, &tx2, s2)
            })
            .unwrap();
            let want: Vec<f64> = (0..n)
                .map(|i| y0[i] as f64 + s1 as f64 * x1[i] as f64 + s2 as f64 * x2[i] as f64)
                .collect();
            let label = format!("add_scaled_in_place n {n} {variant:?}");
            assert_close(&label, &y.read_f32(&gpu).unwrap(), &want, TOL_AXPY);
            // A NaN-poisoned fresh tensor and the one just written both end all zero.
            let fresh = Tensor::empty(&gpu, &[n], navagent_gpu::gpu::DType::F32).unwrap();
            gpu.record(|rec| {
                fill_zero(rec, &y)?;
                fill_zero(rec, &fresh)
            })
            .unwrap();
            for t in [&y, &fresh] {
                let v = t.read_f32(&gpu).unwrap();
                assert!(
                    v.iter().all(|&x| x.to_bits() == 0),
                    "fill_zero n {n}: not all +0.0"
                );
            }
        }
    }
}

#[test]
fn warmup_cosine_lr_at_the_boundaries() {
    let (peak, min_lr) = (3e-4f32, 3e-5f32);
    let (warmup, total) = (10, 110);
    let lr = |s| warmup_cosine_lr(s, warmup, total, peak, min_lr);
    let close = |a: f32, b: f64| (a as f64 - b).abs() <= 1e-6 * b.abs().max(1e-12);
    assert_eq!(lr(0), 0.0, "warmup starts at 0");
    assert!(close(lr(5), peak as f64 / 2.0), "half-way up: {}", lr(5));
    assert!(
        close(lr(warmup), peak as f64),
        "peak at the warmup's end: {}",
        lr(warmup)
    );
    let mid = (peak as f64 + min_lr as f64) / 2.0;
    assert!(close(lr(60), mid), "half-way down is the mean: {}", lr(60));
    assert!(
        close(lr(total), min_lr as f64),
        "min at total: {}",
        lr(total)
    );
    assert!(close(lr(total + 50), min_lr as f64), "min after total");
    for s in 0..total {
        let (a, b) = (lr(s), lr(s + 1));
        let ok = if s < warmup { b > a } else { b <= a };
        assert!(
            ok,
            "not monotone between steps {s} and {}: {a} -> {b}",
            s + 1
        );
    }
    // Without warmup the first step is already at the peak.
    let no_warmup = warmup_cosine_lr(0, 0, 100, peak, min_lr);
    assert!(close(no_warmup, peak as f64), "no warmup: {no_warmup}");
}

/// A fixture field split into tensors of `sizes`.
fn split(flat: &[f64], sizes: &[usize]) -> Vec<Vec<f64>> {
    let mut at = 0;
    sizes
        .iter()
        .map(|&n| {
            at += n;
            flat[at - n..at].to_vec()
        })
        .collect()
}

fn narrow(v: &[f64]) -> Vec<f32> {
    v.iter().map(|&x| x as f32).collect()
}

#[test]
fn adamw_matches_numpy_fixture() {
    let gpu = gpu_with(VARIANTS[0]);
    for case in fixture_cases("adamw.json", "adamw") {
        let name = &case["name"];
        let num = |k: &str| {
            case[k]
                .as_f64()
                .unwrap_or_else(|| panic!("{name}: {k} is not a number"))
        };
        let sizes = json_usize(&case, "sizes");
        let total: usize = sizes.iter().sum();
        let opt = AdamW {
            lr: 0.0,
            beta1: num("beta1") as f32,
            beta2: num("beta2") as f32,
            eps: num("eps") as f32,
            weight_decay: num("weight_decay") as f32,
        };
        let max_norm = case["max_norm"].as_f64().map(|x| x as f32);
        let first_step = num("first_step") as u32;
        let [p0, m0, v0] = ["p0", "m0", "v0"].map(|k| split(&json_f64(&case, k), &sizes));
        let dev: Vec<DeviceState> = (0..sizes.len())
            .map(|k| DeviceState::new(&gpu, &narrow(&p0[k]), &narrow(&m0[k]), &narrow(&v0[k])))
            .collect();
        let lrs = json_f64(&case, "lrs");
        let grads = json_f64(&case, "grads");
        for (s, &lr) in lrs.iter().enumerate() {
            let g = split(&grads[s * total..(s + 1) * total], &sizes);
            let g: Vec<Vec<f32>> = g.iter().map(|x| narrow(x)).collect();
            let step = first_step + s as u32;
            device_step(&gpu, &dev, &g, &opt, lr as f32, step, max_norm);
        }
        let got: Vec<[Vec<f32>; 3]> = dev.iter().map(|d| d.read(&gpu)).collect();
        for (i, key) in ["expected_p", "expected_m", "expected_v"]
            .iter()
            .enumerate()
        {
            let want = json_f64(&case, key);
            let flat: Vec<f32> = got.iter().flat_map(|g| g[i].clone()).collect();
            let label = format!("fixture {name} {key}");
            assert_close(&label, &flat, &want, TOL_ADAMW);
            eprintln!("{label}: {:.2e}", rel_frobenius(&flat, &want));
        }
    }
    for case in fixture_cases("adamw.json", "sum_of_squares") {
        let sizes = json_usize(&case, "sizes");
        let tensors: Vec<Tensor> = split(&json_f64(&case, "x"), &sizes)
            .iter()
            .map(|x| Tensor::from_f32(&gpu, &[x.len()], &narrow(x)).unwrap())
            .collect();
        let got = sumsq_device(&gpu, &tensors);
        let label = format!("fixture {}", case["name"]);
        assert_close(&label, &[got], &json_f64(&case, "expected"), TOL_SUMSQ);
    }
}

/// The error of `f` on a fresh recorder, after checking nothing was recorded.
fn refused(gpu: &Gpu, f: impl FnOnce(&mut Recorder) -> navagent_gpu::gpu::GpuResult<()>) -> String {
    let mut rec = Recorder::new(gpu);
    let err = f(&mut rec).expect_err("a bad call must be refused");
    assert_eq!(rec.dispatch_count(), 0, "recorded before refusing: {err}");
    err.to_string()
}

#[test]
fn guards_name_the_tensors() {
    let gpu = gpu_with(VARIANTS[0]);
    let t = |n: usize| Tensor::from_f32(&gpu, &[n], &random(n as u64, n)).unwrap();
    let (p, g, m, v, short) = (t(8), t(8), t(8), t(8), t(7));
    let half = Tensor::from_f32_as_f16(&gpu, &[8], &random(1, 8)).unwrap();
    let opt = AdamW::default();
    let cases: Vec<(&str, String, &[&str])> = vec![
        (
            "grad shape",
            refused(&gpu, |r| {
                adamw_step(r, &p, &short, &m, &v, &opt, 1e-3, 1, None)
            }),
            &["grad", "param", "[7]", "[8]"],
        ),
        (
            "v dtype",
            refused(&gpu, |r| {
                adamw_step(r, &p, &g, &m, &half, &opt, 1e-3, 1, None)
            }),
            &["v Tensor([8], f16)", "f32"],
        ),
        (
            "m aliases param",
            refused(&gpu, |r| adamw_step(r, &p, &g, &p, &v, &opt, 1e-3, 1, None)),
            &["param and m share"],
        ),
        (
            "step 0",
            refused(&gpu, |r| adamw_step(r, &p, &g, &m, &v, &opt, 1e-3, 0, None)),
            &["1-based"],
        ),
        (
            "clip sumsq shape",
            refused(&gpu, |r| {
                adamw_step(r, &p, &g, &m, &v, &opt, 1e-3, 1, Some((&short, 1.0)))
            }),
            &["sumsq", "[7]", "f32 [1]"],
        ),
        (
            "sum_of_squares dtype",
            refused(&gpu, |r| sum_of_squares(r, &[&p, &half]).map(|_| ())),
            &["tensors[1]", "f16"],
        ),
        (
            "add_scaled count",
            refused(&gpu, |r| add_scaled_in_place(r, &p, &short, 1.0)),
            &["y Tensor([8], f32)", "x Tensor([7], f32)"],
        ),
        (
            "fill_zero dtype",
            refused(&gpu, |r| fill_zero(r, &half)),
            &["f16", "f32"],
        ),
    ];
    for (what, msg, needles) in cases {
        for needle in needles {
            assert!(msg.contains(needle), "{what}: {msg:?} lacks {needle:?}");
        }
        assert!(
            msg.contains("optimizer"),
            "{what}: {msg:?} lacks the kernel"
        );
    }
}
