//! The WGSL that shaders/qmatmul.wgsl is completed with for one pipeline: per-block dot
//! products by dtype, the unrolled rows × columns loop (with subgroup-shared loads where
//! asked), the epilogues (plain, fused RoPE, SwiGLU into texels) and the operand
//! declarations (buffers, textures or texel tensors). The launcher in gpu::kernels::qmatmul
//! fills a [`QmatmulShader`] from its operands and the device's kernel paths.
use super::kv_store::wgsl_cache_writers;
use super::ACTIVATIONS_WGSL;
use crate::gpu::dtype::QUANT_ROW_TILE;
use crate::gpu::texel_tensor::{wgsl_load, wgsl_store};
use crate::gpu::weight_texture::{
    wgsl_buffer_fn, wgsl_buffer_load, wgsl_texture_fn, wgsl_texture_load,
};
use crate::gpu::{Access, DType, Slot};

const ROPE_SOURCE: &str = include_str!("../../../shaders/qmatmul_rope.wgsl");

/// vec4<u32> words of one 32-element block of W.
pub(super) fn block_vec4s(dtype: DType) -> usize {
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
        // The quant plane's row tiles (gpu::dtype::quant_block_slot): an invocation's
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
    /// caches], [y's texels]; each named as the declaration snippet above names it.
    pub(super) fn bindings(&self) -> Vec<Slot> {
        let weight = |texture: bool, name: &'static str, tex_name: &'static str| match texture {
            true => Slot::new(tex_name, Access::TextureU32),
            false => Slot::read(name),
        };
        let mut bindings = vec![
            if self.x_texels {
                Slot::texture("x_texels")
            } else {
                weight(self.x_texture, "x", "x_tex")
            },
            weight(self.w_texture, "w", "w_tex"),
            if self.residual_texels {
                Slot::texture("residual_texels")
            } else {
                Slot::read("residual")
            },
            Slot::read_write("y"),
            weight(self.norm_texture, "norm_w", "norm_w_tex"),
            Slot::read("bias"),
        ];
        if self.rope {
            bindings.extend([Slot::read("rope_seq"), Slot::read("rope_row_seq")]);
            bindings.extend(match self.kv_texels {
                true => [
                    Slot::texture_write("k_cache_tex"),
                    Slot::texture_write("v_cache_tex"),
                ],
                false => [Slot::read_write("k_cache"), Slot::read_write("v_cache")],
            });
        }
        if self.out_texels {
            bindings.push(Slot::texture_write("y_texels"));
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
