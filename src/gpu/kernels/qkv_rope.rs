//! Launcher for shaders/qkv_rope_scatter.wgsl: the LLaMA attention glue after a fused QKV
//! projection when it is not that projection's epilogue (the half-split RoPE layout, a LoRA
//! update on the projection, adapters that cannot bind the fused dispatch).
use super::kv_store::{wgsl_cache_writers, KvRef};
use super::qmatmul::{rope_geometry, QkvRope};
use super::u32_of;
use crate::gpu::error::{guard, GpuResult};
use crate::gpu::{
    grid_1d, Binding, DType, Defines, EntryPoint, KernelSpec, Recorder, Slot, Tensor,
};

const SCATTER_SOURCE: &str = include_str!("../../../shaders/qkv_rope_scatter.wgsl");
const SCATTER: &str = "qkv_rope_scatter";

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct RopeScatterParams {
    total: u32,
    _pad: u32,
    n_heads: u32,
    n_kv: u32,
    head_dim: u32,
    max_len: u32,
    half_split: u32,
    log2_theta: f32,
}

/// After a fused QKV projection `qkv` f32 `[rows, (H + 2 KV) · D]` (the new rows of all
/// sequences back to back, `row_seq` u32 `[rows, 2]` = (sequence, index among its new rows)):
/// returns q with RoPE `[rows, H, D]` and writes k (with RoPE) and v into
/// `k_cache`/`v_cache` `[batch, max_len, KV, D]` at rows `seq[b].1 + index`.
/// `seq` is the u32 `[batch, 2]` tensor attention reads, `(kv_len, q_offset)` with q_offset the
/// cached length before this step. Positions are cached length + index, frequencies
/// theta^(-2i / D) over the whole head.
#[track_caller]
#[allow(clippy::too_many_arguments)]
pub fn qkv_rope_scatter<'a>(
    rec: &mut Recorder,
    qkv: &Tensor,
    seq: &Tensor,
    row_seq: &Tensor,
    k_cache: impl Into<KvRef<'a>>,
    v_cache: impl Into<KvRef<'a>>,
    n_heads: usize,
    theta: f32,
    half_split: bool,
) -> GpuResult<Tensor> {
    let (k_cache, v_cache) = (k_cache.into(), v_cache.into());
    guard(
        qkv.dtype() == DType::F32 && qkv.rank() == 2,
        SCATTER,
        || format!("qkv must be f32 [rows, (H + 2 KV) · D], got {qkv:?}"),
    )?;
    let rows = qkv.dim(0);
    let geometry = QkvRope {
        seq,
        row_seq,
        k_cache,
        v_cache,
        n_heads,
        theta,
    };
    let (_, max_len, n_kv, d) = rope_geometry(SCATTER, rows, qkv.dim(1), &geometry)?;
    let total = u32_of(rows * (n_heads + 2 * n_kv) * d / 2, SCATTER, "pairs")?;
    let mut params = RopeScatterParams {
        total,
        _pad: 0,
        n_heads: n_heads as u32,
        n_kv: n_kv as u32,
        head_dim: d as u32,
        max_len: max_len as u32,
        half_split: half_split as u32,
        log2_theta: (theta as f64).log2() as f32,
    };
    let texels = k_cache.is_texture();
    if texels {
        // One invocation per (row, head, vec4 of D) instead of per pair.
        params.total = u32_of(rows * (n_heads + 2 * n_kv) * d / 4, SCATTER, "texels")?;
    }
    let build = || scatter_defines(texels);
    let entry = scatter_entry(texels);
    let spec = KernelSpec {
        family: SCATTER,
        source: SCATTER_SOURCE,
        entry: entry.name,
        defines: Defines::Generated {
            key: format!("texels {texels}"),
            build: &build,
        },
        bindings: entry.bindings,
    };
    let q = Tensor::empty(rec.gpu(), &[rows, n_heads, d], DType::F32)?;
    let groups = grid_1d(rec.gpu(), params.total.div_ceil(64));
    let t = Binding::Tensor;
    let bindings = [
        t(qkv),
        t(seq),
        t(&q),
        k_cache.write_binding(),
        v_cache.write_binding(),
        t(row_seq),
    ];
    rec.dispatch_bindings(&spec, &params, &bindings, groups)?;
    Ok(q)
}

/// Bindings 1..: qkv, seq, q, k and v caches, row_seq.
const SCATTER_BUFFERS: EntryPoint = EntryPoint::new(
    "qkv_rope_scatter",
    &[
        Slot::read("qkv"),
        Slot::read("seq"),
        Slot::read_write("q_out"),
        Slot::read_write("k_cache"),
        Slot::read_write("v_cache"),
        Slot::read("row_seq"),
    ],
);
const SCATTER_TEXELS: EntryPoint = EntryPoint::new(
    "qkv_rope_scatter_texels",
    &[
        Slot::read("qkv"),
        Slot::read("seq"),
        Slot::read_write("q_out"),
        Slot::texture_write("k_cache_tex"),
        Slot::texture_write("v_cache_tex"),
        Slot::read("row_seq"),
    ],
);

/// The scatter's entry point for caches in texel tensors or buffers.
pub(super) fn scatter_entry(texels: bool) -> EntryPoint {
    if texels {
        SCATTER_TEXELS
    } else {
        SCATTER_BUFFERS
    }
}

pub(super) fn scatter_defines(texels: bool) -> Vec<(&'static str, String)> {
    vec![
        ("ROPE_ANGLE", super::ROPE_ANGLE_WGSL.to_string()),
        ("KV_DECL", wgsl_cache_writers(texels, [4, 5])),
    ]
}
