//! Launcher for shaders/pool.wgsl: masked mean pool (sentence embeddings) and max pool
//! (recognizer scores over regions) over the rows of x [batch, rows, d] -> [batch, d].
//!
//! The mask is [batch, rows], u32 (nonzero keeps the row) or f32 (the row's weight; the mean
//! is sum(m·x) / sum(m), as sentence-transformers computes it). A batch entry whose mask is all
//! zero gives zeros for mean and also zeros for max (not -inf, so nothing downstream sees an
//! infinity). Without a mask every row is kept.
//!
//! [`mean_pool_backward`] gives dL/dx from dL/dout (the mask gets no gradient).
use super::u32_of;
use crate::gpu::error::{guard, GpuResult};
use crate::gpu::{grid_1d, DType, Defines, EntryPoint, KernelSpec, Recorder, Slot, Tensor};

const SOURCE: &str = include_str!("../../../shaders/pool.wgsl");
const KERNEL: &str = "pool";

/// x (d_output backward), mask, out (dx backward).
const POOL_SLOTS: &[Slot] = &[Slot::read("x"), Slot::read("mask"), Slot::read_write("out")];
const POOL: EntryPoint = EntryPoint::new("pool", POOL_SLOTS);
const POOL_VEC4: EntryPoint = EntryPoint::new("pool_vec4", POOL_SLOTS);
const MEAN_POOL_BACKWARD: EntryPoint = EntryPoint::new("mean_pool_backward", POOL_SLOTS);
/// Every entry point this launcher dispatches, for the WGSL variants test.
#[cfg(test)]
pub(super) const ENTRY_POINTS: &[EntryPoint] = &[POOL, POOL_VEC4, MEAN_POOL_BACKWARD];

const MODE_MEAN: u32 = 0;
const MODE_MAX: u32 = 1;

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct PoolParams {
    batch: u32,
    rows: u32,
    d: u32,
    mode: u32,
    has_mask: u32,
    mask_f32: u32,
    _pad: [u32; 2],
}

/// Masked mean over rows: x f32 [batch, rows, d], mask u32/f32 [batch, rows] -> f32 [batch, d].
#[track_caller]
pub fn mean_pool(rec: &mut Recorder, x: &Tensor, mask: Option<&Tensor>) -> GpuResult<Tensor> {
    check(x, mask)?;
    record(rec, x, mask, MODE_MEAN)
}

/// Max over the kept rows: x f32 [batch, rows, d], mask u32/f32 [batch, rows] -> f32 [batch, d].
#[track_caller]
pub fn max_pool(rec: &mut Recorder, x: &Tensor, mask: Option<&Tensor>) -> GpuResult<Tensor> {
    check(x, mask)?;
    record(rec, x, mask, MODE_MAX)
}

/// Backward of [`mean_pool`]: dx[b, r, c] = m_br / Σ_r m_br · d_output[b, c] (zeros where
/// Σ_r m_br == 0), for d_output f32 [batch, d], the forward's `rows` and `mask` -> f32
/// [batch, rows, d].
#[track_caller]
pub fn mean_pool_backward(
    rec: &mut Recorder,
    d_output: &Tensor,
    rows: usize,
    mask: Option<&Tensor>,
) -> GpuResult<Tensor> {
    guard(
        d_output.dtype() == DType::F32 && d_output.rank() == 2,
        KERNEL,
        || format!("d_output must be f32 [batch, d], got {d_output:?}"),
    )?;
    let (batch, d) = (d_output.dim(0), d_output.dim(1));
    if let Some(mask) = mask {
        guard(
            matches!(mask.dtype(), DType::U32 | DType::F32) && mask.shape() == [batch, rows],
            KERNEL,
            || {
                format!(
                    "mask must be u32 or f32 [{batch}, {rows}] to match d_output {d_output:?} \
                     and rows = {rows}, got {mask:?}"
                )
            },
        )?;
    }
    u32_of(batch * rows * d, KERNEL, "batch*rows*d")?;
    let gpu = rec.gpu();
    let out = Tensor::empty(gpu, &[batch, rows, d], DType::F32)?;
    let params = PoolParams {
        batch: batch as u32,
        rows: rows as u32,
        d: d as u32,
        mode: MODE_MEAN,
        has_mask: mask.is_some() as u32,
        mask_f32: mask.is_some_and(|m| m.dtype() == DType::F32) as u32,
        _pad: [0; 2],
    };
    let spec = KernelSpec {
        family: KERNEL,
        source: SOURCE,
        entry: MEAN_POOL_BACKWARD.name,
        defines: Defines::Given(&[]),
        bindings: MEAN_POOL_BACKWARD.bindings,
    };
    let mask = mask.unwrap_or(d_output);
    let groups = grid_1d(gpu, (batch * d).div_ceil(64) as u32);
    rec.dispatch(&spec, &params, &[d_output, mask, &out], groups)?;
    Ok(out)
}

#[track_caller]
fn check(x: &Tensor, mask: Option<&Tensor>) -> GpuResult<()> {
    guard(x.dtype() == DType::F32 && x.rank() == 3, KERNEL, || {
        format!("x must be f32 [batch, rows, d], got {x:?}")
    })?;
    if let Some(mask) = mask {
        let (batch, rows) = (x.dim(0), x.dim(1));
        guard(
            matches!(mask.dtype(), DType::U32 | DType::F32) && mask.shape() == [batch, rows],
            KERNEL,
            || format!("mask must be u32 or f32 [{batch}, {rows}] to match x {x:?}, got {mask:?}"),
        )?;
    }
    Ok(())
}

fn record(rec: &mut Recorder, x: &Tensor, mask: Option<&Tensor>, mode: u32) -> GpuResult<Tensor> {
    let (batch, rows, d) = (x.dim(0), x.dim(1), x.dim(2));
    let gpu = rec.gpu();
    let out = Tensor::empty(gpu, &[batch, d], DType::F32)?;
    let (entry, width) = if d % 4 == 0 {
        (POOL_VEC4, 4)
    } else {
        (POOL, 1)
    };
    u32_of(x.numel(), KERNEL, "batch*rows*d")?;
    let params = PoolParams {
        batch: batch as u32,
        rows: rows as u32,
        d: (d / width) as u32,
        mode,
        has_mask: mask.is_some() as u32,
        mask_f32: mask.is_some_and(|m| m.dtype() == DType::F32) as u32,
        _pad: [0; 2],
    };
    let spec = KernelSpec {
        family: KERNEL,
        source: SOURCE,
        entry: entry.name,
        defines: Defines::Given(&[]),
        bindings: entry.bindings,
    };
    let mask = mask.unwrap_or(x);
    let groups = grid_1d(gpu, (batch * d / width).div_ceil(64) as u32);
    rec.dispatch(&spec, &params, &[x, mask, &out], groups)?;
    Ok(out)
}
