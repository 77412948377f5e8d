//! One launcher per shader file: checks shapes and dtypes, picks the variant, records.
//!
//! Conventions every launcher follows:
//! - binding 0 is a `#[repr(C)]` uniform of u32/f32 fields (padded to 16 bytes by the
//!   recorder), bindings 1.. are tensors in `KernelSpec::bindings` order;
//! - each entry point a launcher dispatches is declared once, as an `EntryPoint` constant
//!   (its name and its bindings' WGSL names and kinds; generated shaders build theirs from
//!   their description), and listed in the launcher's `ENTRY_POINTS` (or, where the bindings
//!   follow the define set, a function of it such as attention_backward's `entry_points`),
//!   which the WGSL variants test checks against naga's reflection of the shader;
//! - outputs are allocated with `Tensor::empty` (NaN-poisoned under test) and returned;
//! - shape/dtype guards run before anything is recorded and name the caller's location.
pub mod attention;
pub mod attention_backward;
mod attention_wgsl;
pub mod columns;
pub mod conv;
pub mod dropout;
pub mod elementwise;
pub mod embedding;
pub mod gcn;
pub mod gcn_backward;
mod gcn_in_edges;
pub mod gemv;
pub mod kv_store;
pub mod linear_input_grad;
pub mod lora;
pub mod map_decoder;
pub mod matmul;
pub mod matmul_backward;
mod matmul_backward_split;
mod matmul_operands;
pub mod norm;
pub mod optimizer;
pub mod panorama;
pub mod pool;
pub mod qkv_rope;
pub mod qmatmul;
mod qmatmul_wgsl;
pub mod rope;
pub mod softmax;
#[cfg(test)]
mod wgsl_variants;

/// Epilogue activations; the codes are the `ACT_*` constants of shaders/activation.wgsl.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Default)]
pub enum Activation {
    #[default]
    None = 0,
    Silu = 1,
    GeluErf = 2,
    GeluTanh = 3,
    Relu = 4,
    Relu6 = 5,
}

impl Activation {
    pub fn code(self) -> u32 {
        self as u32
    }

    /// The same function in f64, for references and host-side code.
    pub fn apply_f64(self, x: f64) -> f64 {
        match self {
            Activation::None => x,
            Activation::Silu => x / (1.0 + (-x).exp()),
            Activation::GeluErf => 0.5 * x * (1.0 + erf_f64(x / std::f64::consts::SQRT_2)),
            Activation::GeluTanh => {
                let u = (2.0 / std::f64::consts::PI).sqrt() * (x + 0.044715 * x * x * x);
                0.5 * x * (1.0 + u.tanh())
            }
            Activation::Relu => x.max(0.0),
            Activation::Relu6 => x.clamp(0.0, 6.0),
        }
    }
}

/// erf to ~1e-15 (series near zero, continued fraction beyond): an independent check on the
/// shader's 1.5e-7 approximation.
pub fn erf_f64(x: f64) -> f64 {
    let z = x.abs();
    let r = if z < 2.5 {
        // Maclaurin series.
        let mut term = z;
        let mut sum = z;
        let mut n = 0.0;
        while term.abs() > 1e-17 * sum.abs() {
            n += 1.0;
            term *= -z * z / n;
            sum += term / (2.0 * n + 1.0);
        }
        sum * 2.0 / std::f64::consts::PI.sqrt()
    } else {
        // erfc continued fraction (Lentz), converges fast for z >= 2.5.
        let mut f = z;
        let mut c = z;
        let mut d = 0.0;
        for i in 1..200 {
            let a = i as f64 / 2.0;
            d = z + a * d;
            d = 1.0 / d;
            c = z + a / c;
            let delta = c * d;
            f *= delta;
            if (delta - 1.0).abs() < 1e-16 {
                break;
            }
        }
        1.0 - (-z * z).exp() / (f * std::f64::consts::PI.sqrt())
    };
    r.copysign(x)
}

/// RoPE's angle range reduction, pasted where a shader says {{ROPE_ANGLE}}.
pub(crate) const ROPE_ANGLE_WGSL: &str = include_str!("../../../shaders/rope_angle.wgsl");

/// The shared activation snippet, pasted where a shader says {{ACTIVATIONS}}.
pub(crate) const ACTIVATIONS_WGSL: &str = include_str!("../../../shaders/activation.wgsl");

pub(crate) fn u32_of(n: usize, kernel: &'static str, what: &str) -> crate::gpu::GpuResult<u32> {
    u32::try_from(n).map_err(|_| {
        crate::gpu::error::shape_error(
            kernel,
            format!("{what} = {n} does not fit the kernel's 32-bit indices"),
        )
    })
}
