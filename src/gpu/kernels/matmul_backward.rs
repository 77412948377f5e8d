//! Launchers for shaders/matmul_backward.wgsl: the products of a Linear layer's backward pass.
//! For Y = X·Wᵀ: dX = dY·W ([`matmul_product`], or [`linear_input_grad`] for a frozen,
//! possibly quantized W) and dW += dYᵀ·X ([`matmul_product`] with `transpose_a` and
//! `accumulate`). Arithmetic is f32 (weights expanded to f32, f32 accumulation).
//! linear_input_grad's launcher and generated kernel live in gpu::kernels::linear_input_grad.
//!
//! A product with few output tiles but a long reduction (the LM head's dH = dLogits·E: a few
//! rows, 49,152 terms) splits the reduction into ranges that run side by side and writes
//! partial sums, which a second dispatch adds up (see the shader's header).
use std::sync::Arc;

pub use super::linear_input_grad::linear_input_grad;
use super::linear_input_grad::record_linear;
use super::u32_of;
use crate::gpu::error::{guard, GpuResult};
use crate::gpu::{grid_1d, Access, DType, Defines, KernelSpec, Recorder, Tensor, Variant};

pub(super) const SOURCE: &str = include_str!("../../../shaders/matmul_backward.wgsl");
pub(super) const KERNEL: &str = "matmul_backward";
/// The forward's family: its variant (which the registry knows and tests force per device)
/// picks this family's too.
pub(super) const VARIANT_FAMILY: &str = "matmul";
/// Workgroups a product should spread over before its reduction is split: a few dozen keep
/// a GPU's cores (and a CPU adapter's) busy; the partial sums cost one more small dispatch.
pub(super) const TARGET_WORKGROUPS: usize = 128;
/// Fewest reduction terms per split range: shorter ranges would spend more on partial sums
/// than they save.
const MIN_CHUNK: usize = 64;
/// Reduction terms per workgroup tile of product_workgroup (the shader's TILE_K).
const TILE_K: usize = 16;
/// Products with at most this many rows of C are skinny: a 64-row workgroup tile would be
/// mostly idle, so they take register tiles (and the linear kernel, for A·B untransposed).
const SKINNY_ROWS: usize = 16;
/// Most bytes a partial-sum buffer may take (the split count is capped to fit).
const MAX_PARTIAL_BYTES: u64 = 64 << 20;

/// How [`matmul_product`] reads its operands.
#[derive(Clone, Copy, Debug, Default)]
pub struct ProductOptions {
    /// A is stored [k, m] (op(A) = Aᵀ), e.g. dY [rows, out] for dW = dYᵀ·X.
    pub transpose_a: bool,
    /// B is stored [n, k] (op(B) = Bᵀ), e.g. a Linear weight [out, in].
    pub transpose_b: bool,
}

/// The shader's Params; the linear kernel reads m = rows, n = in, k = out.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
pub(super) struct ProductParams {
    pub(super) m: u32,
    pub(super) n: u32,
    pub(super) k: u32,
    pub(super) chunk: u32,
    pub(super) a_si: u32,
    pub(super) a_sp: u32,
    pub(super) b_sk: u32,
    pub(super) b_sn: u32,
    pub(super) nb: u32,
    pub(super) scale_base: u32,
    pub(super) splits: u32,
    pub(super) accumulate: u32,
}

/// The shader's `{{..}}` values: how B is read (products), how a dense W is read element by
/// element (0 f32, 1 f16) and the generated linear_input_grad, if any.
pub(super) fn defines(b_dtype: DType, linear: String) -> Vec<(&'static str, String)> {
    let f16 = b_dtype == DType::F16;
    let (word, load) = match f16 {
        true => ("u32", "return unpack2x16float(b[i >> 1u])[i & 1u];"),
        false => ("f32", "return b[i];"),
    };
    vec![
        ("B_WORD", word.to_string()),
        ("B_LOAD", load.to_string()),
        ("W_DENSE", (f16 as u32).to_string()),
        ("LINEAR", linear),
    ]
}

