//! Launchers for shaders/matmul_backward.wgsl: the products of a Linear layer's backward pass.
//! For Y = X·Wᵀ: dX = dY·W ([`matmul_product`], or [`linear_input_grad`] for a frozen,
//! possibly quantized W) and dW += dYᵀ·X ([`matmul_product`] with `transpose_a` and
//! `accumulate`). Arithmetic is f32 (weights expanded to f32, f32 accumulation).
//! linear_input_grad's launcher and generated kernel live in gpu::kernels::linear_input_grad.
//!
//! A product with few output tiles but a long reduction (the LM head's dH = dLogits·E: a few
//! rows, 49,152 terms) splits the reduction into ranges that run side by side and writes
//! partial sums, which a second dispatch adds up (see the shader's header).
pub use super::linear_input_grad::linear_input_grad;
use super::linear_input_grad::record_linear;
use super::matmul_backward_split::{
    check_accumulate, defines, run_split, split_reduction, ProductParams, KERNEL, SOURCE,
    TARGET_WORKGROUPS, VARIANT_FAMILY,
};
use super::u32_of;
use crate::gpu::error::{guard, GpuResult};
use crate::gpu::{DType, Defines, EntryPoint, KernelSpec, Recorder, Slot, Tensor, Variant};

const PRODUCT: &[Slot] = &[Slot::read("a"), Slot::read("b"), Slot::read_write("c")];
const PRODUCT_WORKGROUP: EntryPoint = EntryPoint::new("product_workgroup", PRODUCT);
const PRODUCT_REGISTER: EntryPoint = EntryPoint::new("product_register", PRODUCT);
/// The entry points of shaders/matmul_backward.wgsl with given defines, for the WGSL variants
/// test (linear_input_grad's is generated: gpu::kernels::linear_input_grad).
#[cfg(test)]
pub(super) const ENTRY_POINTS: &[EntryPoint] = &[
    PRODUCT_WORKGROUP,
    PRODUCT_REGISTER,
    super::matmul_backward_split::REDUCE_SPLITS,
];

/// Reduction terms per workgroup tile of product_workgroup (the shader's TILE_K).
const TILE_K: usize = 16;
/// Products with at most this many rows of C are skinny: a 64-row workgroup tile would be
/// mostly idle, so they take register tiles (and the linear kernel, for A·B untransposed).
const SKINNY_ROWS: usize = 16;

/// How [`matmul_product`] reads its operands.
#[derive(Clone, Copy, Debug, Default)]
pub struct ProductOptions {
    /// A is stored [k, m] (op(A) = Aᵀ), e.g. dY [rows, out] for dW = dYᵀ·X.
    pub transpose_a: bool,
    /// B is stored [n, k] (op(B) = Bᵀ), e.g. a Linear weight [out, in].
    pub transpose_b: bool,
}

/// C = op(A)·op(B) for 2-D f32 A and f32-or-f16 B ([m,k]/[k,m] and [k,n]/[n,k]); with `accumulate` = Some(c) the product is added into c (f32 [m,n]) in place and c is returned (a clone of the handle), for gradient accumulation dW += Xᵀ·dY.
#[track_caller]
pub fn matmul_product(
    rec: &mut Recorder,
    a: &Tensor,
    b: &Tensor,
    opts: ProductOptions,
    accumulate: Option<&Tensor>,
) -> GpuResult<Tensor> {
    guard(a.dtype() == DType::F32 && a.rank() == 2, KERNEL, || {
        format!("A must be 2-D f32, got {a:?}")
    })?;
    guard(
        matches!(b.dtype(), DType::F32 | DType::F16) && b.rank() == 2,
        KERNEL,
        || format!("B must be 2-D f32 or f16, got {b:?}"),
    )?;
    let ProductOptions {
        transpose_a: ta,
        transpose_b: tb,
    } = opts;
    let (m, k) = if ta {
        (a.dim(1), a.dim(0))
    } else {
        (a.dim(0), a.dim(1))
    };
    let (bk, n) = if tb {
        (b.dim(1), b.dim(0))
    } else {
        (b.dim(0), b.dim(1))
    };
    guard(bk == k, KERNEL, || {
        format!(
            "inner sizes differ: A {a:?} (transpose_a = {ta}) gives op(A) [{m}, {k}], \
             B {b:?} (transpose_b = {tb}) gives op(B) [{bk}, {n}]"
        )
    })?;
    check_accumulate(accumulate, &[m, n], &[("A", a), ("B", b)])?;
    if !ta && !tb && m <= SKINNY_ROWS {
        // A·B with B [k, n] row-major is dY·W for a weight W [k, n]: the linear kernel reads
        // B sixteen bytes at a time and splits k, which a few rows of a long k need.
        return record_linear(rec, a, b, m, &[m, n], accumulate);
    }
    let (a_si, a_sp) = if ta { (1, m) } else { (k, 1) };
    let (b_sk, b_sn) = if tb { (1, k) } else { (n, 1) };
    u32_of(m * k, KERNEL, "m * k")?;
    u32_of(k * n, KERNEL, "k * n")?;
    u32_of(m * n, KERNEL, "m * n")?;
    let variant = rec.gpu().registry.variant(VARIANT_FAMILY);
    let (entry, tile, align) = match variant {
        Variant::Workgroup if m > SKINNY_ROWS => (PRODUCT_WORKGROUP, 64, TILE_K),
        _ => (PRODUCT_REGISTER, 32, 1),
    };
    let (gx, gy) = (n.div_ceil(tile), m.div_ceil(tile));
    let (splits, chunk) = split_reduction(rec, k, gx * gy, TARGET_WORKGROUPS, m * n, align);
    let params = ProductParams {
        m: u32_of(m, KERNEL, "m")?,
        n: u32_of(n, KERNEL, "n")?,
        k: u32_of(k, KERNEL, "k")?,
        chunk: u32_of(chunk, KERNEL, "chunk")?,
        a_si: a_si as u32,
        a_sp: a_sp as u32,
        b_sk: b_sk as u32,
        b_sn: b_sn as u32,
        splits: splits as u32,
        ..bytemuck::Zeroable::zeroed()
    };
    let defs = defines(b.dtype(), String::new());
    let groups = [
        u32_of(gx, KERNEL, "column tiles")?,
        u32_of(gy, KERNEL, "row tiles")?,
        splits as u32,
    ];
    run_split(rec, &[m, n], accumulate, params, |rec, dst, params| {
        let spec = KernelSpec {
            family: KERNEL,
            source: SOURCE,
            entry: entry.name,
            defines: Defines::Given(&defs),
            bindings: entry.bindings,
        };
        rec.dispatch(&spec, &params, &[a, b, dst], groups)
    })
}
