//! Launcher for shaders/lora.wgsl: y = act(x·W + bias + (alpha/r)·(x·A)·B) with the adapter
//! kept apart from W (so adapters can be swapped per request), and `merge_lora` for
//! `--merge-lora`.
//!
//! Layouts: x f32 `[.., in]`; W f32 or f16, `[in, out]` or with `transpose_w` `[out, in]`
//! (a Linear weight); bias f32 `[out]`. The adapter is f32 (adapters are small: a loader
//! converts f16/bf16 ones on load), in PEFT's layout `lora_A.weight [r, in]`,
//! `lora_B.weight [out, r]` ([`LoraLayout::Peft`]) or plain `A [in, r]`, `B [r, out]`.
//! x·W and x·A go through the matmul/GEMV launchers; one more dispatch adds the rank-r update.
use super::matmul::{matmul, MatmulOptions};
use super::{u32_of, Activation, ACTIVATIONS_WGSL};
use crate::gpu::error::{guard, GpuResult};
use crate::gpu::{grid_1d, DType, Defines, EntryPoint, KernelSpec, Recorder, Slot, Tensor};

const SOURCE: &str = include_str!("../../../shaders/lora.wgsl");
const KERNEL: &str = "lora";

#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum LoraLayout {
    /// PEFT / torch Linear weights: A [r, in], B [out, r].
    #[default]
    Peft,
    /// A [in, r], B [r, out], so the update is literally x·A·B.
    Plain,
}

/// One adapter for one weight: scale = alpha / r.
#[derive(Clone, Copy, Debug)]
pub struct LoraAdapter<'a> {
    pub a: &'a Tensor,
    pub b: &'a Tensor,
    pub layout: LoraLayout,
    pub alpha: f32,
}

