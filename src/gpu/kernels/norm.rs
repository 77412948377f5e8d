//! Launcher for shaders/norm.wgsl: RMSNorm (LLaMA) and LayerNorm (BERT) over the last dim,
//! and RMSNorm's backward (dx only: the weight is frozen in training).
use super::u32_of;
use crate::gpu::error::{guard, GpuResult};
use crate::gpu::{
    grid_1d, DType, Defines, EntryPoint, KernelSpec, Recorder, Slot, Tensor, Variant,
};

const SOURCE: &str = include_str!("../../../shaders/norm.wgsl");
const KERNEL: &str = "norm";

/// x, weight, bias (forward) or dy (backward), y.
const FORWARD: &[Slot] = &[
    Slot::read("x"),
    Slot::read("w"),
    Slot::read("b"),
    Slot::read_write("y"),
];
const BACKWARD: &[Slot] = &[
    Slot::read("x"),
    Slot::read("w"),
    Slot::read("dy"),
    Slot::read_write("y"),
];
const NORM_WORKGROUP: EntryPoint = EntryPoint::new("norm_workgroup", FORWARD);
const NORM_REGISTER: EntryPoint = EntryPoint::new("norm_register", FORWARD);
const NORM_REGISTER_VEC4: EntryPoint = EntryPoint::new("norm_register_vec4", FORWARD);
const RMS_BACKWARD_WORKGROUP: EntryPoint = EntryPoint::new("rms_backward_workgroup", BACKWARD);
const RMS_BACKWARD_REGISTER: EntryPoint = EntryPoint::new("rms_backward_register", BACKWARD);
/// Every entry point this launcher dispatches, for the WGSL variants test.
#[cfg(test)]
pub(super) const ENTRY_POINTS: &[EntryPoint] = &[
    NORM_WORKGROUP,
    NORM_REGISTER,
    NORM_REGISTER_VEC4,
    RMS_BACKWARD_WORKGROUP,
    RMS_BACKWARD_REGISTER,
];

const MODE_RMS: u32 = 0;
const MODE_LAYER: u32 = 1;

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct NormParams {
    rows: u32,
    d: u32,
    eps: f32,
    mode: u32,
}

/// y = x / sqrt(mean(x²) + eps) · weight over the last dim. x f32 [.., d], weight f32 [d].
#[track_caller]
pub fn rms_norm(rec: &mut Recorder, x: &Tensor, weight: &Tensor, eps: f32) -> GpuResult<Tensor> {
    check(x, weight, "weight")?;
    record(rec, x, weight, weight, eps, MODE_RMS, false)
}

/// dx of [`rms_norm`] for the upstream gradient dy, with the weight frozen (no dweight):
/// dx = r·(w·dy − x·r²·mean(w·dy·x)), r = 1/sqrt(mean(x²) + eps). x and dy f32 [.., d] of one
/// shape, weight f32 [d]; returns f32 of x's shape.
#[track_caller]
pub fn rms_norm_backward(
    rec: &mut Recorder,
    x: &Tensor,
    weight: &Tensor,
    dy: &Tensor,
    eps: f32,
) -> GpuResult<Tensor> {
    check(x, weight, "weight")?;
    guard(
        dy.dtype() == DType::F32 && dy.shape() == x.shape(),
        KERNEL,
        || format!("rms_norm_backward: dy must be f32 of x's shape {x:?}, got {dy:?}"),
    )?;
    record(rec, x, weight, dy, eps, MODE_RMS, true)
}

/// y = (x - mean) / sqrt(var + eps) · weight + bias over the last dim (biased variance, as
/// PyTorch). x f32 [.., d], weight and bias f32 [d].
#[track_caller]
pub fn layer_norm(
    rec: &mut Recorder,
    x: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    eps: f32,
) -> GpuResult<Tensor> {
    check(x, weight, "weight")?;
    check(x, bias, "bias")?;
    record(rec, x, weight, bias, eps, MODE_LAYER, false)
}

#[track_caller]
fn check(x: &Tensor, v: &Tensor, what: &str) -> GpuResult<()> {
    guard(x.dtype() == DType::F32 && x.rank() >= 1, KERNEL, || {
        format!("x must be f32 [.., d], got {x:?}")
    })?;
    let d = x.dim(-1);
    guard(d > 0, KERNEL, || format!("x {x:?} has an empty last dim"))?;
    guard(v.dtype() == DType::F32 && v.numel() == d, KERNEL, || {
        format!("{what} must be f32 with d = {d} elements to match x {x:?}, got {v:?}")
    })
}

/// `third` is the bias (forward) or dy (backward): binding 3 either way.
fn record(
    rec: &mut Recorder,
    x: &Tensor,
    weight: &Tensor,
    third: &Tensor,
    eps: f32,
    mode: u32,
    backward: bool,
) -> GpuResult<Tensor> {
    let d = x.dim(-1);
    let rows = x.numel() / d;
    let gpu = rec.gpu();
    let out = Tensor::empty(gpu, x.shape(), DType::F32)?;
    let params = NormParams {
        rows: u32_of(rows, KERNEL, "rows")?,
        d: u32_of(d, KERNEL, "d")?,
        eps,
        mode,
    };
    let (entry, rows_per_group) = match (gpu.registry.variant(KERNEL), backward) {
        (Variant::Workgroup, false) => (NORM_WORKGROUP, 1),
        (Variant::Workgroup, true) => (RMS_BACKWARD_WORKGROUP, 1),
        (Variant::Register, true) => (RMS_BACKWARD_REGISTER, 64),
        (Variant::Register, false) if d.is_multiple_of(4) => (NORM_REGISTER_VEC4, 64),
        (Variant::Register, false) => (NORM_REGISTER, 64),
    };
    let spec = KernelSpec {
        family: KERNEL,
        source: SOURCE,
        entry: entry.name,
        defines: Defines::Given(&[]),
        bindings: entry.bindings,
    };
    let groups = grid_1d(gpu, rows.div_ceil(rows_per_group) as u32);
    rec.dispatch(&spec, &params, &[x, weight, third, &out], groups)?;
    Ok(out)
}
