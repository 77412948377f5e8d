//! Launcher for shaders/elementwise.wgsl: add, mul (same shape or a broadcast row), scale,
//! activations and SwiGLU, the backward of both and the squared-error loss. All f32; each picks
//! the vec4 entry when the sizes allow.
use super::{u32_of, Activation, ACTIVATIONS_WGSL};
use crate::gpu::error::{guard, GpuResult};
use crate::gpu::{grid_1d, DType, Defines, EntryPoint, KernelSpec, Recorder, Slot, Tensor};

const SOURCE: &str = include_str!("../../../shaders/elementwise.wgsl");
const KERNEL: &str = "elementwise";

/// a, b, y: the operands and the result (the unary entries leave b unused, unary_backward
/// reads x at a and dy at b).
const BINARY: &[Slot] = &[Slot::read("a"), Slot::read("b"), Slot::read_write("y")];
/// gate, up, d_gate, d_up, dy.
const SWIGLU_BACKWARD_SLOTS: &[Slot] = &[
    Slot::read("a"),
    Slot::read("b"),
    Slot::read_write("y"),
    Slot::read_write("y2"),
    Slot::read("dy"),
];
/// a, b, d_a, loss.
const SQUARED_ERROR_SLOTS: &[Slot] = &[
    Slot::read("a"),
    Slot::read("b"),
    Slot::read_write("y"),
    Slot::read_write("y2"),
];
const BINARY_SCALAR: EntryPoint = EntryPoint::new("binary", BINARY);
const BINARY_VEC4: EntryPoint = EntryPoint::new("binary_vec4", BINARY);
const UNARY: EntryPoint = EntryPoint::new("unary", BINARY);
const UNARY_VEC4: EntryPoint = EntryPoint::new("unary_vec4", BINARY);
const UNARY_BACKWARD: EntryPoint = EntryPoint::new("unary_backward", BINARY);
const SWIGLU: EntryPoint = EntryPoint::new("swiglu", BINARY);
const SWIGLU_VEC4: EntryPoint = EntryPoint::new("swiglu_vec4", BINARY);
const SWIGLU_BACKWARD: EntryPoint = EntryPoint::new("swiglu_backward", SWIGLU_BACKWARD_SLOTS);
const SWIGLU_BACKWARD_VEC4: EntryPoint =
    EntryPoint::new("swiglu_backward_vec4", SWIGLU_BACKWARD_SLOTS);
const SQUARED_ERROR: EntryPoint = EntryPoint::new("squared_error", SQUARED_ERROR_SLOTS);
/// Every entry point this launcher dispatches, for the WGSL variants test.
#[cfg(test)]
pub(super) const ENTRY_POINTS: &[EntryPoint] = &[
    BINARY_SCALAR,
    BINARY_VEC4,
    UNARY,
    UNARY_VEC4,
    UNARY_BACKWARD,
    SWIGLU,
    SWIGLU_VEC4,
    SWIGLU_BACKWARD,
    SWIGLU_BACKWARD_VEC4,
    SQUARED_ERROR,
];

const OP_ADD: u32 = 0;
const OP_MUL: u32 = 1;

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct ElementwiseParams {
    n: u32,
    b_len: u32,
    op: u32,
    act: u32,
    scale: f32,
    d: u32,
    stride: u32,
    up_offset: u32,
}

impl ElementwiseParams {
    fn new(n: u32) -> Self {
        Self {
            n,
            b_len: 1,
            op: OP_ADD,
            act: Activation::None.code(),
            scale: 1.0,
            d: 1,
            stride: 1,
            up_offset: 0,
        }
    }
}

/// a + b. Both f32 of one shape, or b f32 [d] added to every row of a [.., d].
#[track_caller]
pub fn add(rec: &mut Recorder, a: &Tensor, b: &Tensor) -> GpuResult<Tensor> {
    let b_len = check_binary("add", a, b)?;
    binary(rec, a, b, b_len, OP_ADD)
}

/// a * b elementwise, with the same shapes and broadcasting as [`add`].
#[track_caller]
pub fn mul(rec: &mut Recorder, a: &Tensor, b: &Tensor) -> GpuResult<Tensor> {
    let b_len = check_binary("mul", a, b)?;
    binary(rec, a, b, b_len, OP_MUL)
}

/// s * x.
#[track_caller]
pub fn scale(rec: &mut Recorder, x: &Tensor, s: f32) -> GpuResult<Tensor> {
    check_f32("scale", x)?;
    unary(rec, x, s, Activation::None)
}

/// act(x): SiLU, GELU (erf or tanh form), ReLU, ReLU6 as in shaders/activation.wgsl.
#[track_caller]
pub fn activation(rec: &mut Recorder, x: &Tensor, act: Activation) -> GpuResult<Tensor> {
    check_f32("activation", x)?;
    unary(rec, x, 1.0, act)
}

