//! Launcher for shaders/rope.wgsl: rotary position embeddings with a position per token, so
//! batched sequences at different KV-cache offsets share one dispatch; and its backward.
use super::u32_of;
use crate::gpu::error::{guard, GpuResult};
use crate::gpu::{grid_1d, DType, Defines, EntryPoint, KernelSpec, Recorder, Slot, Tensor};

const SOURCE: &str = include_str!("../../../shaders/rope.wgsl");
const KERNEL: &str = "rope";

/// x (dy backward), positions, y (dx).
const BINDINGS: &[Slot] = &[Slot::read("x"), Slot::read("pos"), Slot::read_write("y")];
const ROPE: EntryPoint = EntryPoint::new("rope", BINDINGS);
const ROPE_BACKWARD: EntryPoint = EntryPoint::new("rope_backward", BINDINGS);
/// Every entry point this launcher dispatches, for the WGSL variants test.
#[cfg(test)]
pub(super) const ENTRY_POINTS: &[EntryPoint] = &[ROPE, ROPE_BACKWARD];

/// Which dims form a rotated pair.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum RopeLayout {
    /// Adjacent pairs (2i, 2i+1): GGUF / original llama weights.
    #[default]
    Interleaved,
    /// Pairs (i, i + rotary_dim/2): Hugging Face checkpoints (`rotate_half`).
    HalfSplit,
}

#[derive(Clone, Copy, Debug)]
pub struct RopeOptions {
    pub layout: RopeLayout,
    /// Frequency base: pair i turns by pos · theta^(-2i / rotary_dim).
    pub theta: f32,
    /// Rotate only the first `rotary_dim` dims of each head (even); None = the whole head.
    pub rotary_dim: Option<usize>,
}

impl Default for RopeOptions {
    fn default() -> Self {
        Self {
            layout: RopeLayout::Interleaved,
            theta: 10000.0,
            rotary_dim: None,
        }
    }
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct RopeParams {
    total_pairs: u32,
    heads: u32,
    head_dim: u32,
    rotary_dim: u32,
    half_split: u32,
    log2_theta: f32,
    _pad: [u32; 2],
}

/// x f32 [tokens, heads, head_dim] (head_dim even), positions u32 [tokens]; returns f32 of
/// x's shape.
#[track_caller]
pub fn rope(
    rec: &mut Recorder,
    x: &Tensor,
    positions: &Tensor,
    opts: RopeOptions,
) -> GpuResult<Tensor> {
    record(rec, x, "x", positions, opts, ROPE)
}

/// dx of [`rope`] for the upstream gradient dy, with the same positions and options (layout,
/// theta, rotary_dim): each pair is rotated by −angle (a rotation's transpose), the dims from
/// rotary_dim on pass dy through. dy f32 [tokens, heads, head_dim]; returns f32 of dy's shape.
#[track_caller]
pub fn rope_backward(
    rec: &mut Recorder,
    dy: &Tensor,
    positions: &Tensor,
    opts: RopeOptions,
) -> GpuResult<Tensor> {
    record(rec, dy, "dy", positions, opts, ROPE_BACKWARD)
}

/// Guards and records one rotation of `x` (named `what` in errors) with the entry `entry`.
#[track_caller]
fn record(
    rec: &mut Recorder,
    x: &Tensor,
    what: &str,
    positions: &Tensor,
    opts: RopeOptions,
    entry: EntryPoint,
) -> GpuResult<Tensor> {
    guard(x.dtype() == DType::F32 && x.rank() == 3, KERNEL, || {
        format!("{what} must be f32 [tokens, heads, head_dim], got {x:?}")
    })?;
    let (tokens, heads, head_dim) = (x.dim(0), x.dim(1), x.dim(2));
    guard(head_dim % 2 == 0, KERNEL, || {
        format!("head_dim must be even, got {head_dim} in {what} {x:?}")
    })?;
    guard(
        positions.dtype() == DType::U32 && positions.numel() == tokens,
        KERNEL,
        || {
            format!(
                "positions must be u32 [{tokens}] (one per token of {what} {x:?}), got \
                 {positions:?}"
            )
        },
    )?;
    let rotary_dim = opts.rotary_dim.unwrap_or(head_dim);
    guard(
        rotary_dim.is_multiple_of(2) && rotary_dim <= head_dim,
        KERNEL,
        || format!("rotary_dim must be even and at most head_dim = {head_dim}, got {rotary_dim}"),
    )?;
    guard(opts.theta > 0.0, KERNEL, || {
        format!("theta must be positive, got {}", opts.theta)
    })?;
    let gpu = rec.gpu();
    let out = Tensor::empty(gpu, x.shape(), DType::F32)?;
    let total_pairs = u32_of(
        tokens * heads * (head_dim / 2),
        KERNEL,
        "tokens*heads*head_dim/2",
    )?;
    let params = RopeParams {
        total_pairs,
        heads: heads as u32,
        head_dim: head_dim as u32,
        rotary_dim: rotary_dim as u32,
        half_split: (opts.layout == RopeLayout::HalfSplit) as u32,
        // log2 in f64 on the host keeps the shader's frequencies to exp2's rounding alone.
        log2_theta: (opts.theta as f64).log2() as f32,
        _pad: [0; 2],
    };
    let spec = KernelSpec {
        family: KERNEL,
        source: SOURCE,
        entry: entry.name,
        defines: Defines::Given(&[("ROPE_ANGLE", super::ROPE_ANGLE_WGSL.to_string())]),
        bindings: entry.bindings,
    };
    let groups = grid_1d(gpu, total_pairs.div_ceil(64));
    rec.dispatch(&spec, &params, &[x, positions, &out], groups)?;
    Ok(out)
}
