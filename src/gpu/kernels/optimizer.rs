//! Launcher for shaders/optimizer.wgsl: AdamW in place, the global squared norm it clips by,
//! and the gradient-accumulator helpers (zero, y += s·x). All f32; each picks the vec4 entry
//! when the element count allows. The learning-rate schedule is host-side.
use std::sync::Arc;

use super::u32_of;
use crate::gpu::error::{guard, GpuResult};
use crate::gpu::{grid_1d, DType, Defines, EntryPoint, KernelSpec, Recorder, Slot, Tensor};

const SOURCE: &str = include_str!("../../../shaders/optimizer.wgsl");
const KERNEL: &str = "optimizer";

/// Threads per workgroup and elements (or vec4s) per thread of `sumsq_partial`: one partial
/// sum per chunk of WG * PER_THREAD, as in the shader.
const SUMSQ_CHUNK: usize = 256 * 16;
/// clip_grad_norm_ adds this to the norm before dividing (torch.nn.utils.clip_grad).
const CLIP_EPS: f32 = 1e-6;

/// AdamW's hyper-parameters (torch.optim.AdamW, amsgrad off). `lr` is the default the host
/// schedule may replace per step (see [`adamw_step`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AdamW {
    /// Learning rate.
    pub lr: f32,
    /// Decay of the first moment (mean of gradients).
    pub beta1: f32,
    /// Decay of the second moment (mean of squared gradients).
    pub beta2: f32,
    /// Added to the bias-corrected sqrt of the second moment.
    pub eps: f32,
    /// Decoupled weight decay: p -= lr·weight_decay·p each step.
    pub weight_decay: f32,
}

impl Default for AdamW {
    /// PyTorch's defaults for torch.optim.AdamW.
    fn default() -> Self {
        Self {
            lr: 1e-3,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 0.01,
        }
    }
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct OptimizerParams {
    n: u32,
    offset: u32,
    groups: u32,
    has_clip: u32,
    beta1: f32,
    one_minus_beta1: f32,
    beta2: f32,
    one_minus_beta2: f32,
    decay: f32,
    step_size: f32,
    bias2_sqrt: f32,
    eps: f32,
    max_norm: f32,
    scale: f32,
    clip_eps: f32,
    pad: u32,
}

impl OptimizerParams {
    fn new(n: u32) -> Self {
        Self {
            n,
            ..bytemuck::Zeroable::zeroed()
        }
    }
}

fn spec(entry: EntryPoint) -> KernelSpec<'static> {
    KernelSpec {
        family: KERNEL,
        source: SOURCE,
        entry: entry.name,
        defines: Defines::Given(&[]),
        bindings: entry.bindings,
    }
}

const SRC_DST: &[Slot] = &[Slot::read("src"), Slot::read_write("dst")];
/// grad, the clip's sum of squares, param, m, v.
const ADAMW_SLOTS: &[Slot] = &[
    Slot::read("grad"),
    Slot::read("sumsq"),
    Slot::read_write("param"),
    Slot::read_write("m1"),
    Slot::read_write("m2"),
];
const FILL_ZERO_SLOTS: &[Slot] = &[Slot::read_write("zeroed")];
const SUMSQ_PARTIAL: EntryPoint = EntryPoint::new("sumsq_partial", SRC_DST);
const SUMSQ_PARTIAL_VEC4: EntryPoint = EntryPoint::new("sumsq_partial_vec4", SRC_DST);
const SUMSQ_FINAL: EntryPoint = EntryPoint::new("sumsq_final", SRC_DST);
const ADAMW: EntryPoint = EntryPoint::new("adamw", ADAMW_SLOTS);
const ADAMW_VEC4: EntryPoint = EntryPoint::new("adamw_vec4", ADAMW_SLOTS);
const FILL_ZERO: EntryPoint = EntryPoint::new("fill_zero", FILL_ZERO_SLOTS);
const FILL_ZERO_VEC4: EntryPoint = EntryPoint::new("fill_zero_vec4", FILL_ZERO_SLOTS);
const ADD_SCALED: EntryPoint = EntryPoint::new("add_scaled", SRC_DST);
const ADD_SCALED_VEC4: EntryPoint = EntryPoint::new("add_scaled_vec4", SRC_DST);
/// Every entry point this launcher dispatches, for the WGSL variants test.
#[cfg(test)]
pub(super) const ENTRY_POINTS: &[EntryPoint] = &[
    SUMSQ_PARTIAL,
    SUMSQ_PARTIAL_VEC4,
    SUMSQ_FINAL,
    ADAMW,
    ADAMW_VEC4,
    FILL_ZERO,
    FILL_ZERO_VEC4,
    ADD_SCALED,
    ADD_SCALED_VEC4,
];

/// Two bindings of one dispatch on one buffer where either is written is a wgpu usage conflict.
fn same_buffer(a: &Tensor, b: &Tensor) -> bool {
    Arc::ptr_eq(&a.buffer, &b.buffer)
}

