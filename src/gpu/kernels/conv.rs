//! Launcher for shaders/conv.wgsl: standard and depthwise 2-D convolutions over NHWC
//! activations with a bias + activation epilogue, 1x1 (pointwise) convs as matmuls, and the
//! global average pool.
//!
//! Layout: activations are NHWC `[n, h, w, c]`, standard-conv weights HWIO `[kh, kw, cin,
//! cout]`, depthwise weights `[kh, kw, c]`. NHWC keeps channels innermost, so four channels
//! load as one vec4 and a pointwise conv is the matmul `[n*h*w, cin] x [cin, cout]`.
//! Loaders transpose PyTorch's OIHW weights to these layouts once (see model::efficientnet).
//!
//! Padding is TensorFlow's "SAME" (output = ceil(input / stride); when the total padding is
//! odd the extra row/column goes at the bottom/right) or "VALID" (no padding). EfficientNet-Lite
//! was trained with SAME; PyTorch-style symmetric padding moves its logits visibly.
use super::matmul::{matmul, MatmulOptions};
use super::{u32_of, Activation, ACTIVATIONS_WGSL};
use crate::gpu::error::{guard, GpuResult};
use crate::gpu::{grid_1d, DType, Defines, EntryPoint, KernelSpec, Recorder, Slot, Tensor};

const SOURCE: &str = include_str!("../../../shaders/conv.wgsl");
const KERNEL: &str = "conv";

const CONV: &[Slot] = &[
    Slot::read("x"),
    Slot::read("wt"),
    Slot::read("bias"),
    Slot::read_write("out"),
];
const CONV2D: EntryPoint = EntryPoint::new("conv2d", CONV);
const CONV2D_VEC4: EntryPoint = EntryPoint::new("conv2d_vec4", CONV);
const DEPTHWISE: EntryPoint = EntryPoint::new("depthwise", CONV);
const DEPTHWISE_TILE4: EntryPoint = EntryPoint::new("depthwise_tile4", CONV);
/// Every entry point this launcher dispatches, for the WGSL variants test.
#[cfg(test)]
pub(super) const ENTRY_POINTS: &[EntryPoint] = &[CONV2D, CONV2D_VEC4, DEPTHWISE, DEPTHWISE_TILE4];

#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Padding {
    /// TensorFlow "SAME": output ceil(in / stride), extra padding bottom/right.
    #[default]
    Same,
    /// No padding: output floor((in - k) / stride) + 1.
    Valid,
}

#[derive(Clone, Copy, Debug)]
pub struct ConvOptions {
    pub stride: usize,
    pub padding: Padding,
    pub activation: Activation,
}

impl Default for ConvOptions {
    fn default() -> Self {
        Self {
            stride: 1,
            padding: Padding::Same,
            activation: Activation::None,
        }
    }
}

