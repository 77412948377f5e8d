//! Masked mean and max pooling over rows against f64 references on seeded inputs, with u32
//! and f32 masks, all-zero masks and no mask; plus the numpy fixtures.
mod common;

use common::*;
use navagent_gpu::gpu::kernels::pool::{max_pool, mean_pool};
use navagent_gpu::gpu::{Tensor, Variant};

/// A weighted sum of <= 300 rows in f32 and one division: ~1e-6 relative.
const TOL_MEAN: f64 = 1e-5;
/// Max picks an input element: exact, up to serde_json's last-ulp f64 parsing of fixtures.
const TOL_MAX: f64 = 1e-12;

/// (batch, rows, d): 1s, odd sizes, non-multiples of 4 (vec4) and of 64 (workgroup size).
const SHAPES: &[(usize, usize, usize)] = &[
    (1, 1, 1),
    (2, 3, 5),
    (3, 7, 8),
    (1, 33, 64),
    (4, 9, 67),
    (2, 300, 128),
];

/// The documented rule: kept rows have nonzero mask; mean = sum(m x) / sum(m); an entry with
/// sum(m) == 0 (mean) or no kept row (max) is zeros.
fn reference(x: &[f32], w: &[f64], batch: usize, rows: usize, d: usize, max: bool) -> Vec<f64> {
    let mut out = vec![0.0; batch * d];
    for b in 0..batch {
        for c in 0..d {
            let vals = (0..rows).map(|r| (w[b * rows + r], x[(b * rows + r) * d + c] as f64));
            out[b * d + c] = if max {
                vals.filter(|(w, _)| *w != 0.0)
                    .map(|(_, v)| v)
                    .fold(None, |m: Option<f64>, v| Some(m.map_or(v, |m| m.max(v))))
                    .unwrap_or(0.0)
            } else {
                let total: f64 = (0..rows).map(|r| w[b * rows + r]).sum();
                if total == 0.0 {
                    0.0
                } else {
                    vals.map(|(w, v)| w * v).sum::<f64>() / total
                }
            };
        }
    }
    out
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum MaskKind {
    None,
    U32,
    F32Weights,
}

fn run(variant: Setup, (batch, rows, d): (usize, usize, usize), kind: MaskKind, seed: u64) {
    let gpu = gpu_with(variant);
    let x = random(seed, batch * rows * d);
    let r = random(seed + 1, batch * rows);
    // About half the rows kept; the last batch entry keeps none.
    let keep: Vec<bool> = (0..batch * rows)
        .map(|i| r[i] > 0.0 && i / rows != batch - 1)
        .collect();
    let (w, tm): (Vec<f64>, Option<Tensor>) = match kind {
        MaskKind::None => (vec![1.0; batch * rows], None),
        MaskKind::U32 => {
            let m: Vec<u32> = keep.iter().map(|&k| k as u32 * 7).collect(); // any nonzero keeps
            (
                keep.iter().map(|&k| k as u8 as f64).collect(),
                Some(Tensor::from_u32(&gpu, &[batch, rows], &m).unwrap()),
            )
        }
        MaskKind::F32Weights => {
            let m: Vec<f32> = keep
                .iter()
                .zip(&r)
                .map(|(&k, &v)| if k { 0.25 + v } else { 0.0 })
                .collect();
            (
                to_f64(&m),
                Some(Tensor::from_f32(&gpu, &[batch, rows], &m).unwrap()),
            )
        }
    };
    let tx = Tensor::from_f32(&gpu, &[batch, rows, d], &x).unwrap();
    let (mean, max) = gpu
        .record(|rec| {
            Ok((
                mean_pool(rec, &tx, tm.as_ref())?,
                max_pool(rec, &tx, tm.as_ref())?,
            ))
        })
        .unwrap();
    assert_eq!(mean.shape(), &[batch, d]);
    let label = |op| {
        format!(
            "{op}[{}] batch {batch} rows {rows} d {d} mask {kind:?}",
            variant.name()
        )
    };
    assert_close(
        &label("mean_pool"),
        &mean.read_f32(&gpu).unwrap(),
        &reference(&x, &w, batch, rows, d, false),
        TOL_MEAN,
    );
    assert_close(
        &label("max_pool"),
        &max.read_f32(&gpu).unwrap(),
        &reference(&x, &w, batch, rows, d, true),
        TOL_MAX,
    );
}

#[test]
fn pools_match_f64_reference() {
    // Pool has one variant; run it on both devices so a forced variant never breaks it.
    for variant in VARIANTS {
        let mut seed = 4000;
        for &shape in SHAPES {
            for kind in [MaskKind::None, MaskKind::U32, MaskKind::F32Weights] {
                seed += 10;
                run(variant, shape, kind, seed);
            }
        }
    }
}

#[test]
fn an_all_zero_mask_gives_zeros_for_mean_and_max() {
    let gpu = gpu_with(Variant::Register);
    for d in [3, 8] {
        let tx = Tensor::from_f32(&gpu, &[1, 4, d], &random(9, 4 * d)).unwrap();
        let tm = Tensor::from_u32(&gpu, &[1, 4], &[0; 4]).unwrap();
        let (mean, max) = gpu
            .record(|rec| {
                Ok((
                    mean_pool(rec, &tx, Some(&tm))?,
                    max_pool(rec, &tx, Some(&tm))?,
                ))
            })
            .unwrap();
        assert!(mean.read_f32(&gpu).unwrap().iter().all(|&v| v == 0.0));
        assert!(max.read_f32(&gpu).unwrap().iter().all(|&v| v == 0.0));
    }
}

#[test]
fn pools_match_numpy_fixtures() {
    let gpu = gpu_with(Variant::Register);
    for (kind, max) in [("mean_pool", false), ("max_pool", true)] {
        for case in fixture_cases("norm_rope_softmax.json", kind) {
            let shape = json_usize(&case, "shape");
            let mask: Vec<u32> = json_usize(&case, "mask")
                .iter()
                .map(|&m| m as u32)
                .collect();
            let tx = Tensor::from_f32(&gpu, &shape, &json_f32(&case, "x")).unwrap();
            let tm = Tensor::from_u32(&gpu, &shape[..2], &mask).unwrap();
            let got = gpu
                .record(|rec| {
                    if max {
                        max_pool(rec, &tx, Some(&tm))
                    } else {
                        mean_pool(rec, &tx, Some(&tm))
                    }
                })
                .unwrap();
            let tol = if max { TOL_MAX } else { TOL_MEAN };
            let label = format!("fixture {}", case["name"]);
            assert_close(
                &label,
                &got.read_f32(&gpu).unwrap(),
                &json_f64(&case, "expected"),
                tol,
            );
        }
    }
}

#[test]
fn pools_reject_a_mask_of_the_wrong_shape() {
    let gpu = gpu_with(Variant::Register);
    let x = Tensor::from_f32(&gpu, &[2, 3, 4], &[0.0; 24]).unwrap();
    let m = Tensor::from_u32(&gpu, &[2, 4], &[1; 8]).unwrap();
    let msg = gpu
        .record(|rec| mean_pool(rec, &x, Some(&m)))
        .unwrap_err()
        .to_string();
    assert!(msg.contains("[2, 3]") && msg.contains("[2, 4]"), "{msg}");
    assert!(
        msg.contains("kernels_pool.rs"),
        "error should name the caller: {msg}"
    );
    let x2 = Tensor::from_f32(&gpu, &[3, 4], &[0.0; 12]).unwrap();
    let msg = gpu
        .record(|rec| max_pool(rec, &x2, None))
        .unwrap_err()
        .to_string();
    assert!(
        msg.contains("[batch, rows, d]") && msg.contains("[3, 4]"),
        "{msg}"
    );
}
