//! Launcher for shaders/softmax.wgsl: row-wise, numerically stable softmax over the last dim
//! with an optional scale, additive mask and causal rule.
//!
//! For x [.., q, cols] (rows = every leading index flattened) the logit of element (i, j) is
//! `scale * x[i, j] + mask[(i / mask_group) % mask_rows, j]`:
//! - a mask [cols] or [1, cols] applies to every row (padding of one sequence);
//! - a mask [q, cols] applied with `mask_group = 1` repeats per head of x [heads, q, cols];
//! - a mask [batch, cols] with `mask_group = heads * q` gives each batch entry of
//!   x [batch, heads, q, cols] its own padding row.
//!
//! With `causal`, column j of a row whose index in dim -2 is `qi` is masked when
//! `j > qi + causal_offset` (offset = the number of cached KV rows before the first query).
//! A logit at or below -1e30 (-inf, f32::MIN) counts as masked; a row whose every element is
//! masked comes out as zeros, never NaN.
//!
//! Also softmax cross-entropy for training ([`cross_entropy`]): loss and d_logits in one pass.
use super::u32_of;
use crate::gpu::error::{guard, GpuResult};
use crate::gpu::{
    grid_1d, DType, Defines, EntryPoint, KernelSpec, Recorder, Slot, Tensor, Variant,
};

const SOURCE: &str = include_str!("../../../shaders/softmax.wgsl");
const KERNEL: &str = "softmax";

const SOFTMAX: &[Slot] = &[Slot::read("x"), Slot::read("mask"), Slot::read_write("y")];
/// logits, targets, d_logits, row_weight, loss.
const CROSS_ENTROPY: &[Slot] = &[
    Slot::read("x"),
    Slot::read("targets"),
    Slot::read_write("y"),
    Slot::read("row_weight"),
    Slot::read_write("loss"),
];
const SOFTMAX_WORKGROUP: EntryPoint = EntryPoint::new("softmax_workgroup", SOFTMAX);
const SOFTMAX_REGISTER: EntryPoint = EntryPoint::new("softmax_register", SOFTMAX);
const SOFTMAX_REGISTER_VEC4: EntryPoint = EntryPoint::new("softmax_register_vec4", SOFTMAX);
const CROSS_ENTROPY_WORKGROUP: EntryPoint =
    EntryPoint::new("cross_entropy_workgroup", CROSS_ENTROPY);
const CROSS_ENTROPY_REGISTER: EntryPoint = EntryPoint::new("cross_entropy_register", CROSS_ENTROPY);
/// Every entry point this launcher dispatches, for the WGSL variants test.
#[cfg(test)]
pub(super) const ENTRY_POINTS: &[EntryPoint] = &[
    SOFTMAX_WORKGROUP,
    SOFTMAX_REGISTER,
    SOFTMAX_REGISTER_VEC4,
    CROSS_ENTROPY_WORKGROUP,
    CROSS_ENTROPY_REGISTER,
];

#[derive(Clone, Copy, Debug)]
pub struct SoftmaxOptions<'a> {
    /// Multiplies x before the mask is added (e.g. 1/sqrt(head_dim)).
    pub scale: f32,
    /// Additive f32 mask whose last dim is x's; its rows repeat as described above.
    pub mask: Option<&'a Tensor>,
    /// Consecutive rows of x that share one mask row (default 1).
    pub mask_group: usize,
    pub causal: bool,
    /// Position of the first query row among the keys (KV-cache length before this step).
    pub causal_offset: usize,
}

impl Default for SoftmaxOptions<'_> {
    fn default() -> Self {
        Self {
            scale: 1.0,
            mask: None,
            mask_group: 1,
            causal: false,
            causal_offset: 0,
        }
    }
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct SoftmaxParams {
    rows: u32,
    cols: u32,
    mask_rows: u32,
    mask_group: u32,
    has_mask: u32,
    causal: u32,
    causal_rows: u32,
    causal_offset: u32,
    scale: f32,
    _pad: [u32; 3],
}

