//! linear_input_grad, dX = dY·W through a frozen Linear weight, the generated kernel of
//! shaders/matmul_backward.wgsl (launched through gpu::kernels::matmul_backward, which
//! re-exports it and shares its split reduction).
//!
//! On CPU adapters it reads W's texture copy and a texture copy of dY: lavapipe turns each
//! storage-buffer load into a loop over the lanes but fetches a texel with one vector gather,
//! which (with fewer split ranges on the register variant) made the SmolLM2 training shapes
//! 3-5.5x (Q4_1, Q4_0, Q8_0) and 9-17x (f16, f32) faster: 0.75-1.7x qmatmul's time on the
//! same weights (2026-12-17, `NAVAGENT_BENCH_PAIRS_ONLY=linear_input_grad navagent-gpu
//! bench train`, alternating with the previous build).
use super::matmul_backward_split::{
    check_accumulate, defines, run_split, split_reduction, ProductParams, KERNEL, SOURCE,
    TARGET_WORKGROUPS, VARIANT_FAMILY,
};
use super::u32_of;
use crate::gpu::dtype::QUANT_BLOCK;
use crate::gpu::error::{guard, GpuResult};
use crate::gpu::weight_texture::wgsl_texture_fn;
use crate::gpu::{
    Access, Binding, Bindings, DType, Defines, KernelSpec, Recorder, Slot, Tensor, Variant,
};

/// Most rows of dY one linear_input_grad invocation owns (8 vec4 accumulators per row for a
/// quantized W: 4 rows are what a GPU's registers hold; lavapipe spills them but still
/// beats fewer rows, which reload W).
const MAX_LINEAR_ROWS: usize = 4;
/// linear_input_grad's invocations to aim for before splitting `out` (its workgroups hold 64).
const TARGET_INVOCATIONS: usize = TARGET_WORKGROUPS * 64;
/// The same for the register variant (CPU adapters): 32 workgroups keep 2-16 cores busy, and
/// fewer split ranges write and re-read less partial sum. 2048 against 8192 on lavapipe, two
/// alternating rounds: down 384x1536->576 Q4_1 62 vs 124-139 ms, LM head 32x576->49152 Q8_0
/// 177-182 vs 290-339 ms, the other shapes within the noise.
const TARGET_INVOCATIONS_REGISTER: usize = 2048;

/// linear_input_grad's scalar reads of a dense W (W_DENSE: 0 f32, 1 f16), through the
/// generated `wword(e)`: word e of W, from its buffer or its texture copy.
const DENSE_SCALAR_WGSL: &str = "
fn dense_at(e: u32) -> f32 {
    if (W_DENSE == 1u) {
        return unpack2x16float(wword(e >> 1u))[e & 1u];
    }
    return bitcast<f32>(wword(e));
}

// Columns c0..c0+3 of row o of a dense W, read one element at a time (any `in`); past the
// last column the last column's value, whose products the store drops.
fn dense4(o: u32, c0: u32) -> vec4<f32> {
    let base = o * p.n;
    let last = p.n - 1u;
    return vec4<f32>(dense_at(base + min(c0, last)), dense_at(base + min(c0 + 1u, last)),
                     dense_at(base + min(c0 + 2u, last)), dense_at(base + min(c0 + 3u, last)));
}
";

/// How linear_input_grad reads W and dY: one specialisation of the generated kernel.
#[derive(Clone, Copy, Debug)]
pub(super) struct LinearKernel {
    pub dtype: DType,
    /// Rows of dY per invocation.
    pub rows: usize,
    /// out % 4 == 0: four values of o per loop step, their scales and dY one vec4 load each.
    pub o4: bool,
    /// A dense W read 16 bytes at a time (f32: in % 4 == 0, f16: in % 8 == 0).
    pub dense_vec4: bool,
    /// W read through its texture copy (`into_weight`), which lavapipe fetches with one
    /// vector gather per load instead of a loop over the lanes.
    pub w_texture: bool,
    /// dY read through a texture copy made before the dispatch, for the same reason.
    pub dy_texture: bool,
}

