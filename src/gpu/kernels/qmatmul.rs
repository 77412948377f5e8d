//! Launcher for shaders/qmatmul.wgsl: y = x · Wᵀ (+ residual) with W `[n, k]` quantized
//! (Q8_0, Q4_0, Q4_1 in the device layout of [`DType`]) or plain f32/f16, dequantized inside
//! the kernel. Arithmetic is strict f32 (weights expanded to f32, f32 accumulation); the
//! activations are not quantized, unlike llama.cpp's 8-bit activation path.
//!
//! The `swiglu` option reads W as interleaved gate/up rows (`2i` = gate_i, `2i + 1` = up_i,
//! see [`interleave_rows`]) and returns silu(gate) · up, `[.., n / 2]`.
use super::u32_of;
use crate::gpu::error::{guard, GpuResult};
use crate::gpu::tensor::QUANT_BLOCK;
use crate::gpu::{Access, DType, KernelSpec, Recorder, Tensor};

const SOURCE: &str = include_str!("../../../shaders/qmatmul.wgsl");
const KERNEL: &str = "qmatmul";

#[derive(Clone, Copy, Debug, Default)]
pub struct QMatmulOptions<'a> {
    /// Added to the output (same shape as the output): the residual stream.
    pub residual: Option<&'a Tensor>,
    /// W rows are interleaved (gate, up) pairs; the output is silu(gate) · up.
    pub swiglu: bool,
    /// With `swiglu`: f32 `[.., n]` (interleaved like W's rows) added to gate and up before
    /// the SwiGLU, e.g. an unmerged LoRA update. Excludes `residual`.
    pub pre_swiglu: Option<&'a Tensor>,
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
    _pad: u32,
}

/// (vec4 words per block, WGSL that loads the scale, WGSL body of block_dot).
fn dtype_code(dtype: DType) -> (u32, &'static str, &'static str) {
    match dtype {
        DType::Q4_1 => (1, "scale_word(b)", concat!(
            "var a = 0.0;\n    for (var t = 0u; t < 4u; t = t + 1u) {\n        a = a + dot(nib_lo(qq[0][t]), xv[t]) + dot(nib_hi(qq[0][t]), xv[t + 4u]);\n    }\n",
            "    let dm = unpack2x16float(s);\n    return dm.x * a + dm.y * xsum;")),
        DType::Q4_0 => (1, "scale_word(b)", concat!(
            "var a = 0.0;\n    for (var t = 0u; t < 4u; t = t + 1u) {\n        a = a + dot(nib_lo(qq[0][t]), xv[t]) + dot(nib_hi(qq[0][t]), xv[t + 4u]);\n    }\n",
            "    return bitcast<f32>(s) * (a - 8.0 * xsum);")),
        DType::Q8_0 => (2, "scale_word(b)", "var a = 0.0;
    for (var t = 0u; t < 4u; t = t + 1u) {
        a = a + dot(i8x4(qq[0][t]), xv[t]) + dot(i8x4(qq[1][t]), xv[t + 4u]);
    }
    return bitcast<f32>(s) * a;"),
        DType::F16 => (4, "0u", "var a = 0.0;
    for (var t = 0u; t < 8u; t = t + 1u) {
        let v = qq[t >> 1u];
        let i = (t & 1u) * 2u;
        a = a + dot(vec4<f32>(unpack2x16float(v[i]), unpack2x16float(v[i + 1u])), xv[t]);
    }
    return a;"),
        _ => (8, "0u", "var a = 0.0;
    for (var t = 0u; t < 8u; t = t + 1u) {
        a = a + dot(bitcast<vec4<f32>>(qq[t]), xv[t]);
    }
    return a;"),
    }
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
    let nb = k / QUANT_BLOCK;
    u32_of(n * k, KERNEL, "n*k")?;
    u32_of(m * k.max(n), KERNEL, "m*k")?;
    let (qv, scale_load, block_dot) = dtype_code(w.dtype());
    let rows = if m == 1 {
        1
    } else if m <= 4 {
        4
    } else {
        8
    };
    let params = QMatmulParams {
        m: m as u32,
        n: n as u32,
        k: k as u32,
        nb: nb as u32,
        scale_base: (n * nb) as u32 * qv * 4,
        has_residual: if opts.pre_swiglu.is_some() {
            2
        } else {
            opts.residual.is_some() as u32
        },
        swiglu: opts.swiglu as u32,
        _pad: 0,
    };
    let defines = [
        ("ROWS", rows.to_string()),
        ("QV", qv.to_string()),
        ("SCALE_LOAD", scale_load.to_string()),
        ("BLOCK_DOT", block_dot.to_string()),
    ];
    let spec = KernelSpec {
        family: KERNEL,
        source: SOURCE,
        entry: "qmatmul",
        defines: &defines,
        bindings: &[Access::Read, Access::Read, Access::Read, Access::ReadWrite],
    };
    let out = Tensor::empty(rec.gpu(), &out_shape, DType::F32)?;
    let residual = opts.residual.or(opts.pre_swiglu).unwrap_or(x);
    let groups = [
        u32_of(n.div_ceil(64 * 4), KERNEL, "column groups")?,
        u32_of(m.div_ceil(rows), KERNEL, "row groups")?,
        1,
    ];
    rec.dispatch(&spec, &params, &[x, w, residual, &out], groups)?;
    Ok(out)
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
