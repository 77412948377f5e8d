//! Launchers for shaders/matmul_backward.wgsl: the products of a Linear layer's backward pass.
//! For Y = X·Wᵀ: dX = dY·W ([`matmul_product`], or [`linear_input_grad`] for a frozen,
//! possibly quantized W) and dW += dYᵀ·X ([`matmul_product`] with `transpose_a` and
//! `accumulate`). Arithmetic is f32 (weights expanded to f32, f32 accumulation).
//!
//! A product with few output tiles but a long reduction (the LM head's dH = dLogits·E: a few
//! rows, 49,152 terms) splits the reduction into ranges that run side by side and writes
//! partial sums, which a second dispatch adds up (see the shader's header).
use std::sync::Arc;

use super::u32_of;
use crate::gpu::error::{guard, GpuResult};
use crate::gpu::tensor::QUANT_BLOCK;
use crate::gpu::{grid_1d, Access, DType, Defines, KernelSpec, Recorder, Tensor, Variant};

const SOURCE: &str = include_str!("../../../shaders/matmul_backward.wgsl");
const KERNEL: &str = "matmul_backward";
/// The forward's family: its variant (which the registry knows and tests force per device)
/// picks this family's too.
const VARIANT_FAMILY: &str = "matmul";
/// Workgroups a product should spread over before its reduction is split: a few dozen keep
/// a GPU's cores (and a CPU adapter's) busy; the partial sums cost one more small dispatch.
const TARGET_WORKGROUPS: usize = 128;
/// linear_input_grad's invocations to aim for before splitting `out` (its workgroups hold 64).
const TARGET_INVOCATIONS: usize = TARGET_WORKGROUPS * 64;
/// Fewest reduction terms per split range: shorter ranges would spend more on partial sums
/// than they save.
const MIN_CHUNK: usize = 64;
/// Reduction terms per workgroup tile of product_workgroup (the shader's TILE_K).
const TILE_K: usize = 16;
/// Most rows of dY one linear_input_grad invocation owns (8 vec4 accumulators per row for a
/// quantized W: 4 rows are what a GPU's registers hold; lavapipe spills them but still
/// beats fewer rows, which reload W).
const MAX_LINEAR_ROWS: usize = 4;
/// Products with at most this many rows of C are skinny: a 64-row workgroup tile would be
/// mostly idle, so they take register tiles (and the linear kernel, for A·B untransposed).
const SKINNY_ROWS: usize = 16;
/// Most bytes a partial-sum buffer may take (the split count is capped to fit).
const MAX_PARTIAL_BYTES: u64 = 64 << 20;

/// How [`matmul_product`] reads its operands.
#[derive(Clone, Copy, Debug, Default)]
pub struct ProductOptions {
    /// A is stored [k, m] (op(A) = Aᵀ), e.g. dY [rows, out] for dW = dYᵀ·X.
    pub transpose_a: bool,
    /// B is stored [n, k] (op(B) = Bᵀ), e.g. a Linear weight [out, in].
    pub transpose_b: bool,
}

/// The shader's Params; the linear kernel reads m = rows, n = in, k = out.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct ProductParams {
    m: u32,
    n: u32,
    k: u32,
    chunk: u32,
    a_si: u32,
    a_sp: u32,
    b_sk: u32,
    b_sn: u32,
    nb: u32,
    scale_base: u32,
    splits: u32,
    accumulate: u32,
}

/// The shader's `{{..}}` values: how B is read (products), how a dense W is read element by
/// element (0 f32, 1 f16) and the generated linear_input_grad, if any.
fn defines(b_dtype: DType, linear: String) -> Vec<(&'static str, String)> {
    let f16 = b_dtype == DType::F16;
    let (word, load) = match f16 {
        true => ("u32", "return unpack2x16float(b[i >> 1u])[i & 1u];"),
        false => ("f32", "return b[i];"),
    };
    vec![
        ("B_WORD", word.to_string()),
        ("B_LOAD", load.to_string()),
        ("W_DENSE", (f16 as u32).to_string()),
        ("LINEAR", linear),
    ]
}

/// The accumulate target, if any, is f32 `shape` and none of `inputs` (read and written in
/// one dispatch it would race, and wgpu refuses the aliasing anyway).
#[track_caller]
fn check_accumulate(
    accumulate: Option<&Tensor>,
    shape: &[usize],
    inputs: &[(&str, &Tensor)],
) -> GpuResult<()> {
    let Some(c) = accumulate else {
        return Ok(());
    };
    guard(
        c.dtype() == DType::F32 && c.shape() == shape,
        KERNEL,
        || format!("the accumulate target must be f32 {shape:?} (the product's shape), got {c:?}"),
    )?;
    for (name, t) in inputs {
        guard(!Arc::ptr_eq(&c.buffer, &t.buffer), KERNEL, || {
            format!("the accumulate target {c:?} is also {name} {t:?}: accumulate into a separate tensor")
        })?;
    }
    Ok(())
}

