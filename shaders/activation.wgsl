// Activation functions shared by every kernel family with an activation epilogue; launchers
// paste this file where a shader names the ACTIVATIONS placeholder. Codes match
// gpu::kernels::Activation.


const ACT_NONE: u32 = 0u;
const ACT_SILU: u32 = 1u;
const ACT_GELU_ERF: u32 = 2u;
const ACT_GELU_TANH: u32 = 3u;
const ACT_RELU: u32 = 4u;
const ACT_RELU6: u32 = 5u;

// WGSL has no erf. Abramowitz & Stegun 7.1.26: |error| < 1.5e-7, below f32 rounding of GELU.
fn erf_approx(x: f32) -> f32 {
    let s = sign(x);
    let z = abs(x);
    let t = 1.0 / (1.0 + 0.3275911 * z);
    let poly = t * (0.254829592 + t * (-0.284496736 + t * (1.421413741 + t * (-1.453152027 + t * 1.061405429))));
    return s * (1.0 - poly * exp(-z * z));
}

fn activate(x: f32, act: u32) -> f32 {
    switch act {
        case 1u: { return x / (1.0 + exp(-x)); }
        case 2u: { return 0.5 * x * (1.0 + erf_approx(x * 0.70710678118654752)); }
        case 3u: {
            // tanh of a large argument is inf/inf on some drivers: clamp where tanh is already +-1.
            let u = clamp(0.7978845608028654 * (x + 0.044715 * x * x * x), -15.0, 15.0);
            return 0.5 * x * (1.0 + tanh(u));
        }
        case 4u: { return max(x, 0.0); }
        case 5u: { return clamp(x, 0.0, 6.0); }
        default: { return x; }
    }
}

// d activate(x) / dx, for the backward of an activation from its input. GELU (erf) uses the
// same erf_approx as the forward: Φ(x) + x φ(x).
fn activate_grad(x: f32, act: u32) -> f32 {
    switch act {
        case 1u: {
            let s = 1.0 / (1.0 + exp(-x));
            return s * fma(x, 1.0 - s, 1.0);
        }
        case 2u: {
            let cdf = 0.5 * (1.0 + erf_approx(x * 0.70710678118654752));
            return fma(x, 0.3989422804014327 * exp(-0.5 * x * x), cdf);
        }
        case 3u: {
            let u = clamp(0.7978845608028654 * (x + 0.044715 * x * x * x), -15.0, 15.0);
            let t = tanh(u);
            let du = 0.7978845608028654 * (1.0 + 3.0 * 0.044715 * x * x);
            return 0.5 * (1.0 + t) + 0.5 * x * (1.0 - t * t) * du;
        }
        case 4u: { return select(0.0, 1.0, x > 0.0); }
        case 5u: { return select(0.0, 1.0, x > 0.0 && x < 6.0); }
        default: { return 1.0; }
    }
}