/// Σ x² over all elements of all `tensors` (f32) into a new f32 [1] tensor, in a fixed
/// reduction order (no atomics: the same inputs give the same bits on one adapter), for
/// clipping by global norm. One partial-sum dispatch per tensor writes a chunk's sum each into
/// one partials buffer, then one workgroup adds the partials; empty tensors add nothing.
#[track_caller]
pub fn sum_of_squares(rec: &mut Recorder, tensors: &[&Tensor]) -> GpuResult<Tensor> {
    guard(!tensors.is_empty(), KERNEL, || {
        "sum_of_squares: no tensors given; pass at least one".to_string()
    })?;
    for (k, t) in tensors.iter().enumerate() {
        guard(t.dtype() == DType::F32, KERNEL, || {
            format!("sum_of_squares: tensors[{k}] {t:?} must be f32")
        })?;
    }
    // Per tensor: (vec4 entry, length in the entry's units, partials).
    let plans: Vec<(bool, usize, usize)> = tensors
        .iter()
        .map(|t| {
            let vec4 = t.numel() % 4 == 0;
            let units = if vec4 { t.numel() / 4 } else { t.numel() };
            (vec4, units, units.div_ceil(SUMSQ_CHUNK))
        })
        .collect();
    let total: usize = plans.iter().map(|p| p.2).sum();
    let count = u32_of(total, KERNEL, "sum_of_squares partials")?;
    let gpu = rec.gpu();
    let partials = Tensor::empty(gpu, &[total.max(1)], DType::F32)?;
    let out = Tensor::empty(gpu, &[1], DType::F32)?;
    let mut offset = 0;
    for (t, &(vec4, units, groups)) in tensors.iter().zip(&plans) {
        let mut params = OptimizerParams::new(u32_of(units, KERNEL, "sum_of_squares elements")?);
        params.offset = offset as u32;
        params.groups = groups as u32;
        let entry = if vec4 {
            SUMSQ_PARTIAL_VEC4
        } else {
            SUMSQ_PARTIAL
        };
        let grid = grid_1d(gpu, groups as u32);
        rec.dispatch(&spec(entry), &params, &[t, &partials], grid)?;
        offset += groups;
    }
    let params = OptimizerParams::new(count);
    rec.dispatch(&spec(SUMSQ_FINAL), &params, &[&partials, &out], [1, 1, 1])?;
    Ok(out)
}

/// One AdamW step in place with torch.optim.AdamW's semantics (amsgrad off): g' = clip·g;
/// m = β1·m + (1−β1)·g'; v = β2·v + (1−β2)·g'²; p -= lr·wd·p (decoupled decay);
/// p -= lr · (m/(1−β1^step)) / (sqrt(v/(1−β2^step)) + eps). `step` is 1-based.
/// `clip` = Some((sumsq, max_norm)): clip = min(1, max_norm / (sqrt(sumsq[0]) + 1e-6))
/// (torch.nn.utils.clip_grad_norm_'s formula) read from the f32 [1] tensor on the device (no
/// readback); None = 1. `lr` is passed per call so the host can schedule it (`opt.lr` is
/// ignored). param, grad, m, v: f32, same shape, four distinct buffers.
#[allow(clippy::too_many_arguments)]
#[track_caller]
pub fn adamw_step(
    rec: &mut Recorder,
    param: &Tensor,
    grad: &Tensor,
    m: &Tensor,
    v: &Tensor,
    opt: &AdamW,
    lr: f32,
    step: u32,
    clip: Option<(&Tensor, f32)>,
) -> GpuResult<()> {
    guard(param.dtype() == DType::F32, KERNEL, || {
        format!("adamw_step: param {param:?} must be f32")
    })?;
    for (name, t) in [("grad", grad), ("m", m), ("v", v)] {
        guard(
            t.dtype() == DType::F32 && t.shape() == param.shape(),
            KERNEL,
            || format!("adamw_step: {name} {t:?} must be f32 of param's shape {param:?}"),
        )?;
    }
    let named = [("param", param), ("grad", grad), ("m", m), ("v", v)];
    for (i, (a_name, a)) in named.iter().enumerate() {
        for (b_name, b) in &named[i + 1..] {
            guard(!same_buffer(a, b), KERNEL, || {
                format!(
                    "adamw_step: {a_name} and {b_name} share one buffer; each needs its own tensor"
                )
            })?;
        }
    }
    guard(step >= 1, KERNEL, || {
        "adamw_step: step is 1-based (torch counts the first step as 1), got 0".to_string()
    })?;
    guard(lr.is_finite() && lr >= 0.0, KERNEL, || {
        format!("adamw_step: lr must be finite and >= 0, got {lr}")
    })?;
    if let Some((sumsq, max_norm)) = clip {
        guard(
            sumsq.dtype() == DType::F32 && sumsq.numel() == 1,
            KERNEL,
            || format!("adamw_step: clip's sumsq {sumsq:?} must be f32 [1] (sum_of_squares)"),
        )?;
        guard(max_norm.is_finite() && max_norm > 0.0, KERNEL, || {
            format!("adamw_step: clip's max_norm must be finite and > 0, got {max_norm}")
        })?;
        for (name, t) in [("param", param), ("m", m), ("v", v)] {
            guard(!same_buffer(sumsq, t), KERNEL, || {
                format!("adamw_step: clip's sumsq shares {name}'s buffer {t:?}")
            })?;
        }
    }
    let n = param.numel();
    let vec4 = n.is_multiple_of(4);
    let w = if vec4 { 4 } else { 1 };
    let mut params = OptimizerParams::new(u32_of(n / w, KERNEL, "adamw_step elements")?);
    // Scalars in f64 as torch computes them in Python floats, then rounded once.
    let (lr64, b1, b2) = (lr as f64, opt.beta1 as f64, opt.beta2 as f64);
    params.beta1 = opt.beta1;
    params.one_minus_beta1 = (1.0 - b1) as f32;
    params.beta2 = opt.beta2;
    params.one_minus_beta2 = (1.0 - b2) as f32;
    params.decay = (1.0 - lr64 * opt.weight_decay as f64) as f32;
    params.step_size = (lr64 / (1.0 - b1.powi(step as i32))) as f32;
    params.bias2_sqrt = (1.0 - b2.powi(step as i32)).sqrt() as f32;
    params.eps = opt.eps;
    // Without clipping grad fills the unused sumsq binding.
    let sumsq = match clip {
        Some((sumsq, max_norm)) => {
            params.has_clip = 1;
            params.max_norm = max_norm;
            params.clip_eps = CLIP_EPS;
            sumsq
        }
        None => grad,
    };
    let entry = if vec4 { ADAMW_VEC4 } else { ADAMW };
    let groups = grid_1d(rec.gpu(), params.n.div_ceil(64));
    rec.dispatch(&spec(entry), &params, &[grad, sumsq, param, m, v], groups)
}