/// Ranges to split a `terms`-long reduction into, and terms per range (a multiple of
/// `align`), when the output alone spreads over `parallel` units against a `target`.
fn split_reduction(
    rec: &Recorder,
    terms: usize,
    parallel: usize,
    target: usize,
    out_elems: usize,
    align: usize,
) -> (usize, usize) {
    let max_bytes = MAX_PARTIAL_BYTES.min(rec.gpu().max_binding_bytes());
    let by_memory = (max_bytes / (4 * out_elems.max(1) as u64)).max(1) as usize;
    let by_limit = rec.gpu().limits.max_compute_workgroups_per_dimension as usize;
    let wanted = target.div_ceil(parallel.max(1));
    let splits = wanted
        .min(terms / MIN_CHUNK)
        .min(by_memory)
        .min(by_limit)
        .max(1);
    let chunk = terms.div_ceil(splits).next_multiple_of(align).max(align);
    // Rounding the chunk up may leave the last ranges empty: drop them.
    (terms.div_ceil(chunk).max(1), chunk)
}

/// Dispatch `record` into the output (one range) or a partial buffer that is then summed
/// into it; returns the output (the accumulate target when given).
#[track_caller]
fn run_split(
    rec: &mut Recorder,
    out_shape: &[usize],
    accumulate: Option<&Tensor>,
    mut params: ProductParams,
    record: impl FnOnce(&mut Recorder, &Tensor, ProductParams) -> GpuResult<()>,
) -> GpuResult<Tensor> {
    let gpu = rec.gpu();
    let out = match accumulate {
        Some(c) => c.clone(),
        None => Tensor::empty(gpu, out_shape, DType::F32)?,
    };
    let accumulate = accumulate.is_some() as u32;
    if params.splits == 1 {
        params.accumulate = accumulate;
        record(rec, &out, params)?;
        return Ok(out);
    }
    let elems = params.m as usize * params.n as usize;
    u32_of(elems * params.splits as usize, KERNEL, "splits * m * n")?;
    let partial = Tensor::empty(gpu, &[params.splits as usize, elems], DType::F32)?;
    params.accumulate = 0;
    record(rec, &partial, params)?;
    params.accumulate = accumulate;
    let defs = defines(DType::F32, String::new());
    let spec = KernelSpec {
        family: KERNEL,
        source: SOURCE,
        entry: "reduce_splits",
        defines: Defines::Given(&defs),
        bindings: &[Access::Read, Access::ReadWrite],
    };
    let groups = grid_1d(gpu, u32_of(elems.div_ceil(64), KERNEL, "m * n / 64")?);
    rec.dispatch(&spec, &params, &[&partial, &out], groups)?;
    Ok(out)
}