impl LinearKernel {
    /// Bindings 1..: dY (the buffer `a`), W (texture copies or buffers), dX (`c`).
    pub(super) fn bindings(self) -> [Slot; 3] {
        [
            texture_or_read(self.dy_texture, "a", "dy_tex"),
            texture_or_read(self.w_texture, "w", "w_tex"),
            Slot::read_write("c"),
        ]
    }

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
                    .map(|v| format!("let q{u}_{v} = wl((slot + {u}u) * {qv}u + {v}u);\n"))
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
                format!("let h{u} = wl((({ou}) * p.n + c0) >> 3u);\n"),
                vec![
                    format!("vec4<f32>(unpack2x16float(h{u}.x), unpack2x16float(h{u}.y))"),
                    format!("vec4<f32>(unpack2x16float(h{u}.z), unpack2x16float(h{u}.w))"),
                ],
            ),
            // The high half clamps to the row's last vec4 (its products are dropped).
            _ if self.dense_vec4 => (
                format!("let f{u} = ({ou}) * p.n;\n"),
                vec![
                    format!("bitcast<vec4<f32>>(wl((f{u} + c0) >> 2u))"),
                    format!("bitcast<vec4<f32>>(wl((f{u} + min(c0 + 4u, p.n - 4u)) >> 2u))"),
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
    pub(super) fn source(self) -> String {
        const C: [&str; 4] = ["x", "y", "z", "w"];
        let (rows, groups) = (self.rows, self.columns() / 4);
        let step = if self.o4 { 4 } else { 1 };
        let quantized = self.dtype.is_quantized();
        // wl(i): vec4 i of W's words; wword(e): word e; dyl(i): vec4 i of dY; dya(i): element i
        // (from the buffer by element: its last vec4 may be partial).
        let mut s = match self.w_texture {
            true => {
                wgsl_texture_fn(2, "w", "wl")
                    + "\nfn wword(e: u32) -> u32 {\nreturn wl(e >> 2u)[e & 3u];\n}\n"
            }
            false => "fn wl(i: u32) -> vec4<u32> {\nreturn w4[i];\n}\n\
                      fn wword(e: u32) -> u32 {\nreturn w[e];\n}\n"
                .to_string(),
        };
        s += &match self.dy_texture {
            true => wgsl_texture_fn(1, "dy", "dy_words")
                + "\nfn dyl(i: u32) -> vec4<f32> {\nreturn bitcast<vec4<f32>>(dy_words(i));\n}\n\
                   fn dya(i: u32) -> f32 {\nreturn dyl(i >> 2u)[i & 3u];\n}\n",
            false => "fn dyl(i: u32) -> vec4<f32> {\nreturn a4[i];\n}\n\
                      fn dya(i: u32) -> f32 {\nreturn a[i];\n}\n"
                .to_string(),
        };
        s += DENSE_SCALAR_WGSL;
        s += &format!(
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
                true => format!("let y{r} = dyl((d{r} + o) >> 2u);\n"),
                false => format!("let y{r} = dya(d{r} + o);\n"),
            };
        }
        if quantized {
            // Rows o..o+3 (o a multiple of 4) lie in one 64-row tile: consecutive slots.
            s += "let slot = quant_slot(o, j);\nlet si = p.scale_base + j * p.k + o;\n";
            s += match self.o4 {
                true => "let sv = wl(si >> 2u);\n",
                // Through wl like the quant words: an entry point binds one view of a buffer.
                false => "let sv = wl(si >> 2u)[si & 3u];\n",
            };
        }
        for (u, component) in C.iter().enumerate().take(step) {
            // Component u of a vec4 of four values of o, or the one value.
            let at = |v: String| {
                if self.o4 {
                    format!("{v}.{component}")
                } else {
                    v
                }
            };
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
/// Reads W's texture copy from `into_weight` where it has one (and dY's, made here, where
/// the registry wants texture reads), else the storage buffers.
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
pub(super) fn record_linear(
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
    // Texture reads where the registry wants them (CPU adapters): W's copy from
    // `into_weight`, dY's made here (~30 us on lavapipe; None unless whole texels).
    let w_texture = w.weight_texture();
    let dy_texture = match rec.gpu().registry.texture_weights() {
        true => rec.texture_copy(dy),
        false => None,
    };
    let kernel = LinearKernel {
        dtype,
        w_texture: w_texture.is_some(),
        dy_texture: dy_texture.is_some(),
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
    let target = match rec.gpu().registry.variant(VARIANT_FAMILY) {
        Variant::Register => TARGET_INVOCATIONS_REGISTER,
        Variant::Workgroup => TARGET_INVOCATIONS,
    };
    let (splits, chunk) = split_reduction(rec, n_out, parallel, target, rows * n_in, align);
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
        bindings: Bindings(&kernel.bindings()),
    };
    let dy_binding = dy_texture
        .as_ref()
        .map_or(Binding::Tensor(dy), Binding::Texture);
    let w_binding = w_texture.map_or(Binding::Tensor(w), Binding::Texture);
    run_split(rec, out_shape, accumulate, params, |rec, dst, params| {
        let bindings = [dy_binding, w_binding, Binding::Tensor(dst)];
        rec.dispatch_bindings(&spec, &params, &bindings, groups)
    })
}

/// A read-only operand's slot: a texture copy's words, or its storage buffer.
fn texture_or_read(texture: bool, name: &'static str, tex_name: &'static str) -> Slot {
    match texture {
        true => Slot::new(tex_name, Access::TextureU32),
        false => Slot::read(name),
    }
}