/// Softmax over the last dim of f32 x [.., cols]; returns f32 of x's shape.
#[track_caller]
pub fn softmax(rec: &mut Recorder, x: &Tensor, opts: SoftmaxOptions) -> GpuResult<Tensor> {
    guard(x.dtype() == DType::F32 && x.rank() >= 1, KERNEL, || {
        format!("x must be f32 [.., cols], got {x:?}")
    })?;
    let cols = x.dim(-1);
    guard(cols > 0, KERNEL, || format!("x {x:?} has no columns"))?;
    let rows = x.numel() / cols;
    let causal_rows = if x.rank() >= 2 { x.dim(-2) } else { 1 };
    let mask_rows = match opts.mask {
        Some(mask) => {
            guard(
                mask.dtype() == DType::F32 && mask.rank() >= 1 && mask.dim(-1) == cols,
                KERNEL,
                || format!("mask must be f32 [.., {cols}] to match x {x:?}, got {mask:?}"),
            )?;
            let mask_rows = mask.numel() / cols;
            guard(
                opts.mask_group >= 1 && rows.is_multiple_of(mask_rows * opts.mask_group),
                KERNEL,
                || {
                    format!(
                        "x {x:?} has {rows} rows, not a multiple of the mask's {mask_rows} rows \
                         times mask_group {} (mask {mask:?})",
                        opts.mask_group
                    )
                },
            )?;
            mask_rows
        }
        None => 1,
    };
    let gpu = rec.gpu();
    let out = Tensor::empty(gpu, x.shape(), DType::F32)?;
    let params = SoftmaxParams {
        rows: u32_of(rows, KERNEL, "rows")?,
        cols: u32_of(cols, KERNEL, "cols")?,
        mask_rows: mask_rows as u32,
        mask_group: u32_of(opts.mask_group, KERNEL, "mask_group")?,
        has_mask: opts.mask.is_some() as u32,
        causal: opts.causal as u32,
        causal_rows: causal_rows as u32,
        causal_offset: u32_of(opts.causal_offset, KERNEL, "causal_offset")?,
        scale: opts.scale,
        _pad: [0; 3],
    };
    let (entry, rows_per_group) = match gpu.registry.variant(KERNEL) {
        Variant::Workgroup => (SOFTMAX_WORKGROUP, 1),
        Variant::Register if cols.is_multiple_of(4) => (SOFTMAX_REGISTER_VEC4, 64),
        Variant::Register => (SOFTMAX_REGISTER, 64),
    };
    let spec = KernelSpec {
        family: KERNEL,
        source: SOURCE,
        entry: entry.name,
        defines: Defines::Given(&[]),
        bindings: entry.bindings,
    };
    // Without a mask, x stands in for the unused binding (both are read-only).
    let mask = opts.mask.unwrap_or(x);
    let groups = grid_1d(gpu, rows.div_ceil(rows_per_group) as u32);
    rec.dispatch(&spec, &params, &[x, mask, &out], groups)?;
    Ok(out)
}

