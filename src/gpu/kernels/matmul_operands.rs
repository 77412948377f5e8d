//! What the matmul and GEMV launchers share: the options, the shaders' Params, how B is read
//! by dtype, and the operand checks. Below both, so that matmul can hand one-row products to
//! gemv without the two importing each other.
use super::{Activation, ACTIVATIONS_WGSL};
use crate::gpu::error::{guard, GpuResult};
use crate::gpu::{DType, Tensor};

#[derive(Clone, Copy, Debug, Default)]
pub struct MatmulOptions {
    /// B is stored [n, k] (a Linear layer's weight) instead of [k, n].
    pub transpose_b: bool,
    pub activation: Activation,
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
pub(crate) struct MatmulParams {
    pub m: u32,
    pub n: u32,
    pub k: u32,
    pub batch: u32,
    pub a_batch: u32,
    pub b_batch: u32,
    pub b_stride_k: u32,
    pub b_stride_n: u32,
    pub has_bias: u32,
    pub act: u32,
    pub _pad: [u32; 2],
}

/// The WGSL that reads one B element, by B's dtype.
pub(crate) fn b_defines(dtype: DType) -> Vec<(&'static str, String)> {
    let (word, load) = match dtype {
        DType::F16 => ("u32", "return unpack2x16float(b[i >> 1u])[i & 1u];"),
        _ => ("f32", "return b[i];"),
    };
    vec![
        ("B_WORD", word.to_string()),
        ("B_LOAD", load.to_string()),
        ("ACTIVATIONS", ACTIVATIONS_WGSL.to_string()),
    ]
}

/// Shapes resolved from the operands, shared with the GEMV launcher.
pub(crate) struct ProductShape {
    pub batch: usize,
    pub m: usize,
    pub k: usize,
    pub n: usize,
    pub b_batched: bool,
    pub out_shape: Vec<usize>,
}

#[track_caller]
pub(crate) fn check_operands(
    kernel: &'static str,
    a: &Tensor,
    b: &Tensor,
    bias: Option<&Tensor>,
    transpose_b: bool,
) -> GpuResult<ProductShape> {
    guard(a.dtype() == DType::F32, kernel, || {
        format!("A must be f32, got {a:?}")
    })?;
    guard(matches!(b.dtype(), DType::F32 | DType::F16), kernel, || {
        format!("B must be f32 or f16, got {b:?}")
    })?;
    guard(a.rank() >= 2, kernel, || {
        format!("A must be [.., m, k], got {a:?}")
    })?;
    guard(b.rank() == 2 || b.rank() == 3, kernel, || {
        format!("B must be [k, n], [n, k] or batched [batch, .., ..], got {b:?}")
    })?;
    let m = a.dim(-2);
    let k = a.dim(-1);
    let batch: usize = a.shape()[..a.rank() - 2].iter().product();
    let (bk, n) = if transpose_b {
        (b.dim(-1), b.dim(-2))
    } else {
        (b.dim(-2), b.dim(-1))
    };
    guard(bk == k, kernel, || {
        format!("inner sizes differ: A {a:?} has k = {k}, B {b:?} (transpose_b = {transpose_b}) has k = {bk}")
    })?;
    let b_batched = b.rank() == 3;
    if b_batched {
        guard(b.dim(0) == batch, kernel, || {
            format!(
                "B {b:?} has batch {} but A {a:?} has batch {batch}",
                b.dim(0)
            )
        })?;
    }
    if let Some(bias) = bias {
        guard(
            bias.dtype() == DType::F32 && bias.numel() == n,
            kernel,
            || format!("bias must be f32 with n = {n} elements, got {bias:?}"),
        )?;
    }
    let mut out_shape = a.shape()[..a.rank() - 1].to_vec();
    out_shape.push(n);
    Ok(ProductShape {
        batch,
        m,
        k,
        n,
        b_batched,
        out_shape,
    })
}
