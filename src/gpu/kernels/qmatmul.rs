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
use super::kv_store::{wgsl_cache_writers, KvRef};
pub use super::qkv_rope::qkv_rope_scatter;
use super::{u32_of, Activation, ACTIVATIONS_WGSL};
use crate::gpu::error::{guard, GpuResult};
use crate::gpu::tensor::{QUANT_BLOCK, QUANT_ROW_TILE};
use crate::gpu::texel_tensor::{wgsl_load, wgsl_store};
use crate::gpu::weight_texture::{
    wgsl_buffer_fn, wgsl_buffer_load, wgsl_texture_fn, wgsl_texture_load,
};
use crate::gpu::{Access, Binding, DType, Defines, KernelSpec, Recorder, Tensor, TexelTensor};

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

const ROPE_SOURCE: &str = include_str!("../../../shaders/qmatmul_rope.wgsl");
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

/// vec4<u32> words of one 32-element block of W.
fn block_vec4s(dtype: DType) -> usize {
    match dtype {
        DType::Q8_0 => 2,
        DType::Q4_0 | DType::Q4_1 => 1,
        DType::F16 => 4,
        _ => 8,
    }
}

/// The body of `block_dot` for W's dtype (parameters q0.., s, x0..x7, xsum).
fn block_dot(dtype: DType) -> String {
    const C: [&str; 4] = ["x", "y", "z", "w"];
    let terms: Vec<String> = match dtype {
        DType::Q4_0 | DType::Q4_1 => (0..8)
            .map(|t| {
                format!(
                    "dot(nib_{}(q0.{}), x{t})",
                    if t < 4 { "lo" } else { "hi" },
                    C[t % 4]
                )
            })
            .collect(),
        DType::Q8_0 => (0..8)
            .map(|t| format!("dot(i8x4(q{}.{}), x{t})", t / 4, C[t % 4]))
            .collect(),
        DType::F16 => (0..8)
            .map(|t| {
                let (v, c) = (t / 2, (t % 2) * 2);
                format!(
                    "dot(vec4<f32>(unpack2x16float(q{v}.{}), unpack2x16float(q{v}.{})), x{t})",
                    C[c],
                    C[c + 1]
                )
            })
            .collect(),
        _ => (0..8)
            .map(|t| format!("dot(bitcast<vec4<f32>>(q{t}), x{t})"))
            .collect(),
    };
    let ret = match dtype {
        DType::Q4_1 => "let dm = unpack2x16float(s);\n    return dm.x * a + dm.y * xsum;",
        DType::Q4_0 => "return bitcast<f32>(s) * (a - 8.0 * xsum);",
        DType::Q8_0 => "return bitcast<f32>(s) * a;",
        _ => "return a;",
    };
    // The dot(w, x) terms as one chain of vec4 fma, summed once: lavapipe keeps a separate
    // multiply and add for each dot but emits a fused instruction for fma (5-10 % faster
    // GEMVs, `navagent-gpu bench qmatmul`).
    let pairs: Vec<(&str, &str)> = terms
        .iter()
        .map(|t| {
            let args = &t["dot(".len()..t.len() - 1];
            args.rsplit_once(", ").expect("dot(w, x) term")
        })
        .collect();
    let mut body = format!("var v = {} * {};\n    ", pairs[0].0, pairs[0].1);
    for (w, x) in &pairs[1..] {
        body += &format!("v = fma({w}, {x}, v);\n    ");
    }
    format!("{body}let a = dot(v, vec4<f32>(1.0));\n    {ret}")
}

/// Which epilogue the unrolled kernel calls with its accumulators.
#[derive(Clone, Copy, PartialEq)]
enum Finish {
    /// `finish` per vec4 of columns.
    Plain,
    /// `finish_rope` (shaders/qmatmul_rope.wgsl) per vec4 of columns.
    Rope,
    /// `finish_swiglu_texel` once for both vec4s of 8 interleaved columns (COLS = 8).
    SwigluTexel,
}