/// Softmax cross-entropy at selected rows. logits f32 [rows, vocab], targets u32 [rows],
/// row_weight f32 [rows] (0 = the row carries no loss). Returns
/// (loss f32 [rows] = w·(logsumexp(row) − row[target]),
///  d_logits f32 [rows, vocab] = w·(softmax(row) − onehot(target))).
/// One workgroup per row (any vocab: strided reductions, max-subtracted). Targets on the device
/// cannot be checked here: a target ≥ vocab gives that row a NaN loss and a zero gradient; use
/// [`cross_entropy_host_targets`] to have them checked.
#[track_caller]
pub fn cross_entropy(
    rec: &mut Recorder,
    logits: &Tensor,
    targets: &Tensor,
    row_weight: &Tensor,
) -> GpuResult<(Tensor, Tensor)> {
    let (rows, vocab) = check_logits(logits)?;
    guard(
        targets.dtype() == DType::U32 && targets.rank() == 1 && targets.numel() == rows,
        KERNEL,
        || {
            format!(
                "cross_entropy: targets must be u32 [{rows}] (one per row of logits {logits:?}), \
                 got {targets:?}"
            )
        },
    )?;
    guard(
        row_weight.dtype() == DType::F32 && row_weight.rank() == 1 && row_weight.numel() == rows,
        KERNEL,
        || {
            format!(
                "cross_entropy: row_weight must be f32 [{rows}] (one per row of logits \
                 {logits:?}), got {row_weight:?}"
            )
        },
    )?;
    let gpu = rec.gpu();
    let loss = Tensor::empty(gpu, &[rows], DType::F32)?;
    let d_logits = Tensor::empty(gpu, logits.shape(), DType::F32)?;
    let params = SoftmaxParams {
        rows: u32_of(rows, KERNEL, "rows")?,
        cols: u32_of(vocab, KERNEL, "vocab")?,
        mask_rows: 1,
        mask_group: 1,
        has_mask: 0,
        causal: 0,
        causal_rows: 1,
        causal_offset: 0,
        scale: 1.0,
        _pad: [0; 3],
    };
    let entry = match gpu.registry.variant(KERNEL) {
        Variant::Workgroup => CROSS_ENTROPY_WORKGROUP,
        Variant::Register => CROSS_ENTROPY_REGISTER,
    };
    let spec = KernelSpec {
        family: KERNEL,
        source: SOURCE,
        entry: entry.name,
        defines: Defines::Given(&[]),
        bindings: entry.bindings,
    };
    let groups = grid_1d(gpu, params.rows);
    rec.dispatch(
        &spec,
        &params,
        &[logits, targets, &d_logits, row_weight, &loss],
        groups,
    )?;
    Ok((loss, d_logits))
}

/// [`cross_entropy`] with targets and row weights from the host: checks that every target is
/// below vocab and every weight finite (an Err naming the row otherwise), then uploads them.
#[track_caller]
pub fn cross_entropy_host_targets(
    rec: &mut Recorder,
    logits: &Tensor,
    targets: &[u32],
    row_weight: &[f32],
) -> GpuResult<(Tensor, Tensor)> {
    let (rows, vocab) = check_logits(logits)?;
    guard(
        targets.len() == rows && row_weight.len() == rows,
        KERNEL,
        || {
            format!(
            "cross_entropy: {} targets and {} row weights for the {rows} rows of logits {logits:?}",
            targets.len(),
            row_weight.len()
        )
        },
    )?;
    if let Some(row) = targets.iter().position(|&t| t as usize >= vocab) {
        return Err(crate::gpu::error::shape_error(
            KERNEL,
            format!(
                "cross_entropy: target {} of row {row} is not below vocab = {vocab} \
                 (logits {logits:?})",
                targets[row]
            ),
        ));
    }
    if let Some(row) = row_weight.iter().position(|w| !w.is_finite()) {
        return Err(crate::gpu::error::shape_error(
            KERNEL,
            format!(
                "cross_entropy: row_weight {} of row {row} is not finite",
                row_weight[row]
            ),
        ));
    }
    let gpu = rec.gpu();
    let targets = Tensor::from_u32(gpu, &[rows], targets)?;
    let row_weight = Tensor::from_f32(gpu, &[rows], row_weight)?;
    cross_entropy(rec, logits, &targets, &row_weight)
}

/// (rows, vocab) of f32 logits [rows, vocab].
#[track_caller]
fn check_logits(logits: &Tensor) -> GpuResult<(usize, usize)> {
    guard(
        logits.dtype() == DType::F32 && logits.rank() == 2 && logits.dim(1) > 0,
        KERNEL,
        || {
            format!(
                "cross_entropy: logits must be f32 [rows, vocab] with vocab > 0, got {logits:?}"
            )
        },
    )?;
    Ok((logits.dim(0), logits.dim(1)))
}
