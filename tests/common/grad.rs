//! Gradient mode of the kernel harness: a backward kernel is checked against central finite
//! differences of an f64 CPU reference of its forward. The scalar checked is L = Σ w·y with
//! seeded weights w (so the upstream gradient dY is w, dense and sign-mixed).
#![allow(dead_code)]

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