#[derive(Clone, Copy, Debug, Default)]
pub struct LoraOptions {
    /// W stored [out, in].
    pub transpose_w: bool,
    pub activation: Activation,
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct LoraParams {
    rows: u32,
    n_in: u32,
    n_out: u32,
    r: u32,
    a_stride_i: u32,
    a_stride_t: u32,
    b_stride_t: u32,
    b_stride_o: u32,
    w_transposed: u32,
    act: u32,
    scale: f32,
    _pad: u32,
}

/// (in, out, r) of the adapter, checked against W's (in, out).
#[track_caller]
fn check_adapter(lora: &LoraAdapter, n_in: usize, n_out: usize) -> GpuResult<usize> {
    let (a, b) = (lora.a, lora.b);
    guard(
        a.dtype() == DType::F32 && b.dtype() == DType::F32 && a.rank() == 2 && b.rank() == 2,
        KERNEL,
        || format!("LoRA A and B must be f32 matrices, got A {a:?}, B {b:?}"),
    )?;
    let (a_in, r, b_r, b_out) = match lora.layout {
        LoraLayout::Peft => (a.dim(1), a.dim(0), b.dim(1), b.dim(0)),
        LoraLayout::Plain => (a.dim(0), a.dim(1), b.dim(0), b.dim(1)),
    };
    let want = match lora.layout {
        LoraLayout::Peft => format!("A [r, in = {n_in}] and B [out = {n_out}, r]"),
        LoraLayout::Plain => format!("A [in = {n_in}, r] and B [r, out = {n_out}]"),
    };
    guard(
        a_in == n_in && b_out == n_out && r == b_r && r > 0,
        KERNEL,
        || {
            format!(
                "{:?} layout wants {want} with the same r; got A {a:?} (in {a_in}, r {r}), B {b:?} (r {b_r}, out {b_out})",
                lora.layout
            )
        },
    )?;
    Ok(r)
}

fn params(lora: &LoraAdapter, rows: usize, n_in: usize, n_out: usize, r: usize) -> LoraParams {
    let ((a_i, a_t), (b_t, b_o)) = match lora.layout {
        LoraLayout::Peft => ((1, n_in), (1, r)),
        LoraLayout::Plain => ((r, 1), (n_out, 1)),
    };
    LoraParams {
        rows: rows as u32,
        n_in: n_in as u32,
        n_out: n_out as u32,
        r: r as u32,
        a_stride_i: a_i as u32,
        a_stride_t: a_t as u32,
        b_stride_t: b_t as u32,
        b_stride_o: b_o as u32,
        w_transposed: 0,
        act: 0,
        scale: lora.alpha / r as f32,
        _pad: 0,
    }
}

/// x·W + bias, x·A, B, out.
const LORA_UPDATE: EntryPoint = EntryPoint::new(
    "lora_update",
    &[
        Slot::read("base"),
        Slot::read("u"),
        Slot::read("lb"),
        Slot::read_write("out"),
    ],
);
/// W, A, B, the merged W.
const LORA_MERGE_F32: EntryPoint = EntryPoint::new(
    "lora_merge_f32",
    &[
        Slot::read("base"),
        Slot::read("a"),
        Slot::read("lb"),
        Slot::read_write("out"),
    ],
);
const LORA_MERGE_F16: EntryPoint = EntryPoint::new(
    "lora_merge_f16",
    &[
        Slot::read("w16"),
        Slot::read("a"),
        Slot::read("lb"),
        Slot::read_write("out16"),
    ],
);
/// Every entry point this launcher dispatches, for the WGSL variants test.
#[cfg(test)]
pub(super) const ENTRY_POINTS: &[EntryPoint] = &[LORA_UPDATE, LORA_MERGE_F32, LORA_MERGE_F16];

fn spec<'a>(entry: EntryPoint, defines: &'a [(&'static str, String)]) -> KernelSpec<'a> {
    KernelSpec {
        family: KERNEL,
        source: SOURCE,
        entry: entry.name,
        defines: Defines::Given(defines),
        bindings: entry.bindings,
    }
}

/// act(x·W + bias + (alpha/r)·(x·A)·B); returns f32 [.., out].
#[track_caller]
pub fn lora_linear(
    rec: &mut Recorder,
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    lora: &LoraAdapter,
    opts: LoraOptions,
) -> GpuResult<Tensor> {
    guard(x.dtype() == DType::F32 && x.rank() >= 1, KERNEL, || {
        format!("x must be f32 [.., in], got {x:?}")
    })?;
    guard(w.rank() == 2, KERNEL, || {
        format!("W must be a matrix, got {w:?}")
    })?;
    let (n_in, n_out) = if opts.transpose_w {
        (w.dim(1), w.dim(0))
    } else {
        (w.dim(0), w.dim(1))
    };
    guard(x.dim(-1) == n_in, KERNEL, || {
        format!(
            "x {x:?} has in = {} but W {w:?} (transpose_w = {}) has in = {n_in}",
            x.dim(-1),
            opts.transpose_w
        )
    })?;
    let r = check_adapter(lora, n_in, n_out)?;
    let rows = x.numel() / n_in.max(1);
    // Rank >= 2 so matmul sees [.., m, in].
    let x2 = if x.rank() == 1 {
        x.reshape(&[1, n_in])?
    } else {
        x.clone()
    };
    let base = matmul(
        rec,
        &x2,
        w,
        bias,
        MatmulOptions {
            transpose_b: opts.transpose_w,
            activation: Activation::None,
        },
    )?;
    let u = matmul(
        rec,
        &x2,
        lora.a,
        None,
        MatmulOptions {
            transpose_b: lora.layout == LoraLayout::Peft,
            activation: Activation::None,
        },
    )?;
    let mut out_shape = x.shape()[..x.rank() - 1].to_vec();
    out_shape.push(n_out);
    let out = Tensor::empty(rec.gpu(), &out_shape, DType::F32)?;
    u32_of(rows * n_out.max(r), KERNEL, "rows * out")?;
    let p = LoraParams {
        act: opts.activation.code(),
        ..params(lora, rows, n_in, n_out, r)
    };
    let defines = [("ACTIVATIONS", ACTIVATIONS_WGSL.to_string())];
    let groups = grid_1d(rec.gpu(), (rows * n_out.div_ceil(4)).div_ceil(64) as u32);
    rec.dispatch(
        &spec(LORA_UPDATE, &defines),
        &p,
        &[&base, &u, lora.b, &out],
        groups,
    )?;
    Ok(out)
}

/// W + (alpha/r)·A·B in W's own layout and dtype (f32, or f16 rounded once after the f32 sum).
#[track_caller]
pub fn merge_lora(
    rec: &mut Recorder,
    w: &Tensor,
    lora: &LoraAdapter,
    transpose_w: bool,
) -> GpuResult<Tensor> {
    guard(
        w.rank() == 2 && matches!(w.dtype(), DType::F32 | DType::F16),
        KERNEL,
        || format!("W must be an f32 or f16 matrix, got {w:?}"),
    )?;
    let (n_in, n_out) = if transpose_w {
        (w.dim(1), w.dim(0))
    } else {
        (w.dim(0), w.dim(1))
    };
    let r = check_adapter(lora, n_in, n_out)?;
    let total = u32_of(n_in * n_out, KERNEL, "W elements")? as usize;
    let out = Tensor::empty(rec.gpu(), w.shape(), w.dtype())?;
    let p = LoraParams {
        w_transposed: transpose_w as u32,
        ..params(lora, 0, n_in, n_out, r)
    };
    let (entry, invocations) = match w.dtype() {
        DType::F16 => (LORA_MERGE_F16, total.div_ceil(2)),
        _ => (LORA_MERGE_F32, total),
    };
    let defines = [("ACTIVATIONS", ACTIVATIONS_WGSL.to_string())];
    let groups = grid_1d(rec.gpu(), invocations.div_ceil(64) as u32);
    rec.dispatch(
        &spec(entry, &defines),
        &p,
        &[w, lora.a, lora.b, &out],
        groups,
    )?;
    Ok(out)
}

/// The same merge on the host, for loaders that fold adapters before upload. `w` is row-major
/// in the layout `transpose_w` names; `a`, `b` in `layout`.
#[allow(clippy::too_many_arguments)]
pub fn merge_lora_host(
    w: &mut [f32],
    a: &[f32],
    b: &[f32],
    n_in: usize,
    n_out: usize,
    r: usize,
    layout: LoraLayout,
    alpha: f32,
    transpose_w: bool,
) {
    assert_eq!(w.len(), n_in * n_out, "merge_lora_host: W size");
    assert_eq!(a.len(), n_in * r, "merge_lora_host: A size");
    assert_eq!(b.len(), r * n_out, "merge_lora_host: B size");
    let scale = alpha as f64 / r as f64;
    for i in 0..n_in {
        for o in 0..n_out {
            let mut s = 0.0f64;
            for t in 0..r {
                let (av, bv) = match layout {
                    LoraLayout::Peft => (a[t * n_in + i], b[o * r + t]),
                    LoraLayout::Plain => (a[i * r + t], b[t * n_out + o]),
                };
                s += av as f64 * bv as f64;
            }
            let e = if transpose_w {
                o * n_in + i
            } else {
                i * n_out + o
            };
            w[e] = (w[e] as f64 + scale * s) as f32;
        }
    }
}