/// C = op(A)·op(B) for 2-D f32 A and f32-or-f16 B ([m,k]/[k,m] and [k,n]/[n,k]); with `accumulate` = Some(c) the product is added into c (f32 [m,n]) in place and c is returned (a clone of the handle), for gradient accumulation dW += Xᵀ·dY.
#[track_caller]
pub fn matmul_product(
    rec: &mut Recorder,
    a: &Tensor,
    b: &Tensor,
    opts: ProductOptions,
    accumulate: Option<&Tensor>,
) -> GpuResult<Tensor> {
    guard(a.dtype() == DType::F32 && a.rank() == 2, KERNEL, || {
        format!("A must be 2-D f32, got {a:?}")
    })?;
    guard(
        matches!(b.dtype(), DType::F32 | DType::F16) && b.rank() == 2,
        KERNEL,
        || format!("B must be 2-D f32 or f16, got {b:?}"),
    )?;
    let ProductOptions {
        transpose_a: ta,
        transpose_b: tb,
    } = opts;
    let (m, k) = if ta {
        (a.dim(1), a.dim(0))
    } else {
        (a.dim(0), a.dim(1))
    };
    let (bk, n) = if tb {
        (b.dim(1), b.dim(0))
    } else {
        (b.dim(0), b.dim(1))
    };
    guard(bk == k, KERNEL, || {
        format!(
            "inner sizes differ: A {a:?} (transpose_a = {ta}) gives op(A) [{m}, {k}], \
             B {b:?} (transpose_b = {tb}) gives op(B) [{bk}, {n}]"
        )
    })?;
    check_accumulate(accumulate, &[m, n], &[("A", a), ("B", b)])?;
    if !ta && !tb && m <= SKINNY_ROWS {
        // A·B with B [k, n] row-major is dY·W for a weight W [k, n]: the linear kernel reads
        // B sixteen bytes at a time and splits k, which a few rows of a long k need.
        return record_linear(rec, a, b, m, &[m, n], accumulate);
    }
    let (a_si, a_sp) = if ta { (1, m) } else { (k, 1) };
    let (b_sk, b_sn) = if tb { (1, k) } else { (n, 1) };
    u32_of(m * k, KERNEL, "m * k")?;
    u32_of(k * n, KERNEL, "k * n")?;
    u32_of(m * n, KERNEL, "m * n")?;
    let variant = rec.gpu().registry.variant(VARIANT_FAMILY);
    let (entry, tile, align) = match variant {
        Variant::Workgroup if m > SKINNY_ROWS => ("product_workgroup", 64, TILE_K),
        _ => ("product_register", 32, 1),
    };
    let (gx, gy) = (n.div_ceil(tile), m.div_ceil(tile));
    let (splits, chunk) = split_reduction(rec, k, gx * gy, TARGET_WORKGROUPS, m * n, align);
    let params = ProductParams {
        m: u32_of(m, KERNEL, "m")?,
        n: u32_of(n, KERNEL, "n")?,
        k: u32_of(k, KERNEL, "k")?,
        chunk: u32_of(chunk, KERNEL, "chunk")?,
        a_si: a_si as u32,
        a_sp: a_sp as u32,
        b_sk: b_sk as u32,
        b_sn: b_sn as u32,
        splits: splits as u32,
        ..bytemuck::Zeroable::zeroed()
    };
    let defs = defines(b.dtype(), String::new());
    let groups = [
        u32_of(gx, KERNEL, "column tiles")?,
        u32_of(gy, KERNEL, "row tiles")?,
        splits as u32,
    ];
    run_split(rec, &[m, n], accumulate, params, |rec, dst, params| {
        let spec = KernelSpec {
            family: KERNEL,
            source: SOURCE,
            entry,
            defines: Defines::Given(&defs),
            bindings: &[Access::Read, Access::Read, Access::ReadWrite],
        };
        rec.dispatch(&spec, &params, &[a, b, dst], groups)
    })
}

/// How linear_input_grad reads W and dY: one specialisation of the generated kernel.
#[derive(Clone, Copy, Debug)]
struct LinearKernel {
    dtype: DType,
    /// Rows of dY per invocation.
    rows: usize,
    /// out % 4 == 0: four values of o per loop step, their scales and dY one vec4 load each.
    o4: bool,
    /// A dense W read 16 bytes at a time (f32: in % 4 == 0, f16: in % 8 == 0).
    dense_vec4: bool,
}

impl LinearKernel {
    /// Columns of dX per invocation: one quant block, or 8 of a dense W.
    fn columns(self) -> usize {
        if self.dtype.is_quantized() {
            QUANT_BLOCK
        } else {
            8
        }
    }

