//! Launcher for shaders/qmatmul.wgsl: y = x · Wᵀ (+ residual) with W `[n, k]` quantized
//! (Q8_0, Q4_0, Q4_1 in the device layout of [`DType`]) or plain f32/f16, dequantized inside
//! the kernel. Arithmetic is strict f32 (weights expanded to f32, f32 accumulation); the
//! activations are not quantized, unlike llama.cpp's 8-bit activation path.
//!
//! Options that save dispatches: an RMSNorm of x fused in front ([`QMatmulOptions::norm`]), a
//! residual added behind, and `swiglu`, which reads W as interleaved gate/up rows (`2i` =
//! gate_i, `2i + 1` = up_i, see [`interleave_rows`]) and returns silu(gate) · up, `[.., n / 2]`.
//! [`qkv_rope_scatter`] (gpu::kernels::qkv_rope, re-exported here) is the attention glue after
//! a fused QKV projection; for the interleaved RoPE layout it can instead be that
//! projection's epilogue ([`QkvRope`]).
use super::kv_store::KvRef;
pub use super::qkv_rope::qkv_rope_scatter;
use super::qmatmul_wgsl::block_vec4s;
pub(super) use super::qmatmul_wgsl::QmatmulShader;
use super::{u32_of, Activation};
use crate::gpu::dtype::QUANT_BLOCK;
use crate::gpu::error::{guard, GpuResult};
use crate::gpu::{Binding, Bindings, DType, Defines, KernelSpec, Recorder, Tensor, TexelTensor};

const SOURCE: &str = include_str!("../../../shaders/qmatmul.wgsl");
const KERNEL: &str = "qmatmul";
/// Output columns (rows of W) per invocation for one row of x (decode): 8 shares each x load
/// among 8 weight rows, which beat 4 on lavapipe.
const COLS: usize = 8;
/// Output columns per invocation for 8 rows of x (prefill, batched decode). With 8 columns the
/// 8 x 8 block dot products spill most of their operands; 4 columns made 128x576x1536 Q4_1
/// 1.15-1.5x faster on lavapipe (depending on the host's phase) and the batch-8 decode step
/// 1.35-1.7x. (Before storage-texture weight reads, 8 had won here too.)
const COLS_MULTI_ROW: usize = 4;
/// A one-row GEMV that 8 columns per invocation would spread over fewer workgroups than this
/// takes 4 columns instead, so its workgroups share out more evenly over the cores: SmolLM2's
/// down projection (1x1536x576, 5 workgroups with 8 columns) ran 1.25x faster on lavapipe;
/// the 576-wide O projection, with a short k, did not change.
const FEW_WORKGROUPS: usize = 8;
/// Invocations per workgroup (the shader's WG): small, so even a 576-wide decode GEMV spreads
/// over several workgroups and both cores of a small CPU adapter.
const WG: usize = 16;
/// Rows of x from which qmatmul reads x through a texture copy on CPU adapters.
const X_TEXTURE_MIN_ROWS: usize = 8;

#[derive(Clone, Copy, Debug, Default)]
pub struct QMatmulOptions<'a> {
    /// Added to the output (same shape as the output): the residual stream.
    pub residual: Option<&'a Tensor>,
    /// W rows are interleaved (gate, up) pairs; the output is silu(gate) · up.
    pub swiglu: bool,
    /// With `swiglu`: f32 `[.., n]` (interleaved like W's rows) added to gate and up before
    /// the SwiGLU, e.g. an unmerged LoRA update. Excludes `residual`.
    pub pre_swiglu: Option<&'a Tensor>,
    /// RMS-normalise x first with this f32 `[k]` weight and epsilon (LLaMA's RMSNorm).
    pub norm: Option<(&'a Tensor, f32)>,
    /// f32 `[n]` added before the activation (not with `swiglu`).
    pub bias: Option<&'a Tensor>,
    /// Applied after the bias, before the residual (not with `swiglu`).
    pub activation: Activation,
    /// W is a fused QKV projection: apply RoPE and fill the KV cache in the epilogue (see
    /// [`QkvRope`]); the output is q `[rows, H, D]`. Excludes every other epilogue option.
    pub rope: Option<QkvRope<'a>>,
}

/// The epilogue of [`qkv_rope_scatter`] inside a QKV projection, for the interleaved RoPE
/// layout (adjacent pairs): one dispatch fewer per layer. Operands as qkv_rope_scatter's.
#[derive(Clone, Copy, Debug)]
pub struct QkvRope<'a> {
    pub seq: &'a Tensor,
    pub row_seq: &'a Tensor,
    /// Storage buffers, or on CPU adapters texel tensors (the fused epilogue only; head_dim a
    /// multiple of 4), which attention reads with vector gathers.
    pub k_cache: KvRef<'a>,
    pub v_cache: KvRef<'a>,
    pub n_heads: usize,
    pub theta: f32,
}