/// Backward of [`activation`] from its input: dx = dy · act'(x), for x and dy f32 of one shape.
#[track_caller]
pub fn activation_backward(
    rec: &mut Recorder,
    x: &Tensor,
    dy: &Tensor,
    act: Activation,
) -> GpuResult<Tensor> {
    check_f32("activation_backward", x)?;
    guard(
        dy.dtype() == DType::F32 && dy.shape() == x.shape(),
        KERNEL,
        || format!("activation_backward: dy must be f32 of x's shape {x:?}, got {dy:?}"),
    )?;
    let gpu = rec.gpu();
    let dx = Tensor::empty(gpu, x.shape(), DType::F32)?;
    let mut params = ElementwiseParams::new(u32_of(x.numel(), KERNEL, "elements")?);
    params.act = act.code();
    let defines = defines();
    let groups = grid_1d(gpu, params.n.div_ceil(64));
    rec.dispatch(
        &spec(UNARY_BACKWARD, &defines),
        &params,
        &[x, dy, &dx],
        groups,
    )?;
    Ok(dx)
}

/// silu(gate) * up for two f32 tensors of one shape [.., d].
#[track_caller]
pub fn swiglu(rec: &mut Recorder, gate: &Tensor, up: &Tensor) -> GpuResult<Tensor> {
    check_f32("swiglu", gate)?;
    guard(
        up.dtype() == DType::F32 && up.shape() == gate.shape(),
        KERNEL,
        || format!("swiglu: up must be f32 of gate's shape {gate:?}, got {up:?}"),
    )?;
    let d = gate.dim(-1);
    swiglu_rows(rec, gate, up, gate.shape(), d, d, 0)
}

/// silu(gate) * up from one f32 [.., 2d] tensor whose rows hold gate in columns [0, d) and up
/// in [d, 2d) (a fused gate_up projection); returns [.., d].
#[track_caller]
pub fn swiglu_fused(rec: &mut Recorder, gate_up: &Tensor) -> GpuResult<Tensor> {
    check_f32("swiglu_fused", gate_up)?;
    let two_d = gate_up.dim(-1);
    guard(two_d.is_multiple_of(2), KERNEL, || {
        format!("swiglu_fused: the last dim holds gate then up and must be even, got {gate_up:?}")
    })?;
    let d = two_d / 2;
    let mut shape = gate_up.shape().to_vec();
    *shape.last_mut().unwrap() = d;
    swiglu_rows(rec, gate_up, gate_up, &shape, d, two_d, d)
}

/// (d_gate, d_up) of [`swiglu`] for the upstream gradient dy: with s = sigmoid(gate),
/// d_up = dy·gate·s and d_gate = dy·up·s·(1 + gate·(1 − s)). gate, up and dy f32 of one shape;
/// both results have that shape.
#[track_caller]
pub fn swiglu_backward(
    rec: &mut Recorder,
    gate: &Tensor,
    up: &Tensor,
    dy: &Tensor,
) -> GpuResult<(Tensor, Tensor)> {
    check_f32("swiglu_backward", gate)?;
    for (what, t) in [("up", up), ("dy", dy)] {
        guard(
            t.dtype() == DType::F32 && t.shape() == gate.shape(),
            KERNEL,
            || format!("swiglu_backward: {what} must be f32 of gate's shape {gate:?}, got {t:?}"),
        )?;
    }
    let gpu = rec.gpu();
    let d_gate = Tensor::empty(gpu, gate.shape(), DType::F32)?;
    let d_up = Tensor::empty(gpu, gate.shape(), DType::F32)?;
    let n = gate.numel();
    let vec4 = n.is_multiple_of(4);
    let w = if vec4 { 4 } else { 1 };
    let params = ElementwiseParams::new(u32_of(n / w, KERNEL, "elements")?);
    let entry = if vec4 {
        SWIGLU_BACKWARD_VEC4
    } else {
        SWIGLU_BACKWARD
    };
    let defines = defines();
    let spec = spec(entry, &defines);
    let groups = grid_1d(gpu, params.n.div_ceil(64));
    rec.dispatch(&spec, &params, &[gate, up, &d_gate, &d_up, dy], groups)?;
    Ok((d_gate, d_up))
}

/// The map loss term 0.5·‖a − b‖² (paper) and its gradient d_a = a − b (d_b = −d_a is the
/// caller's). a and b f32 of one shape; returns (loss f32 [1], d_a f32 of a's shape). The loss
/// is reduced by one workgroup in a fixed order: deterministic, no atomics; meant for
/// loss-sized tensors (one workgroup also writes d_a).
#[track_caller]
pub fn squared_error(rec: &mut Recorder, a: &Tensor, b: &Tensor) -> GpuResult<(Tensor, Tensor)> {
    check_f32("squared_error", a)?;
    guard(
        b.dtype() == DType::F32 && b.shape() == a.shape(),
        KERNEL,
        || format!("squared_error: b must be f32 of a's shape {a:?}, got {b:?}"),
    )?;
    let gpu = rec.gpu();
    let loss = Tensor::empty(gpu, &[1], DType::F32)?;
    let d_a = Tensor::empty(gpu, a.shape(), DType::F32)?;
    let params = ElementwiseParams::new(u32_of(a.numel(), KERNEL, "elements")?);
    let defines = defines();
    let spec = spec(SQUARED_ERROR, &defines);
    rec.dispatch(&spec, &params, &[a, b, &d_a, &loss], [1, 1, 1])?;
    Ok((loss, d_a))
}