/// The unrolled per-block code and its setup/finish for `rows` rows of x.
/// `scales_vec4`: W's row count is a multiple of 4, so the scales of 4 rows at one block are
/// one aligned vec4 of the block-major scale plane.
/// `shared_x`: the 8 vec4 of x per block and row are loaded one per subgroup lane and
/// broadcast (subgroups of at least 8 lanes, all active), so each lane issues 1 load instead
/// of 8: on lavapipe every load is a per-lane loop, so this cuts most of the multi-row cost.
fn unrolled(
    dtype: DType,
    rows: usize,
    cols: usize,
    fuse_norm: bool,
    scales_vec4: bool,
    shared_x: bool,
    epilogue: Finish,
) -> [(&'static str, String); 7] {
    const C: [&str; 4] = ["x", "y", "z", "w"];
    let qv = block_vec4s(dtype);
    let mut setup = String::new();
    let mut body = String::new();
    let finish_fn = match epilogue {
        Finish::Plain => "finish",
        Finish::Rope => "finish_rope",
        Finish::SwigluTexel => "finish_swiglu_texel",
    };
    let mut finish = String::new();
    if shared_x {
        setup += "let lane8 = sg_lane & 7u;\n    ";
    }
    if dtype.is_quantized() && scales_vec4 {
        for h in 0..cols / 4 {
            body += &format!(
                "let sv{h} = wload((p.scale_base + j * p.n + c0 + {}u) >> 2u);\n        ",
                4 * h
            );
        }
    }
    if dtype.is_quantized() {
        // The quant plane's row tiles (gpu::tensor::quant_block_slot): an invocation's
        // columns, clamped or not, lie in one tile, whose width sets the stride of j.
        setup += &format!(
            "let tile_width = min({QUANT_ROW_TILE}u, p.n - (min(c0, p.n - 1u) & ~{}u));\n    ",
            QUANT_ROW_TILE - 1
        );
        body += "let jw = j * tile_width;\n        ";
    }
    for c in 0..cols {
        setup += &format!("let row{c} = min(c0 + {c}u, p.n - 1u);\n    ");
        if dtype.is_quantized() {
            setup += &format!(
                "let wrow{c} = (row{c} & ~{m}u) * p.nb + (row{c} & {m}u);\n    ",
                m = QUANT_ROW_TILE - 1
            );
            body += &format!("let b{c} = wrow{c} + jw;\n        ");
        } else {
            setup += &format!("let wrow{c} = row{c} * p.nb;\n    ");
            body += &format!("let b{c} = wrow{c} + j;\n        ");
        }
        for t in 0..qv {
            body += &format!("let q{c}_{t} = wload(b{c} * {qv}u + {t}u);\n        ");
        }
        let s = match (dtype.is_quantized(), scales_vec4) {
            (false, _) => "0u".to_string(),
            (true, true) => format!("sv{}.{}", c / 4, C[c % 4]),
            (true, false) => format!("scale_word(j * p.n + row{c})"),
        };
        body += &format!("let s{c} = {s};\n        ");
    }
    if fuse_norm {
        // The norm weights are the same for every lane: shared like x when subgroups allow
        // (8 per-lane load loops per block become 1 on lavapipe: ~25 % of a fused GEMV).
        if shared_x {
            body += "let gl = norm_load(j * 8u + lane8);\n        ";
        }
        for t in 0..8 {
            let load = if shared_x {
                format!("subgroupBroadcast(gl, {t}u)")
            } else {
                format!("norm_load(j * 8u + {t}u)")
            };
            body += &format!("let g{t} = {load};\n        ");
        }
    }
    for r in 0..rows {
        setup +=
            &format!("let xrow{r} = min(r0 + {r}u, p.m - 1u) * k4;\n    var ss{r} = 0.0;\n    ");
        for h in 0..cols / 4 {
            setup += &format!("var acc{r}_{h} = vec4<f32>(0.0);\n    ");
        }
        body += &format!("let xb{r} = xrow{r} + j * 8u;\n        ");
        if shared_x {
            body += &format!("let xl{r} = xload(xb{r} + lane8);\n        ");
        }
        for t in 0..8 {
            let load = if shared_x {
                format!("subgroupBroadcast(xl{r}, {t}u)")
            } else {
                format!("xload(xb{r} + {t}u)")
            };
            if fuse_norm {
                body += &format!(
                    "let xr{r}_{t} = {load};\n        ss{r} = ss{r} + dot(xr{r}_{t}, xr{r}_{t});\n        let x{r}_{t} = xr{r}_{t} * g{t};\n        "
                );
            } else {
                body += &format!("let x{r}_{t} = {load};\n        ");
            }
        }
        let xs: Vec<String> = (0..8).map(|t| format!("x{r}_{t}")).collect();
        body += &format!(
            "let xs{r} = dot({}, vec4<f32>(1.0));\n        ",
            xs.join(" + ")
        );
        for h in 0..cols / 4 {
            let dots: Vec<String> = (4 * h..4 * h + 4)
                .map(|c| {
                    let qs: Vec<String> = (0..qv).map(|t| format!("q{c}_{t}")).collect();
                    format!(
                        "block_dot({}, s{c}, {}, xs{r})",
                        qs.join(", "),
                        xs.join(", ")
                    )
                })
                .collect();
            body += &format!(
                "acc{r}_{h} = acc{r}_{h} + vec4<f32>({});\n        ",
                dots.join(",\n            ")
            );
            if epilogue != Finish::SwigluTexel {
                finish += &format!(
                    "{finish_fn}(r0 + {r}u, c0 + {}u, acc{r}_{h}, ss{r});\n    ",
                    4 * h
                );
            }
        }
        if epilogue == Finish::SwigluTexel {
            finish += &format!("{finish_fn}(r0 + {r}u, c0, acc{r}_0, acc{r}_1, ss{r});\n    ");
        }
    }
    let params: Vec<String> = (0..qv).map(|t| format!("q{t}: vec4<u32>")).collect();
    [
        ("SETUP", setup),
        ("BLOCK_BODY", body),
        ("FINISH", finish),
        ("BLOCK_DOT_PARAMS", params.join(", ")),
        ("BLOCK_DOT", block_dot(dtype)),
        (
            "EXTRA_BUILTINS",
            if shared_x {
                ", @builtin(subgroup_invocation_id) sg_lane: u32"
            } else {
                ""
            }
            .to_string(),
        ),
        (
            // Broadcasts need every lane of the subgroup; spare lanes compute clamped rows and
            // write nothing (the finish functions check the column).
            "EARLY_EXIT",
            if shared_x {
                ""
            } else {
                "if (c0 >= p.n) {\n        return;\n    }"
            }
            .to_string(),
        ),
    ]
}

/// x f32 `[.., k]`; W `[n, k]` in Q8_0/Q4_0/Q4_1/F32/F16 with k a multiple of 32. Returns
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
        bindings: &bindings,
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

/// Everything the generated qmatmul WGSL and its bindings depend on: one pipeline. The
/// launcher fills it from its operands and the registry; the WGSL variants test enumerates it.
#[derive(Clone, Copy, Debug)]
pub(super) struct QmatmulShader {
    pub dtype: DType,
    /// Rows of x and columns of y per invocation.
    pub rows: usize,
    pub cols: usize,
    pub fuse_norm: bool,
    /// W's row count is a multiple of 4 (scales of 4 rows load as one vec4).
    pub scales_vec4: bool,
    /// x and norm loads shared across 8 subgroup lanes.
    pub subgroup: bool,
    /// The fused QKV + RoPE epilogue, with the caches as texel tensors (`kv_texels`) or buffers.
    pub rope: bool,
    pub kv_texels: bool,
    pub swiglu: bool,
    /// Operands read through texture copies or texel tensors instead of their buffers.
    pub w_texture: bool,
    pub norm_texture: bool,
    pub x_texels: bool,
    pub x_texture: bool,
    pub residual_texels: bool,
    /// y also written into a texel tensor.
    pub out_texels: bool,
}

impl QmatmulShader {
    pub(super) fn defines(&self) -> Vec<(&'static str, String)> {
        let mut defines = vec![
            ("ROWS", self.rows.to_string()),
            ("COLS", self.cols.to_string()),
            ("ROPE_ANGLE", super::ROPE_ANGLE_WGSL.to_string()),
            ("ACTIVATIONS", ACTIVATIONS_WGSL.to_string()),
        ];
        let epilogue = match (self.rope, self.swiglu && self.out_texels) {
            (true, _) => Finish::Rope,
            (false, true) => Finish::SwigluTexel,
            (false, false) => Finish::Plain,
        };
        defines.extend(unrolled(
            self.dtype,
            self.rows,
            self.cols,
            self.fuse_norm,
            self.scales_vec4,
            self.subgroup,
            epilogue,
        ));
        defines.push(("Y_TEXELS", self.out_texels.to_string()));
        defines.push((
            "Y_TEXELS_DECL",
            if self.out_texels {
                // After the fused QKV epilogue's bindings (7-10) when it has them.
                wgsl_store(if self.rope { 11 } else { 7 }, "y_texels", "ystore")
            } else {
                "fn ystore(i: u32, v: vec4<f32>) {}".to_string()
            },
        ));
        let rope_source = if self.rope { ROPE_SOURCE } else { "" };
        defines.push(("ROPE_FINISH", rope_source.to_string()));
        defines.push(("KV_TEXELS", self.kv_texels.to_string()));
        defines.push(("KV_STORES", wgsl_cache_writers(self.kv_texels, [9, 10])));
        let w_decl = match self.w_texture {
            true => wgsl_texture_load(2, "w"),
            false => wgsl_buffer_load(2, "w"),
        };
        defines.push(("W_DECL", w_decl));
        defines.push(("RESIDUAL_DECL", residual_decl(self.residual_texels)));
        let norm_words = match self.norm_texture {
            true => wgsl_texture_fn(5, "norm_w", "norm_words"),
            false => wgsl_buffer_fn(5, "norm_w", "norm_words"),
        };
        defines.push((
            "NORM_DECL",
            format!(
                "{norm_words}\nfn norm_load(i: u32) -> vec4<f32> {{\n    \
                 return bitcast<vec4<f32>>(norm_words(i));\n}}"
            ),
        ));
        defines.push((
            "X_DECL",
            if self.x_texels {
                wgsl_load(1, "x_texels", "xload")
            } else {
                x_decl(self.x_texture)
            },
        ));
        defines
    }

    /// Bindings 1.. in order: x, W, residual, y, norm weight, bias, [seq, row_seq, k and v
    /// caches], [y's texels].
    pub(super) fn bindings(&self) -> Vec<Access> {
        let mut bindings = vec![
            if self.x_texels {
                Access::Texture
            } else if self.x_texture {
                Access::TextureU32
            } else {
                Access::Read
            },
            if self.w_texture {
                Access::TextureU32
            } else {
                Access::Read
            },
            if self.residual_texels {
                Access::Texture
            } else {
                Access::Read
            },
            Access::ReadWrite,
            if self.norm_texture {
                Access::TextureU32
            } else {
                Access::Read
            },
            Access::Read,
        ];
        if self.rope {
            let cache = if self.kv_texels {
                Access::TextureWrite
            } else {
                Access::ReadWrite
            };
            bindings.extend([Access::Read, Access::Read, cache, cache]);
        }
        if self.out_texels {
            bindings.push(Access::TextureWrite);
        }
        bindings
    }
}

/// Binding 3: `residual_at(i)` and `residual4(row, c0)` from the buffer, or from a texel copy
/// (n a multiple of 4).
fn residual_decl(texels: bool) -> String {
    if texels {
        format!(
            "{}fn residual_at(i: u32) -> f32 {{\n    return residual_vec4(i >> 2u)[i & 3u];\n}}\n\
             fn residual4(row: u32, c0: u32) -> vec4<f32> {{\n    \
             return residual_vec4((row * p.n + c0) >> 2u);\n}}",
            wgsl_load(3, "residual_texels", "residual_vec4")
        )
    } else {
        "@group(0) @binding(3) var<storage, read> residual: array<f32>;\n\
         fn residual_at(i: u32) -> f32 {\n    return residual[i];\n}\n\
         fn residual4(row: u32, c0: u32) -> vec4<f32> {\n    \
         var r = vec4<f32>(0.0);\n    \
         for (var c = 0u; c < 4u; c = c + 1u) {\n        \
         if (c0 + c < p.n) {\n            r[c] = residual[row * p.n + c0 + c];\n        }\n    }\n    \
         return r;\n}"
            .to_string()
    }
}

/// `xload(i)`: vec4 `i` of x, from its texture copy or its buffer.
fn x_decl(texture: bool) -> String {
    let words = if texture {
        wgsl_texture_fn(1, "x", "xload_words")
    } else {
        wgsl_buffer_fn(1, "x", "xload_words")
    };
    format!("{words}\nfn xload(i: u32) -> vec4<f32> {{\n    return bitcast<vec4<f32>>(xload_words(i));\n}}")
}

/// Rows of `gate` and `up` (`[n, row_bytes]` each, row-major, any element or block format)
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