/// Storage buffers the fused QKV + RoPE dispatch binds; adapters allowing fewer per stage get
/// the separate qkv_rope_scatter dispatch ([`fused_rope_fits`]).
const ROPE_STORAGE_BUFFERS: u32 = 10;

/// Whether the adapter can bind the fused QKV + RoPE dispatch.
pub fn fused_rope_fits(gpu: &crate::gpu::Gpu) -> bool {
    gpu.limits.max_storage_buffers_per_shader_stage >= ROPE_STORAGE_BUFFERS
}

/// (batch, max_len, n_kv, head_dim) of the caches, after checking `rows` rows of a
/// `width`-wide QKV output, `seq` and `row_seq` against them.
pub(super) fn rope_geometry(
    kernel: &'static str,
    rows: usize,
    width: usize,
    rope: &QkvRope,
) -> GpuResult<(usize, usize, usize, usize)> {
    let (k_cache, v_cache) = (rope.k_cache, rope.v_cache);
    let ks = k_cache.shape();
    guard(
        ks.len() == 4
            && ks == v_cache.shape()
            && k_cache.is_f32()
            && k_cache.is_texture() == v_cache.is_texture(),
        kernel,
        || {
            format!("caches must be f32 [batch, max_len, kv, d] of one shape and kind, got {k_cache:?}, {v_cache:?}")
        },
    )?;
    let (batch, max_len, n_kv, d) = (ks[0], ks[1], ks[2], ks[3]);
    guard(!k_cache.is_texture() || d.is_multiple_of(4), kernel, || {
        format!("caches in textures need a head dim that is a multiple of 4, got {d}")
    })?;
    let want = (rope.n_heads + 2 * n_kv) * d;
    guard(width == want && d % 2 == 0, kernel, || {
        format!("qkv must be [rows, (H + 2 KV) · D = {want}] with D even, got width {width}")
    })?;
    let (seq, row_seq) = (rope.seq, rope.row_seq);
    guard(
        row_seq.dtype() == DType::U32 && row_seq.shape() == [rows, 2],
        kernel,
        || format!("row_seq must be u32 [{rows}, 2] (sequence, index), got {row_seq:?}"),
    )?;
    guard(
        seq.dtype() == DType::U32 && seq.shape() == [batch, 2],
        kernel,
        || format!("seq must be u32 [{batch}, 2] (kv_len, q_offset), got {seq:?}"),
    )?;
    Ok((batch, max_len, n_kv, d))
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct QMatmulParams {
    m: u32,
    n: u32,
    k: u32,
    nb: u32,
    scale_base: u32,
    has_residual: u32,
    swiglu: u32,
    fuse_norm: u32,
    eps: f32,
    has_bias: u32,
    act: u32,
    _pad: u32,
    rope_heads: u32,
    rope_kv: u32,
    rope_dim: u32,
    rope_max_len: u32,
    rope_log2_theta: f32,
    _pad_rope: [u32; 3],
}

/// f32 `[.., n]` (or `[.., n / 2]` with `swiglu`).
#[track_caller]
pub fn qmatmul(
    rec: &mut Recorder,
    x: &Tensor,
    w: &Tensor,
    opts: QMatmulOptions,
) -> GpuResult<Tensor> {
    guard(x.dtype() == DType::F32 && x.rank() >= 1, KERNEL, || {
        format!("x must be f32 [.., k], got {x:?}")
    })?;
    guard(
        w.rank() == 2
            && matches!(
                w.dtype(),
                DType::F32 | DType::F16 | DType::Q8_0 | DType::Q4_0 | DType::Q4_1
            ),
        KERNEL,
        || format!("W must be [n, k] in f32, f16, q8_0, q4_0 or q4_1, got {w:?}"),
    )?;
    let (n, k) = (w.dim(0), w.dim(1));
    guard(x.dim(-1) == k && k % QUANT_BLOCK == 0, KERNEL, || {
        format!("x {x:?} and W {w:?} must share k, a multiple of {QUANT_BLOCK}")
    })?;
    guard(!opts.swiglu || n % 2 == 0, KERNEL, || {
        format!("swiglu needs interleaved gate/up rows (even n), got W {w:?}")
    })?;
    let m = x.numel() / k;
    let out_n = if opts.swiglu { n / 2 } else { n };
    let mut out_shape = x.shape()[..x.rank() - 1].to_vec();
    out_shape.push(out_n);
    if let Some(r) = opts.residual {
        guard(
            r.dtype() == DType::F32 && r.numel() == m * out_n,
            KERNEL,
            || format!("residual must be f32 {out_shape:?}, got {r:?}"),
        )?;
    }
    if let Some(a) = opts.pre_swiglu {
        guard(
            opts.swiglu && opts.residual.is_none() && a.dtype() == DType::F32 && a.numel() == m * n,
            KERNEL,
            || format!("pre_swiglu needs swiglu, no residual and f32 [{m}, {n}], got {a:?}"),
        )?;
    }
    guard(
        !opts.swiglu || (opts.bias.is_none() && opts.activation == Activation::None),
        KERNEL,
        || "bias and activation do not combine with swiglu".to_string(),
    )?;
    if let Some(b) = opts.bias {
        guard(b.dtype() == DType::F32 && b.numel() == n, KERNEL, || {
            format!("bias must be f32 [{n}], got {b:?}")
        })?;
    }
    if let Some((g, _)) = opts.norm {
        guard(g.dtype() == DType::F32 && g.numel() == k, KERNEL, || {
            format!("norm weight must be f32 [{k}], got {g:?}")
        })?;
    }
    let rope_geom = match &opts.rope {
        None => None,
        Some(r) => {
            guard(
                !opts.swiglu
                    && opts.residual.is_none()
                    && opts.pre_swiglu.is_none()
                    && opts.bias.is_none()
                    && opts.activation == Activation::None,
                KERNEL,
                || "rope replaces the epilogue: no swiglu, residual, bias or activation".into(),
            )?;
            guard(fused_rope_fits(rec.gpu()), KERNEL, || {
                format!(
                    "the fused QKV + RoPE dispatch binds {ROPE_STORAGE_BUFFERS} storage buffers, \
                     the adapter allows {}: use qkv_rope_scatter",
                    rec.gpu().limits.max_storage_buffers_per_shader_stage
                )
            })?;
            Some(rope_geometry(KERNEL, m, n, r)?)
        }
    };
    if let (Some(r), Some((_, _, _, d))) = (&opts.rope, rope_geom) {
        out_shape = vec![m, r.n_heads, d];
    }
    let nb = k / QUANT_BLOCK;
    u32_of(n * k, KERNEL, "n*k")?;
    u32_of(m * k.max(n), KERNEL, "m*k")?;
    let qv = block_vec4s(w.dtype());
    // 16 rows per invocation ran ~1.1x faster per row in a 344-row prefill on lavapipe, but
    // its unrolled shader takes LLVM over ten seconds to compile: not worth it.
    let rows = match m {
        1 => 1,
        2..=4 => 4,
        _ => 8,
    };
    let cols = if rows == 8 || (rows == 1 && n.div_ceil(WG * COLS) < FEW_WORKGROUPS) {
        COLS_MULTI_ROW
    } else {
        COLS
    };
    let params = QMatmulParams {
        m: m as u32,
        n: n as u32,
        k: k as u32,
        nb: nb as u32,
        scale_base: (n * nb * qv * 4) as u32,
        has_residual: if opts.pre_swiglu.is_some() {
            2
        } else {
            opts.residual.is_some() as u32
        },
        swiglu: opts.swiglu as u32,
        fuse_norm: opts.norm.is_some() as u32,
        eps: opts.norm.map_or(0.0, |(_, e)| e),
        has_bias: opts.bias.is_some() as u32,
        act: opts.activation.code(),
        _pad: 0,
        rope_heads: opts.rope.map_or(0, |r| r.n_heads as u32),
        rope_kv: rope_geom.map_or(0, |g| g.2 as u32),
        rope_dim: rope_geom.map_or(0, |g| g.3 as u32),
        rope_max_len: rope_geom.map_or(0, |g| g.1 as u32),
        rope_log2_theta: opts.rope.map_or(0.0, |r| (r.theta as f64).log2() as f32),
        _pad_rope: [0; 3],
    };
    // Weights with a texture copy are read through it (see gpu::weight_texture), and so is x
    // of 8 rows or more where the registry wants texture reads: the copy costs ~30 us on
    // lavapipe and saves a loop over the lanes per load (128x576x1536: 5-12 % faster; a
    // one-row GEMV: slower by the copy).
    let w_texture = w.weight_texture();
    let norm_texture = opts.norm.and_then(|(g, _)| g.weight_texture());
    // x written with a texel copy (Tensor::empty_activation) is read from it, no copy needed.
    let x_texels = x.texels().filter(|t| t.numel() == x.numel());
    let x_texture =
        if x_texels.is_none() && rec.gpu().registry.texture_weights() && m >= X_TEXTURE_MIN_ROWS {
            rec.texture_copy(x)
        } else {
            None
        };
    let x_tex = x_texture.is_some();
    // A residual with a texel copy is read a texel per 4 columns (not with swiglu, whose
    // residual columns are halved).
    let residual_texels = opts
        .residual
        .and_then(|r| r.texels())
        .filter(|t| !opts.swiglu && n % 4 == 0 && t.numel() == m * n);
    // The output gets a texel copy for the GEMV that reads it next where whole texels are
    // written by one invocation: 4 columns, or with swiglu 8 interleaved ones.
    // The fused QKV epilogue writes q's texels 4 columns at a time as it does the caches'.
    let out_texels = rec.gpu().registry.texel_activations()
        && match &opts.rope {
            Some(r) => r.k_cache.is_texture(),
            None => out_n % 4 == 0 && (!opts.swiglu || cols == 8),
        }
        && TexelTensor::fits(rec.gpu(), &out_shape);
    let shader = QmatmulShader {
        dtype: w.dtype(),
        rows,
        cols,
        fuse_norm: opts.norm.is_some(),
        scales_vec4: n % 4 == 0,
        subgroup: rec.gpu().registry.subgroup_loads(),
        rope: opts.rope.is_some(),
        kv_texels: opts.rope.is_some_and(|r| r.k_cache.is_texture()),
        swiglu: opts.swiglu,
        w_texture: w_texture.is_some(),
        norm_texture: norm_texture.is_some(),
        x_texels: x_texels.is_some(),
        x_texture: x_tex,
        residual_texels: residual_texels.is_some(),
        out_texels,
    };
    let build = || shader.defines();
    let key = format!("{shader:?}");
    let bindings = shader.bindings();
    let spec = KernelSpec {
        family: KERNEL,
        source: SOURCE,
        entry: "qmatmul",
        defines: Defines::Generated { key, build: &build },
        bindings: Bindings(&bindings),
    };
    let out = if out_texels {
        Tensor::empty_activation(rec.gpu(), &out_shape)?
    } else {
        Tensor::empty(rec.gpu(), &out_shape, DType::F32)?
    };
    let residual = opts.residual.or(opts.pre_swiglu).unwrap_or(x);
    let norm_w = opts.norm.map_or(x, |(g, _)| g);
    let bias = opts.bias.unwrap_or(x);
    let groups = [
        u32_of(n.div_ceil(WG * cols), KERNEL, "column groups")?,
        u32_of(m.div_ceil(rows), KERNEL, "row groups")?,
        1,
    ];
    let w_binding = match w_texture {
        Some(view) => Binding::Texture(view),
        None => Binding::Tensor(w),
    };
    let x_binding = match (x_texels, &x_texture) {
        (Some(t), _) => Binding::Texture(t.view()),
        (None, Some(view)) => Binding::Texture(view),
        (None, None) => Binding::Tensor(x),
    };
    let mut tensors = vec![
        x_binding,
        w_binding,
        match residual_texels {
            Some(t) => Binding::Texture(t.view()),
            None => Binding::Tensor(residual),
        },
        Binding::Tensor(&out),
        match norm_texture {
            Some(view) => Binding::Texture(view),
            None => Binding::Tensor(norm_w),
        },
        Binding::Tensor(bias),
    ];
    if let Some(r) = &opts.rope {
        tensors.extend([
            Binding::Tensor(r.seq),
            Binding::Tensor(r.row_seq),
            r.k_cache.write_binding(),
            r.v_cache.write_binding(),
        ]);
    }
    if let Some(t) = out.texels() {
        tensors.push(Binding::Texture(t.view()));
    }
    rec.dispatch_bindings(&spec, &params, &tensors, groups)?;
    Ok(out)
}

/// interleaved as (gate_0, up_0, gate_1, up_1, ..) for [`QMatmulOptions::swiglu`].
pub fn interleave_rows(gate: &[u8], up: &[u8], row_bytes: usize) -> Vec<u8> {
    assert_eq!(
        gate.len(),
        up.len(),
        "interleave_rows: gate and up differ in size"
    );
    let mut out = Vec::with_capacity(gate.len() * 2);
    for (g, u) in gate.chunks_exact(row_bytes).zip(up.chunks_exact(row_bytes)) {
        out.extend_from_slice(g);
        out.extend_from_slice(u);
    }
    out
}