    /// `e{u}_{g}`: columns c0 + 4g.. of W's row o + u (quantized: the block's words q{u}_*
    /// and scale word `sw`, loaded first).
    fn values(self, u: usize, sw: &str) -> String {
        const C: [&str; 4] = ["x", "y", "z", "w"];
        let ou = format!("o + {u}u");
        let (pre, e): (String, Vec<String>) = match self.dtype {
            _ if self.dtype.is_quantized() => {
                let qv = self.dtype.quant_words() / 4;
                let mut pre: String = (0..qv)
                    .map(|v| format!("let q{u}_{v} = w4[(slot + {u}u) * {qv}u + {v}u];\n"))
                    .collect();
                pre += &match self.dtype {
                    DType::Q4_1 => format!("let dm{u} = unpack2x16float({sw});\n"),
                    _ => format!("let d{u} = bitcast<f32>({sw});\n"),
                };
                // Q4 word t holds columns 4t.. (low nibbles) and 16 + 4t.. (high): group g.
                let e = (0..8)
                    .map(|g| {
                        let half = if g < 4 { "lo" } else { "hi" };
                        match self.dtype {
                            DType::Q8_0 => format!("d{u} * i8x4(q{u}_{}.{})", g / 4, C[g % 4]),
                            DType::Q4_0 => format!("d{u} * (nib_{half}(q{u}_0.{}) - 8.0)", C[g % 4]),
                            _ => format!(
                                "fma(vec4<f32>(dm{u}.x), nib_{half}(q{u}_0.{}), vec4<f32>(dm{u}.y))",
                                C[g % 4]
                            ),
                        }
                    })
                    .collect();
                (pre, e)
            }
            DType::F16 if self.dense_vec4 => (
                format!("let h{u} = w4[(({ou}) * p.n + c0) >> 3u];\n"),
                vec![
                    format!("vec4<f32>(unpack2x16float(h{u}.x), unpack2x16float(h{u}.y))"),
                    format!("vec4<f32>(unpack2x16float(h{u}.z), unpack2x16float(h{u}.w))"),
                ],
            ),
            // The high half clamps to the row's last vec4 (its products are dropped).
            _ if self.dense_vec4 => (
                format!("let f{u} = ({ou}) * p.n;\n"),
                vec![
                    format!("bitcast<vec4<f32>>(w4[(f{u} + c0) >> 2u])"),
                    format!("bitcast<vec4<f32>>(w4[(f{u} + min(c0 + 4u, p.n - 4u)) >> 2u])"),
                ],
            ),
            _ => (
                String::new(),
                vec![
                    format!("dense4({ou}, c0)"),
                    format!("dense4({ou}, c0 + 4u)"),
                ],
            ),
        };
        let mut s = pre;
        for (g, e) in e.iter().enumerate() {
            s += &format!("let e{u}_{g} = {e};\n");
        }
        s
    }

    /// The WGSL of `linear_input_grad`, unrolled (no private arrays, which lavapipe keeps in
    /// memory).
    fn source(self) -> String {
        const C: [&str; 4] = ["x", "y", "z", "w"];
        let (rows, groups) = (self.rows, self.columns() / 4);
        let step = if self.o4 { 4 } else { 1 };
        let quantized = self.dtype.is_quantized();
        let mut s = format!(
            "@compute @workgroup_size(64, 1, 1)\n\
             fn linear_input_grad(@builtin(global_invocation_id) gid: vec3<u32>) {{\n\
             let j = gid.x % p.nb;\nlet split = gid.x / p.nb;\nlet r0 = gid.y * {rows}u;\n\
             if (split >= p.splits || r0 >= p.m) {{\nreturn;\n}}\n\
             let c0 = j * {}u;\nlet o0 = split * p.chunk;\nlet o1 = min(o0 + p.chunk, p.k);\n",
            self.columns()
        );
        for r in 0..rows {
            s += &format!("let d{r} = min(r0 + {r}u, p.m - 1u) * p.k;\n");
            for g in 0..groups {
                s += &format!("var acc{r}_{g} = vec4<f32>(0.0);\n");
            }
        }
        s += &format!("for (var o = o0; o < o1; o = o + {step}u) {{\n");
        for r in 0..rows {
            s += &match self.o4 {
                true => format!("let y{r} = a4[(d{r} + o) >> 2u];\n"),
                false => format!("let y{r} = a[d{r} + o];\n"),
            };
        }
        if quantized {
            // Rows o..o+3 (o a multiple of 4) lie in one 64-row tile: consecutive slots.
            s += "let slot = quant_slot(o, j);\nlet si = p.scale_base + j * p.k + o;\n";
            s += match self.o4 {
                true => "let sv = w4[si >> 2u];\n",
                // Through w4 like the quant words: an entry point binds one view of a buffer.
                false => "let sv = w4[si >> 2u][si & 3u];\n",
            };
        }
        for u in 0..step {
            // Component u of a vec4 of four values of o, or the one value.
            let at = |v: String| if self.o4 { format!("{v}.{}", C[u]) } else { v };
            s += &self.values(u, &at("sv".into()));
            for r in 0..rows {
                let y = at(format!("y{r}"));
                for g in 0..groups {
                    s += &format!("acc{r}_{g} = fma(vec4<f32>({y}), e{u}_{g}, acc{r}_{g});\n");
                }
            }
        }
        s += "}\n";
        for r in 0..rows {
            for g in 0..groups {
                s += &format!("store4(split, r0 + {r}u, c0 + {}u, acc{r}_{g});\n", 4 * g);
            }
        }
        s + "}\n"
    }
}