/// (output size, padding before) along one axis. SAME: TensorFlow's rule, the larger half of
/// an odd total padding goes after (bottom/right).
pub fn conv_out_and_pad(
    input: usize,
    kernel: usize,
    stride: usize,
    padding: Padding,
) -> (usize, usize) {
    match padding {
        Padding::Same => {
            let out = input.div_ceil(stride);
            let total = ((out - 1) * stride + kernel).saturating_sub(input);
            (out, total / 2)
        }
        Padding::Valid => ((input.saturating_sub(kernel)) / stride + 1, 0),
    }
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct ConvParams {
    n: u32,
    h: u32,
    w: u32,
    cin: u32,
    oh: u32,
    ow: u32,
    cout: u32,
    kh: u32,
    kw: u32,
    stride: u32,
    pad_top: u32,
    pad_left: u32,
    has_bias: u32,
    act: u32,
    _pad: [u32; 2],
}

#[track_caller]
fn check_input(x: &Tensor, opts: &ConvOptions) -> GpuResult<()> {
    guard(x.dtype() == DType::F32 && x.rank() == 4, KERNEL, || {
        format!("x must be f32 NHWC [n, h, w, c], got {x:?}")
    })?;
    guard(opts.stride >= 1, KERNEL, || {
        "stride must be at least 1".into()
    })
}

#[track_caller]
fn check_bias(bias: Option<&Tensor>, c: usize) -> GpuResult<()> {
    if let Some(bias) = bias {
        guard(
            bias.dtype() == DType::F32 && bias.numel() == c,
            KERNEL,
            || format!("bias must be f32 with {c} elements, got {bias:?}"),
        )?;
    }
    Ok(())
}

/// Standard convolution: x f32 [n, h, w, cin], weight f32 HWIO [kh, kw, cin, cout], bias f32
/// [cout] -> f32 [n, oh, ow, cout] = act(conv(x, w) + bias).
#[track_caller]
pub fn conv2d(
    rec: &mut Recorder,
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    opts: ConvOptions,
) -> GpuResult<Tensor> {
    check_input(x, &opts)?;
    guard(
        weight.dtype() == DType::F32 && weight.rank() == 4 && weight.dim(2) == x.dim(3),
        KERNEL,
        || {
            format!(
                "weight must be f32 HWIO [kh, kw, {}, cout] for x {x:?}, got {weight:?}",
                x.dim(3)
            )
        },
    )?;
    let cout = weight.dim(3);
    check_bias(bias, cout)?;
    let vec4 = cout.is_multiple_of(4);
    let entry = if vec4 { CONV2D_VEC4 } else { CONV2D };
    record(
        rec,
        x,
        weight,
        bias,
        opts,
        [weight.dim(0), weight.dim(1)],
        cout,
        entry,
    )
}

/// Depthwise convolution: x f32 [n, h, w, c], weight f32 [kh, kw, c], bias f32 [c]
/// -> f32 [n, oh, ow, c].
#[track_caller]
pub fn depthwise_conv2d(
    rec: &mut Recorder,
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    opts: ConvOptions,
) -> GpuResult<Tensor> {
    check_input(x, &opts)?;
    let c = x.dim(3);
    guard(
        weight.dtype() == DType::F32 && weight.rank() == 3 && weight.dim(2) == c,
        KERNEL,
        || format!("depthwise weight must be f32 [kh, kw, {c}] for x {x:?}, got {weight:?}"),
    )?;
    check_bias(bias, c)?;
    // Four channels of four adjacent output pixels per invocation when the channels allow:
    // each input load serves up to four outputs. On lavapipe this took the depthwise convs of
    // one Lite0 forward from 175 to 120 ms (2 cores, per-op timing).
    let entry = if c.is_multiple_of(4) && weight.dim(0) == weight.dim(1) {
        DEPTHWISE_TILE4
    } else {
        DEPTHWISE
    };
    record(
        rec,
        x,
        weight,
        bias,
        opts,
        [weight.dim(0), weight.dim(1)],
        c,
        entry,
    )
}

#[allow(clippy::too_many_arguments)]
fn record(
    rec: &mut Recorder,
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    opts: ConvOptions,
    [kh, kw]: [usize; 2],
    cout: usize,
    entry: EntryPoint,
) -> GpuResult<Tensor> {
    let (n, h, w, cin) = (x.dim(0), x.dim(1), x.dim(2), x.dim(3));
    guard(
        opts.padding == Padding::Same || (h >= kh && w >= kw),
        KERNEL,
        || format!("VALID padding needs the input {x:?} at least as large as the {kh}x{kw} kernel"),
    )?;
    let (oh, pad_top) = conv_out_and_pad(h, kh, opts.stride, opts.padding);
    let (ow, pad_left) = conv_out_and_pad(w, kw, opts.stride, opts.padding);
    let gpu = rec.gpu();
    let out = Tensor::empty(gpu, &[n, oh, ow, cout], DType::F32)?;
    u32_of(x.numel().max(out.numel()), KERNEL, "n*h*w*c")?;
    let params = ConvParams {
        n: n as u32,
        h: h as u32,
        w: w as u32,
        cin: cin as u32,
        oh: oh as u32,
        ow: ow as u32,
        cout: cout as u32,
        kh: kh as u32,
        kw: kw as u32,
        stride: u32_of(opts.stride, KERNEL, "stride")?,
        pad_top: pad_top as u32,
        pad_left: pad_left as u32,
        has_bias: bias.is_some() as u32,
        act: opts.activation.code(),
        _pad: [0; 2],
    };
    let tile4 = entry.name == DEPTHWISE_TILE4.name;
    // K and STRIDE specialise depthwise_tile4 only; the other entries share one pipeline.
    let (k_def, s_def) = if tile4 { (kh, opts.stride) } else { (1, 1) };
    let defines = [
        ("ACTIVATIONS", ACTIVATIONS_WGSL.to_string()),
        ("K", k_def.to_string()),
        ("STRIDE", s_def.to_string()),
    ];
    let spec = KernelSpec {
        family: KERNEL,
        source: SOURCE,
        entry: entry.name,
        defines: Defines::Given(&defines),
        bindings: entry.bindings,
    };
    // Without a bias, the weight stands in for the unused binding (both are read-only).
    let bias = bias.unwrap_or(weight);
    let invocations = match entry.name {
        "depthwise_tile4" => n * oh * ow.div_ceil(4) * (cout / 4),
        "conv2d_vec4" => out.numel() / 4,
        _ => out.numel(),
    };
    let groups = grid_1d(gpu, invocations.div_ceil(64) as u32);
    rec.dispatch(&spec, &params, &[x, weight, bias, &out], groups)?;
    Ok(out)
}

/// 1x1 convolution as a matmul over pixels: x f32 [n, h, w, cin], weight f32/f16 [cin, cout],
/// bias f32 [cout] -> f32 [n, h, w, cout].
#[track_caller]
pub fn pointwise_conv2d(
    rec: &mut Recorder,
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    activation: Activation,
) -> GpuResult<Tensor> {
    check_input(x, &ConvOptions::default())?;
    let (n, h, w, cin) = (x.dim(0), x.dim(1), x.dim(2), x.dim(3));
    guard(weight.rank() == 2 && weight.dim(0) == cin, KERNEL, || {
        format!("pointwise weight must be [{cin}, cout] for x {x:?}, got {weight:?}")
    })?;
    let rows = x.reshape(&[n * h * w, cin])?;
    let opts = MatmulOptions {
        transpose_b: false,
        activation,
    };
    let y = matmul(rec, &rows, weight, bias, opts)?;
    y.reshape(&[n, h, w, weight.dim(1)])
}

/// Global average pool: x f32 [n, h, w, c] -> f32 [n, c] (the mean over the h*w cells).
#[track_caller]
pub fn global_avg_pool(rec: &mut Recorder, x: &Tensor) -> GpuResult<Tensor> {
    check_input(x, &ConvOptions::default())?;
    let (n, h, w, c) = (x.dim(0), x.dim(1), x.dim(2), x.dim(3));
    super::pool::mean_pool(rec, &x.reshape(&[n, h * w, c])?, None)
}