/// Set every element to zero in place (gradient accumulators between steps).
#[track_caller]
pub fn fill_zero(rec: &mut Recorder, t: &Tensor) -> GpuResult<()> {
    guard(t.dtype() == DType::F32, KERNEL, || {
        format!("fill_zero: {t:?} must be f32")
    })?;
    let n = t.numel();
    let vec4 = n.is_multiple_of(4);
    let w = if vec4 { 4 } else { 1 };
    let params = OptimizerParams::new(u32_of(n / w, KERNEL, "fill_zero elements")?);
    let entry = if vec4 { FILL_ZERO_VEC4 } else { FILL_ZERO };
    let groups = grid_1d(rec.gpu(), params.n.div_ceil(64));
    rec.dispatch(&spec(entry), &params, &[t], groups)
}

/// y += s·x in place (f32, same element count): gradient accumulation across micro-batches.
#[track_caller]
pub fn add_scaled_in_place(rec: &mut Recorder, y: &Tensor, x: &Tensor, s: f32) -> GpuResult<()> {
    guard(
        y.dtype() == DType::F32 && x.dtype() == DType::F32 && x.numel() == y.numel(),
        KERNEL,
        || format!("add_scaled_in_place: y {y:?} and x {x:?} must be f32 with one element count"),
    )?;
    guard(!same_buffer(x, y), KERNEL, || {
        format!("add_scaled_in_place: y and x share one buffer {y:?}; use elementwise::scale")
    })?;
    let n = y.numel();
    let vec4 = n.is_multiple_of(4);
    let w = if vec4 { 4 } else { 1 };
    let mut params = OptimizerParams::new(u32_of(n / w, KERNEL, "add_scaled_in_place elements")?);
    params.scale = s;
    let entry = if vec4 { ADD_SCALED_VEC4 } else { ADD_SCALED };
    let groups = grid_1d(rec.gpu(), params.n.div_ceil(64));
    rec.dispatch(&spec(entry), &params, &[x, y], groups)
}

/// The learning rate at 0-based `step` of `total`: linear warmup over `warmup` steps from 0
/// (step 0) to `peak` (step `warmup`), then cosine decay to `min_lr` at `total`, and `min_lr`
/// from there on (host-side, f64 inside).
pub fn warmup_cosine_lr(step: usize, warmup: usize, total: usize, peak: f32, min_lr: f32) -> f32 {
    let (peak, min_lr) = (peak as f64, min_lr as f64);
    if step < warmup {
        return (peak * step as f64 / warmup as f64) as f32;
    }
    if step >= total {
        return min_lr as f32;
    }
    let progress = (step - warmup) as f64 / (total - warmup) as f64;
    let cosine = 0.5 * (1.0 + (std::f64::consts::PI * progress).cos());
    (min_lr + cosine * (peak - min_lr)) as f32
}
