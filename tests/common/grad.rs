//! Gradient mode of the kernel harness: a backward kernel is checked against central finite
//! differences of an f64 CPU reference of its forward. The scalar checked is L = Σ w·y with
//! seeded weights w (so the upstream gradient dY is w, dense and sign-mixed).
#![allow(dead_code)]

use navagent_gpu::gpu::{Gpu, GpuResult, Recorder, Tensor};
use navagent_gpu::rng::SplitMix64;

use super::{assert_close, rel_frobenius};

/// Central differences of `f` at `x` with step `h`: ∂f/∂x_i ≈ (f(x + h e_i) − f(x − h e_i)) / 2h.
/// In f64 with h ~ 1e-5 the truncation error is O(h²) and the rounding error O(1e-16 / h), both
/// far below the 1e-4..1e-5 relative tolerances an f32 kernel is held to.
pub fn central_difference(f: &dyn Fn(&[f64]) -> f64, x: &[f64], h: f64) -> Vec<f64> {
    let mut probe = x.to_vec();
    (0..x.len())
        .map(|i| {
            let orig = probe[i];
            probe[i] = orig + h;
            let up = f(&probe);
            probe[i] = orig - h;
            let down = f(&probe);
            probe[i] = orig;
            (up - down) / (2.0 * h)
        })
        .collect()
}

/// L = Σ_i w_i y_i: the scalar whose gradient with respect to y is exactly w.
pub fn weighted_sum(y: &[f64], w: &[f32]) -> f64 {
    assert_eq!(y.len(), w.len(), "weighted_sum: lengths differ");
    y.iter().zip(w).map(|(&a, &b)| a * b as f64).sum()
}

/// The default finite-difference step for inputs of order 1.
pub const FD_STEP: f64 = 1e-5;

/// Reference gradient values at some coordinates: (indices, values).
pub type Sampled = (Vec<usize>, Vec<f64>);

/// Central differences of `loss` at `samples` seeded coordinates of `x` (one per stride, so
/// distinct: a repeat would overwrite its own probe), or at every one when x has no more.
pub fn central_difference_sampled(
    loss: &dyn Fn(&[f64]) -> f64,
    x: &[f64],
    h: f64,
    samples: usize,
    seed: u64,
) -> Sampled {
    let idx: Vec<usize> = if x.len() <= samples {
        (0..x.len()).collect()
    } else {
        let mut rng = SplitMix64::new(seed);
        let stride = x.len() / samples;
        (0..samples)
            .map(|k| k * stride + (rng.next_f64() * stride as f64) as usize)
            .collect()
    };
    let sub: Vec<f64> = idx.iter().map(|&i| x[i]).collect();
    let probe = |s: &[f64]| {
        let mut full = x.to_vec();
        for (&i, &v) in idx.iter().zip(s) {
            full[i] = v;
        }
        loss(&full)
    };
    let grads = central_difference(&probe, &sub, h);
    (idx, grads)
}

/// Reference values at every coordinate.
pub fn every(want: Vec<f64>) -> Sampled {
    ((0..want.len()).collect(), want)
}

/// The device's gradient at the sampled coordinates against the reference there.
#[track_caller]
pub fn assert_close_at(label: &str, got: &[f32], (idx, want): &Sampled, tol: f64) {
    let got: Vec<f32> = idx.iter().map(|&i| got[i]).collect();
    eprintln!("{label}: rel err {:.2e}", rel_frobenius(&got, want));
    assert_close(label, &got, want, tol);
}

/// An f32 upload, unwrapped (inputs of a gradient check).
pub fn upload(gpu: &Gpu, shape: &[usize], data: &[f32]) -> Tensor {
    Tensor::from_f32(gpu, shape, data).unwrap()
}

/// One recorded submission, unwrapped.
pub fn run<T>(gpu: &Gpu, f: impl FnOnce(&mut Recorder) -> GpuResult<T>) -> T {
    gpu.record(f).unwrap()
}

/// A tensor's values, unwrapped.
pub fn read(gpu: &Gpu, t: &Tensor) -> Vec<f32> {
    t.read_f32(gpu).unwrap()
}