/// dX = dY·W for a frozen Linear weight W stored [out, in] (what `qmatmul` multiplies as x·Wᵀ) in any dtype qmatmul takes: Q4_1, Q4_0, Q8_0 (dequantized block by block inside the kernel, no dequantized copy), F16, F32. dy f32 [.., out] → f32 [.., in]; optional accumulate as above.
///
/// Reads W's storage buffer (a texture copy from `into_weight` is left to the forward).
#[track_caller]
pub fn linear_input_grad(
    rec: &mut Recorder,
    dy: &Tensor,
    w: &Tensor,
    accumulate: Option<&Tensor>,
) -> GpuResult<Tensor> {
    guard(dy.dtype() == DType::F32 && dy.rank() >= 1, KERNEL, || {
        format!("dY must be f32 [.., out], got {dy:?}")
    })?;
    guard(w.rank() == 2 && w.dtype() != DType::U32, KERNEL, || {
        format!("W must be a 2-D [out, in] weight in f32, f16, q8_0, q4_0 or q4_1, got {w:?}")
    })?;
    let (n_out, n_in) = (w.dim(0), w.dim(1));
    guard(dy.dim(-1) == n_out, KERNEL, || {
        format!(
            "dY {dy:?} has {} columns but W {w:?} (stored [out, in]) has out = {n_out}",
            dy.dim(-1)
        )
    })?;
    guard(
        !w.dtype().is_quantized() || n_in.is_multiple_of(QUANT_BLOCK),
        KERNEL,
        || format!("a quantized W's rows must be a multiple of {QUANT_BLOCK}, got {w:?}"),
    )?;
    let rows: usize = dy.shape()[..dy.rank() - 1].iter().product();
    let mut out_shape = dy.shape()[..dy.rank() - 1].to_vec();
    out_shape.push(n_in);
    check_accumulate(accumulate, &out_shape, &[("dY", dy), ("W", w)])?;
    record_linear(rec, dy, w, rows, &out_shape, accumulate)
}

/// dX = dY·W once the operands are checked (dY `rows` x out, W [out, in]).
#[track_caller]
fn record_linear(
    rec: &mut Recorder,
    dy: &Tensor,
    w: &Tensor,
    rows: usize,
    out_shape: &[usize],
    accumulate: Option<&Tensor>,
) -> GpuResult<Tensor> {
    let (dtype, n_out, n_in) = (w.dtype(), w.dim(0), w.dim(1));
    u32_of(rows * n_out, KERNEL, "rows * out")?;
    u32_of(n_out * n_in, KERNEL, "out * in")?;
    u32_of(rows * n_in, KERNEL, "rows * in")?;
    let kernel = LinearKernel {
        dtype,
        rows: rows.clamp(1, MAX_LINEAR_ROWS),
        o4: n_out.is_multiple_of(4),
        dense_vec4: match dtype {
            DType::F32 => n_in.is_multiple_of(4),
            DType::F16 => n_in.is_multiple_of(8),
            _ => false,
        },
    };
    let col_groups = n_in.div_ceil(kernel.columns());
    let row_groups = rows.div_ceil(kernel.rows);
    let (parallel, align) = (col_groups * row_groups, if kernel.o4 { 4 } else { 1 });
    let (splits, chunk) =
        split_reduction(rec, n_out, parallel, TARGET_INVOCATIONS, rows * n_in, align);
    let quant_words = n_out * n_in / QUANT_BLOCK * dtype.quant_words();
    let params = ProductParams {
        m: u32_of(rows, KERNEL, "rows")?,
        n: u32_of(n_in, KERNEL, "in")?,
        k: u32_of(n_out, KERNEL, "out")?,
        chunk: u32_of(chunk, KERNEL, "chunk")?,
        nb: u32_of(col_groups, KERNEL, "column groups")?,
        scale_base: u32_of(quant_words, KERNEL, "quant words")?,
        splits: splits as u32,
        ..bytemuck::Zeroable::zeroed()
    };
    let x = (col_groups * splits).div_ceil(64);
    let groups = [
        u32_of(x, KERNEL, "column groups * splits")?,
        u32_of(row_groups, KERNEL, "row groups")?,
        1,
    ];
    let build = || defines(dtype, kernel.source());
    let spec = KernelSpec {
        family: KERNEL,
        source: SOURCE,
        entry: "linear_input_grad",
        defines: Defines::Generated {
            key: format!("{kernel:?}"),
            build: &build,
        },
        bindings: &[Access::Read, Access::Read, Access::ReadWrite],
    };
    run_split(rec, out_shape, accumulate, params, |rec, dst, params| {
        rec.dispatch(&spec, &params, &[dy, w, dst], groups)
    })
}
