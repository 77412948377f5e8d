//! Launcher for shaders/dropout.wgsl: inverted dropout (PEFT's `lora_dropout`) with a mask
//! that is a pure function of a key and the element index. The backward of `y = dropout(x)` is
//! the same call on dY with the same mask, so one launcher serves both.
use super::u32_of;
use crate::gpu::error::{guard, GpuResult};
use crate::gpu::{grid_1d, DType, Defines, EntryPoint, KernelSpec, Recorder, Slot, Tensor};

const SOURCE: &str = include_str!("../../../shaders/dropout.wgsl");
const KERNEL: &str = "dropout";

const SLOTS: &[Slot] = &[Slot::read("x"), Slot::read_write("y")];
const DROPOUT: EntryPoint = EntryPoint::new("dropout", SLOTS);
const DROPOUT_VEC4: EntryPoint = EntryPoint::new("dropout_vec4", SLOTS);
/// Every entry point this launcher dispatches, for the WGSL variants test.
#[cfg(test)]
pub(super) const ENTRY_POINTS: &[EntryPoint] = &[DROPOUT, DROPOUT_VEC4];

/// Which elements survive: probability `p` of dropping each, drawn from `key`. Two masks with
/// the same key and p are equal element for element.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DropoutMask {
    pub p: f32,
    pub key: u32,
}

impl DropoutMask {
    /// The mask of stream `seed` (e.g. one per optimizer step, layer and projection).
    pub fn new(p: f32, seed: u64) -> Self {
        Self {
            p,
            key: mix32(mix32(seed as u32) ^ (seed >> 32) as u32),
        }
    }

    /// Elements whose hash falls below this are dropped: floor(p·2³²).
    pub fn threshold(&self) -> u32 {
        (self.p as f64 * 4294967296.0).floor().min(u32::MAX as f64) as u32
    }

    /// The factor element `i` is multiplied by: 0 (dropped) or 1/(1 − p), as the shader.
    pub fn factor(&self, i: u32) -> f32 {
        if mix32(self.key ^ i) >= self.threshold() {
            1.0 / (1.0 - self.p)
        } else {
            0.0
        }
    }
}

/// Chris Wellons' lowbias32 integer hash, the shader's `mix32`.
pub fn mix32(v: u32) -> u32 {
    let mut h = v;
    h ^= h >> 16;
    h = h.wrapping_mul(0x7feb_352d);
    h ^= h >> 15;
    h = h.wrapping_mul(0x846c_a68b);
    h ^= h >> 16;
    h
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct DropoutParams {
    n: u32,
    key: u32,
    threshold: u32,
    accumulate: u32,
    scale: f32,
    pad: [u32; 3],
}

/// x with each element dropped by `mask` and the survivors scaled by 1/(1 − p); added into
/// `into` (same shape as x) and returned as that tensor when given. x f32; 0 ≤ p < 1. With
/// p = 0 and no `into` this is x itself (no dispatch).
#[track_caller]
pub fn dropout(
    rec: &mut Recorder,
    x: &Tensor,
    mask: DropoutMask,
    into: Option<&Tensor>,
) -> GpuResult<Tensor> {
    guard(x.dtype() == DType::F32 && x.rank() >= 1, KERNEL, || {
        format!("x must be f32 with rank >= 1, got {x:?}")
    })?;
    guard((0.0..1.0).contains(&mask.p), KERNEL, || {
        format!(
            "the dropout probability must be in [0, 1), got {} (1 would drop everything)",
            mask.p
        )
    })?;
    if let Some(out) = into {
        guard(
            out.dtype() == DType::F32 && out.shape() == x.shape(),
            KERNEL,
            || format!("into must be f32 of x's shape {x:?}, got {out:?}"),
        )?;
    }
    if mask.p == 0.0 && into.is_none() {
        return Ok(x.clone());
    }
    let gpu = rec.gpu();
    let out = match into {
        Some(t) => t.clone(),
        None => Tensor::empty(gpu, x.shape(), DType::F32)?,
    };
    let n = x.numel();
    let vec4 = n.is_multiple_of(4);
    let w = if vec4 { 4 } else { 1 };
    let params = DropoutParams {
        n: u32_of(n / w, KERNEL, "elements")?,
        key: mask.key,
        threshold: mask.threshold(),
        accumulate: into.is_some() as u32,
        scale: 1.0 / (1.0 - mask.p),
        pad: [0; 3],
    };
    let entry = if vec4 { DROPOUT_VEC4 } else { DROPOUT };
    let spec = KernelSpec {
        family: KERNEL,
        source: SOURCE,
        entry: entry.name,
        defines: Defines::Given(&[]),
        bindings: entry.bindings,
    };
    let groups = grid_1d(gpu, params.n.div_ceil(64));
    rec.dispatch(&spec, &params, &[x, &out], groups)?;
    Ok(out)
}
