//! Backward of mean_pool (no mask, a u32 row mask, f32 row weights; an entry with no row
//! kept) against central differences of an f64 forward, on every device setup.
mod common;

use common::grad::{assert_close_at, central_difference_sampled, weighted_sum, FD_STEP};
use common::*;
use navagent_gpu::gpu::kernels::pool::mean_pool_backward;
use navagent_gpu::gpu::Tensor;

/// Mean pool is linear, so central differences are exact up to ~1e-9; what is left is the
/// f32 rounding of sums of <= 70 rows (~1e-7 relative).
const TOL: f64 = 1e-5;
/// Coordinates checked by FD per tensor: every one up to this many, else a seeded sample.
const FD_SAMPLES: usize = 96;

/// sum(m x) / sum(m) per batch entry in f64, zeros when sum(m) == 0.
fn mean_pool_f64(x: &[f64], m: &[f64], (batch, rows, d): (usize, usize, usize)) -> Vec<f64> {
    let mut out = vec![0.0; batch * d];
    for b in 0..batch {
        let total: f64 = m[b * rows..(b + 1) * rows].iter().sum();
        for r in 0..rows {
            for c in 0..d {
                if total != 0.0 {
                    out[b * d + c] += m[b * rows + r] * x[(b * rows + r) * d + c] / total;
                }
            }
        }
    }
    out
}

#[test]
fn mean_pool_backward_matches_finite_differences() {
    let shapes = [(1, 1, 1), (2, 3, 5), (3, 7, 8), (2, 70, 67)];
    for (si, &(batch, rows, d)) in shapes.iter().enumerate() {
        let seed = 600 + 10 * si as u64;
        let x = to_f64(&random(seed, batch * rows * d));
        let dy = random(seed + 1, batch * d);
        let r = random(seed + 2, batch * rows);
        // u32: about half the rows kept, the last entry none (when batch > 1); f32: weights.
        let keep = |i: usize| r[i] > 0.0 && (batch == 1 || i / rows != batch - 1);
        let u32_mask: Vec<u32> = (0..batch * rows).map(|i| keep(i) as u32 * 3).collect();
        let f32_mask: Vec<f32> = (0..batch * rows)
            .map(|i| keep(i) as u8 as f32 * (0.25 + r[i]))
            .collect();
        let masks = [
            ("none", vec![1.0; batch * rows]),
            (
                "u32",
                (0..batch * rows).map(|i| keep(i) as u8 as f64).collect(),
            ),
            ("f32", to_f64(&f32_mask)),
        ];
        for (kind, m) in masks {
            let loss = |v: &[f64]| weighted_sum(&mean_pool_f64(v, &m, (batch, rows, d)), &dy);
            let want = central_difference_sampled(&loss, &x, FD_STEP, FD_SAMPLES, seed + 3);
            for variant in VARIANTS {
                let gpu = gpu_with(variant);
                let tm = match kind {
                    "u32" => Some(Tensor::from_u32(&gpu, &[batch, rows], &u32_mask).unwrap()),
                    "f32" => Some(Tensor::from_f32(&gpu, &[batch, rows], &f32_mask).unwrap()),
                    _ => None,
                };
                let tdy = Tensor::from_f32(&gpu, &[batch, d], &dy).unwrap();
                let dx = gpu
                    .record(|rec| mean_pool_backward(rec, &tdy, rows, tm.as_ref()))
                    .unwrap();
                assert_eq!(dx.shape(), [batch, rows, d]);
                let label = format!("mean_pool dx {kind}[{}] {batch}x{rows}x{d}", variant.name());
                assert_close_at(&label, &dx.read_f32(&gpu).unwrap(), &want, TOL);
            }
        }
    }
}