#[track_caller]
fn check_f32(op: &str, x: &Tensor) -> GpuResult<()> {
    guard(x.dtype() == DType::F32 && x.rank() >= 1, KERNEL, || {
        format!("{op}: input must be f32 with rank >= 1, got {x:?}")
    })
}

/// The period of b's index: a's length (same shape) or d (a broadcast row).
#[track_caller]
fn check_binary(op: &str, a: &Tensor, b: &Tensor) -> GpuResult<usize> {
    check_f32(op, a)?;
    guard(b.dtype() == DType::F32, KERNEL, || {
        format!("{op}: b must be f32, got {b:?}")
    })?;
    if a.shape() == b.shape() {
        return Ok(a.numel().max(1));
    }
    let d = a.dim(-1);
    guard(b.rank() == 1 && b.numel() == d && d > 0, KERNEL, || {
        format!("{op}: b {b:?} must have a's shape {a:?} or be a row [{d}] broadcast over it")
    })?;
    Ok(d)
}

fn spec<'a>(entry: EntryPoint, defines: &'a [(&'static str, String)]) -> KernelSpec<'a> {
    KernelSpec {
        family: KERNEL,
        source: SOURCE,
        entry: entry.name,
        defines: Defines::Given(defines),
        bindings: entry.bindings,
    }
}

fn defines() -> Vec<(&'static str, String)> {
    vec![("ACTIVATIONS", ACTIVATIONS_WGSL.to_string())]
}

fn binary(rec: &mut Recorder, a: &Tensor, b: &Tensor, b_len: usize, op: u32) -> GpuResult<Tensor> {
    let gpu = rec.gpu();
    let out = Tensor::empty(gpu, a.shape(), DType::F32)?;
    let n = a.numel();
    let vec4 = n.is_multiple_of(4) && b_len.is_multiple_of(4);
    let w = if vec4 { 4 } else { 1 };
    let mut params = ElementwiseParams::new(u32_of(n / w, KERNEL, "elements")?);
    params.b_len = (b_len / w) as u32;
    params.op = op;
    let entry = if vec4 { BINARY_VEC4 } else { BINARY_SCALAR };
    let defines = defines();
    let groups = grid_1d(gpu, params.n.div_ceil(64));
    rec.dispatch(&spec(entry, &defines), &params, &[a, b, &out], groups)?;
    Ok(out)
}

fn unary(rec: &mut Recorder, x: &Tensor, s: f32, act: Activation) -> GpuResult<Tensor> {
    let gpu = rec.gpu();
    let out = Tensor::empty(gpu, x.shape(), DType::F32)?;
    let n = x.numel();
    let vec4 = n.is_multiple_of(4);
    let w = if vec4 { 4 } else { 1 };
    let mut params = ElementwiseParams::new(u32_of(n / w, KERNEL, "elements")?);
    params.scale = s;
    params.act = act.code();
    let entry = if vec4 { UNARY_VEC4 } else { UNARY };
    let defines = defines();
    let groups = grid_1d(gpu, params.n.div_ceil(64));
    // The unary entries leave binding 2 unused; x fills it.
    rec.dispatch(&spec(entry, &defines), &params, &[x, x, &out], groups)?;
    Ok(out)
}

fn swiglu_rows(
    rec: &mut Recorder,
    gate: &Tensor,
    up: &Tensor,
    out_shape: &[usize],
    d: usize,
    stride: usize,
    up_offset: usize,
) -> GpuResult<Tensor> {
    let gpu = rec.gpu();
    let out = Tensor::empty(gpu, out_shape, DType::F32)?;
    let n: usize = out_shape.iter().product();
    let vec4 = d.is_multiple_of(4);
    let w = if vec4 { 4 } else { 1 };
    let mut params = ElementwiseParams::new(u32_of(n / w, KERNEL, "elements")?);
    params.d = (d / w).max(1) as u32;
    params.stride = u32_of(stride / w, KERNEL, "row stride")?;
    params.up_offset = (up_offset / w) as u32;
    let entry = if vec4 { SWIGLU_VEC4 } else { SWIGLU };
    let defines = defines();
    let groups = grid_1d(gpu, params.n.div_ceil(64));
    rec.dispatch(&spec(entry, &defines), &params, &[gate, up, &out], groups)?;
    Ok(out)
}