/// The accumulate target, if any, is f32 `shape` and none of `inputs` (read and written in
/// one dispatch it would race, and wgpu refuses the aliasing anyway).
#[track_caller]
pub(super) fn check_accumulate(
    accumulate: Option<&Tensor>,
    shape: &[usize],
    inputs: &[(&str, &Tensor)],
) -> GpuResult<()> {
    let Some(c) = accumulate else {
        return Ok(());
    };
    guard(
        c.dtype() == DType::F32 && c.shape() == shape,
        KERNEL,
        || format!("the accumulate target must be f32 {shape:?} (the product's shape), got {c:?}"),
    )?;
    for (name, t) in inputs {
        guard(!Arc::ptr_eq(&c.buffer, &t.buffer), KERNEL, || {
            format!("the accumulate target {c:?} is also {name} {t:?}: accumulate into a separate tensor")
        })?;
    }
    Ok(())
}

/// Ranges to split a `terms`-long reduction into, and terms per range (a multiple of
/// `align`), when the output alone spreads over `parallel` units against a `target`.
pub(super) fn split_reduction(
    rec: &Recorder,
    terms: usize,
    parallel: usize,
    target: usize,
    out_elems: usize,
    align: usize,
) -> (usize, usize) {
    let max_bytes = MAX_PARTIAL_BYTES.min(rec.gpu().max_binding_bytes());
    let by_memory = (max_bytes / (4 * out_elems.max(1) as u64)).max(1) as usize;
    let by_limit = rec.gpu().limits.max_compute_workgroups_per_dimension as usize;
    let wanted = target.div_ceil(parallel.max(1));
    let splits = wanted
        .min(terms / MIN_CHUNK)
        .min(by_memory)
        .min(by_limit)
        .max(1);
    let chunk = terms.div_ceil(splits).next_multiple_of(align).max(align);
    // Rounding the chunk up may leave the last ranges empty: drop them.
    (terms.div_ceil(chunk).max(1), chunk)
}

/// Dispatch `record` into the output (one range) or a partial buffer that is then summed
/// into it; returns the output (the accumulate target when given).
#[track_caller]
pub(super) fn run_split(
    rec: &mut Recorder,
    out_shape: &[usize],
    accumulate: Option<&Tensor>,
    mut params: ProductParams,
    record: impl FnOnce(&mut Recorder, &Tensor, ProductParams) -> GpuResult<()>,
) -> GpuResult<Tensor> {
    let gpu = rec.gpu();
    let out = match accumulate {
        Some(c) => c.clone(),
        None => Tensor::empty(gpu, out_shape, DType::F32)?,
    };
    let accumulate = accumulate.is_some() as u32;
    if params.splits == 1 {
        params.accumulate = accumulate;
        record(rec, &out, params)?;
        return Ok(out);
    }
    let elems = params.m as usize * params.n as usize;
    u32_of(elems * params.splits as usize, KERNEL, "splits * m * n")?;
    let partial = Tensor::empty(gpu, &[params.splits as usize, elems], DType::F32)?;
    params.accumulate = 0;
    record(rec, &partial, params)?;
    params.accumulate = accumulate;
    let defs = defines(DType::F32, String::new());
    let spec = KernelSpec {
        family: KERNEL,
        source: SOURCE,
        entry: "reduce_splits",
        defines: Defines::Given(&defs),
        bindings: &[Access::Read, Access::ReadWrite],
    };
    let groups = grid_1d(gpu, u32_of(elems.div_ceil(64), KERNEL, "m * n / 64")?);
    rec.dispatch(&spec, &params, &[&partial, &out], groups)?;
    Ok(out)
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
        Variant::Workgroup if m > SKINNY_ROWS => ("product_workgroup", 64, TILE_K),
        _ => ("product_register", 32, 1),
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
            entry,
            defines: Defines::Given(&defs),
            bindings: &[Access::Read, Access::Read, Access::ReadWrite],
        };
        rec.dispatch(&spec, &params, &[a, b, dst], groups)
    })
}
