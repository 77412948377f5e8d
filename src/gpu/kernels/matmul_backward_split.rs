//! What matmul_backward's launchers share (the shader, its Params, the split reduction):
//! below both matmul_backward and linear_input_grad, so neither imports the other's internals.
use std::sync::Arc;

use super::u32_of;
use crate::gpu::error::{guard, GpuResult};
use crate::gpu::{grid_1d, DType, Defines, EntryPoint, KernelSpec, Recorder, Slot, Tensor};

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
/// The partial sums (bound as `a`) into C.
pub(super) const REDUCE_SPLITS: EntryPoint = EntryPoint::new(
    "reduce_splits",
    &[Slot::read("a"), Slot::read_write("sum_out")],
);
/// Most bytes a partial-sum buffer may take (the split count is capped to fit).
const MAX_PARTIAL_BYTES: u64 = 64 << 20;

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
        entry: REDUCE_SPLITS.name,
        defines: Defines::Given(&defs),
        bindings: REDUCE_SPLITS.bindings,
    };
    let groups = grid_1d(gpu, u32_of(elems.div_ceil(64), KERNEL, "m * n / 64")?);
    rec.dispatch(&spec, &params, &[&partial, &out], groups)?;
    Ok(out)
}
