//! Every WGSL module the launchers can record, expanded exactly as `PipelineCache` does
//! (`KernelSpec::wgsl`) and validated with naga, no adapter needed: a CPU-only CI never
//! compiles the variants only a GPU's registry picks (workgroup tiles, subgroup loads on
//! adapters lavapipe is not, f16 weights on adapters without texture copies, ...), so this is
//! their only guard. Every entry point a launcher can dispatch also has its bindings checked
//! against the launcher's declaration (`KernelSpec::bindings`): the numbers, the kind and
//! read/read_write access, as wgpu will when it builds the pipeline, and the WGSL variable's
//! name, so two swapped tensors of one kind cannot pass either.
//!
//! A unit test inside the crate rather than a tests/ file: it reads the launchers'
//! `pub(super)` shader descriptions (`QmatmulShader`, `AttentionShader`, ...) instead of a
//! public API that only tests would use.
mod check;

use super::attention_backward::{backward_defines, entry_points};
use super::attention_wgsl::{scores_slots, AttentionShader};
use super::linear_input_grad::LinearKernel;
use super::qkv_rope::{scatter_defines, scatter_entry};
use super::qmatmul::QmatmulShader;
use crate::gpu::{DType, EntryPoint};
use check::{iproduct2, iproduct3, iproduct4, spec, Checker};
use std::collections::HashSet;

type DefineList = Vec<(&'static str, String)>;

/// Snippets pasted into other shaders, not families of their own.
const SNIPPETS: &[&str] = &[
    "activation.wgsl",
    "rope_angle.wgsl",
    "attention_scores.wgsl",
    "attention_subgroup.wgsl",
    "qmatmul_rope.wgsl",
];

/// Expands and validates modules, once per distinct text (options that do not change the text
/// cost nothing twice).
const DTYPES: [DType; 5] = [
    DType::F32,
    DType::F16,
    DType::Q8_0,
    DType::Q4_0,
    DType::Q4_1,
];

/// qmatmul's options split into those that change the unrolled body (dtype, rows, columns,
/// subgroup sharing, the fused norm, vec4 scales, which finish function) and the I/O ones,
/// each of which swaps one declaration snippet behind a fixed signature (`xload`, `wload`,
/// `norm_load`, `residual4`, `ystore`, the cache writers). Every body is validated, each with
/// a different I/O completion in turn, and every I/O completion with the bodies of a one-row
/// and an eight-row Q4_1 product: the full product (6432 modules) took 30 s.
#[test]
fn qmatmul_variants_validate() {
    const SOURCE: &str = include_str!("../../../../shaders/qmatmul.wgsl");
    let mut checker = Checker::default();
    let mut check = |shader: QmatmulShader| {
        let (defines, bindings) = (shader.defines(), shader.bindings());
        let spec = spec("qmatmul", SOURCE, "qmatmul", &defines, &bindings);
        checker.check(&spec, &format!("{shader:?}"), shader.subgroup);
    };
    let mut turn = 0;
    for body in qmatmul_bodies() {
        let completions = io_completions(body);
        // A stride prime to the completion counts, so neighbouring bodies differ in all.
        turn += 7;
        check(completions[turn % completions.len()]);
    }
    for body in qmatmul_bodies() {
        let one_or_eight_rows = matches!((body.rows, body.cols), (1, 8) | (8, 4));
        if body.dtype == DType::Q4_1 && body.fuse_norm && body.scales_vec4 && one_or_eight_rows {
            io_completions(body).into_iter().for_each(&mut check);
        }
    }
    checker.report("qmatmul");
}

/// Every combination of the body options the launcher can produce, I/O off.
fn qmatmul_bodies() -> Vec<QmatmulShader> {
    let mut bodies = Vec::new();
    let bools = [false, true];
    // (rows, cols) the launcher picks: 1 row with 8 or (few workgroups) 4 columns, 2-4 rows
    // with 8, 5 rows or more with 4.
    for (rows, cols) in [(1, 8), (1, 4), (4, 8), (8, 4)] {
        for dtype in DTYPES {
            for (subgroup, scales_vec4, fuse_norm) in iproduct3(bools, bools, bools) {
                let body = QmatmulShader {
                    dtype,
                    rows,
                    cols,
                    fuse_norm,
                    scales_vec4,
                    subgroup,
                    rope: false,
                    kv_texels: false,
                    swiglu: false,
                    w_texture: false,
                    norm_texture: false,
                    x_texels: false,
                    x_texture: false,
                    residual_texels: false,
                    out_texels: false,
                };
                // Finish functions: plain (SwiGLU without y texels too), SwiGLU writing y
                // texels (8 columns only), the fused QKV + RoPE epilogue.
                bodies.push(body);
                if cols == 8 {
                    bodies.push(QmatmulShader {
                        swiglu: true,
                        out_texels: true,
                        ..body
                    });
                }
                bodies.push(QmatmulShader { rope: true, ..body });
            }
        }
    }
    bodies
}

/// `body` with every I/O choice the launcher can combine with it: W and the norm weight from
/// buffers or texture copies; x from its buffer, a texture copy (8 rows or more) or a texel
/// tensor; the plain epilogue's residual and y with or without texels; the RoPE epilogue's
/// caches as buffers or texel tensors (y texels with texel caches only).
fn io_completions(body: QmatmulShader) -> Vec<QmatmulShader> {
    let bools = [false, true];
    let epilogues: Vec<(bool, bool, bool)> = match (body.rope, body.swiglu) {
        // (residual_texels, out_texels, kv_texels)
        (true, _) => vec![
            (false, false, false),
            (false, false, true),
            (false, true, true),
        ],
        (false, true) => vec![(false, true, false)],
        (false, false) => iproduct2(bools, bools)
            .into_iter()
            .map(|(r, o)| (r, o, false))
            .collect(),
    };
    let norm_textures: &[bool] = if body.fuse_norm { &bools } else { &[false] };
    let mut out = Vec::new();
    for w_texture in bools {
        for &norm_texture in norm_textures {
            for (x_texture, x_texels) in [(false, false), (true, false), (false, true)] {
                if x_texture && body.rows < 8 {
                    continue;
                }
                for &(residual_texels, out_texels, kv_texels) in &epilogues {
                    out.push(QmatmulShader {
                        w_texture,
                        norm_texture,
                        x_texture,
                        x_texels,
                        residual_texels,
                        out_texels,
                        kv_texels,
                        ..body
                    });
                }
            }
        }
    }
    out
}

#[test]
fn attention_variants_validate() {
    const SOURCE: &str = include_str!("../../../../shaders/attention.wgsl");
    let mut checker = Checker::default();
    let bools = [false, true];
    // Head sizes covering every code path: not a multiple of 4 (scalar loads), of 4 but not
    // 32 (no subgroup sharing), 32 (one vec4 per lane), 64 (SmolLM2), 96 (3 per lane).
    for head_dim in [6, 16, 32, 64, 96] {
        let vec4 = head_dim % 4 == 0;
        for group in [1, 3] {
            // (subgroup, few_rows): the register loop (and the workgroup variant), the
            // subgroup loop (head_dim a multiple of 32), the two few-rows passes.
            for (subgroup, few_rows) in [(false, false), (true, false), (false, true)] {
                if subgroup && head_dim % 32 != 0 {
                    continue;
                }
                for (kv_textures, q_texels, out_texels, score_texels) in
                    iproduct4(bools, bools, bools, bools)
                {
                    let texel_copies = q_texels || out_texels;
                    if (kv_textures || texel_copies) && !vec4
                        || (texel_copies || score_texels) && !few_rows
                    {
                        continue;
                    }
                    let shader = AttentionShader {
                        head_dim,
                        group,
                        subgroup,
                        few_rows,
                        kv_textures,
                        q_texels,
                        out_texels,
                        score_texels,
                    };
                    let defines = shader.defines();
                    let (write, read) = scores_slots(score_texels);
                    // The launcher's passes for this shader (attention.rs, `passes`).
                    let passes = match (subgroup, few_rows) {
                        (_, true) => vec![
                            ("attention_scores", shader.bindings(Some(write))),
                            ("attention_weigh", shader.bindings(Some(read))),
                        ],
                        (true, false) => vec![("attention_subgroup", shader.bindings(None))],
                        (false, false) => vec![
                            ("attention_register", shader.bindings(None)),
                            ("attention_workgroup", shader.bindings(None)),
                        ],
                    };
                    for (entry, bindings) in &passes {
                        let spec = spec("attention", SOURCE, entry, &defines, bindings);
                        checker.check(&spec, &format!("{shader:?}"), subgroup);
                    }
                }
            }
        }
    }
    checker.report("attention");
}

#[test]
fn attention_backward_and_scatter_variants_validate() {
    const BACKWARD: &str = include_str!("../../../../shaders/attention_backward.wgsl");
    const SCATTER: &str = include_str!("../../../../shaders/qkv_rope_scatter.wgsl");
    let mut checker = Checker::default();
    for head_dim in [6, 16, 32, 64, 96] {
        for (share, texels) in [(false, false), (true, false), (false, true), (true, true)] {
            if (share && head_dim % 32 != 0) || (texels && head_dim % 4 != 0) {
                continue;
            }
            let defines = backward_defines(head_dim, share, texels);
            for entry in entry_points(texels) {
                let bindings = entry.bindings.slots();
                let spec = spec(
                    "attention_backward",
                    BACKWARD,
                    entry.name,
                    &defines,
                    bindings,
                );
                let label =
                    format!("attention_backward head_dim {head_dim} share {share} texels {texels}");
                checker.check(&spec, &label, share);
            }
        }
    }
    for texels in [false, true] {
        let (defines, entry) = (scatter_defines(texels), scatter_entry(texels));
        let bindings = entry.bindings.slots();
        let spec = spec("qkv_rope_scatter", SCATTER, entry.name, &defines, bindings);
        checker.check(&spec, &format!("qkv_rope_scatter texels {texels}"), false);
    }
    checker.report("attention_backward, qkv_rope_scatter");
}

#[test]
fn linear_input_grad_variants_validate() {
    const SOURCE: &str = include_str!("../../../../shaders/matmul_backward.wgsl");
    let mut checker = Checker::default();
    let bools = [false, true];
    for dtype in DTYPES {
        for rows in 1..=4 {
            for (o4, dense_vec4, w_texture, dy_texture) in iproduct4(bools, bools, bools, bools) {
                if dense_vec4 && dtype.is_quantized() {
                    continue;
                }
                let kernel = LinearKernel {
                    dtype,
                    rows,
                    o4,
                    dense_vec4,
                    w_texture,
                    dy_texture,
                };
                let defines = super::matmul_backward_split::defines(dtype, kernel.source());
                let bindings = kernel.bindings();
                let spec = spec(
                    "matmul_backward",
                    SOURCE,
                    "linear_input_grad",
                    &defines,
                    &bindings,
                );
                checker.check(&spec, &format!("{kernel:?}"), false);
            }
        }
    }
    checker.report("linear_input_grad");
}

/// One shader file with given defines: its name, its text, each define set its launchers can
/// pass, and the entry points they dispatch with their bindings.
struct GivenFamily {
    file: &'static str,
    source: &'static str,
    define_sets: Vec<DefineList>,
    entry_points: Vec<EntryPoint>,
}

macro_rules! family {
    ($file:literal, $define_sets:expr, $($entry_points:expr),+) => {
        GivenFamily {
            file: $file,
            source: include_str!(concat!("../../../../shaders/", $file)),
            define_sets: $define_sets,
            entry_points: [$($entry_points),+].concat(),
        }
    };
}

/// Entry points of given-define files that a generated launcher dispatches and a test above
/// checks with its generated defines.
const GENERATED_ENTRIES: &[(&str, &str)] = &[("matmul_backward.wgsl", "linear_input_grad")];

/// The families whose launchers substitute short `Given` defines, with the `ENTRY_POINTS`
/// tables of their launchers.
fn given_families() -> Vec<GivenFamily> {
    use super::*;
    let activations = || vec![("ACTIVATIONS", ACTIVATIONS_WGSL.to_string())];
    let by_dtype = |f: fn(DType) -> DefineList| vec![f(DType::F32), f(DType::F16)];
    let mut conv_defines = Vec::new();
    // K and STRIDE specialise depthwise_tile4 (EfficientNet's 3x3 and 5x5, stride 1 or 2);
    // every other entry gets (1, 1).
    for (k, stride) in [(1, 1), (3, 1), (3, 2), (5, 1), (5, 2)] {
        let mut d = activations();
        d.extend([("K", k.to_string()), ("STRIDE", stride.to_string())]);
        conv_defines.push(d);
    }
    let backward = |dtype| matmul_backward_split::defines(dtype, String::new());
    vec![
        family!(
            "matmul.wgsl",
            by_dtype(matmul_operands::b_defines),
            matmul::ENTRY_POINTS
        ),
        family!(
            "gemv.wgsl",
            by_dtype(matmul_operands::b_defines),
            gemv::ENTRY_POINTS
        ),
        family!(
            "matmul_backward.wgsl",
            vec![backward(DType::F32), backward(DType::F16)],
            matmul_backward::ENTRY_POINTS
        ),
        family!(
            "embedding.wgsl",
            by_dtype(embedding::table_defines),
            embedding::ENTRY_POINTS
        ),
        family!("conv.wgsl", conv_defines, conv::ENTRY_POINTS),
        family!(
            "elementwise.wgsl",
            vec![activations()],
            elementwise::ENTRY_POINTS
        ),
        family!("lora.wgsl", vec![activations()], lora::ENTRY_POINTS),
        family!("gcn.wgsl", vec![activations()], gcn::ENTRY_POINTS),
        family!(
            "rope.wgsl",
            vec![vec![("ROPE_ANGLE", ROPE_ANGLE_WGSL.to_string())]],
            rope::ENTRY_POINTS
        ),
        family!(
            "map_decoder.wgsl",
            vec![vec![("DIM", "1".into())], vec![("DIM", "64".into())]],
            map_decoder::ENTRY_POINTS
        ),
        family!("norm.wgsl", vec![vec![]], norm::ENTRY_POINTS),
        family!("softmax.wgsl", vec![vec![]], softmax::ENTRY_POINTS),
        family!("pool.wgsl", vec![vec![]], pool::ENTRY_POINTS),
        family!("columns.wgsl", vec![vec![]], columns::ENTRY_POINTS),
        family!("panorama.wgsl", vec![vec![]], panorama::ENTRY_POINTS),
        family!("optimizer.wgsl", vec![vec![]], optimizer::ENTRY_POINTS),
        family!(
            "gcn_backward.wgsl",
            vec![vec![]],
            gcn_backward::ENTRY_POINTS
        ),
        family!("dropout.wgsl", vec![vec![]], dropout::ENTRY_POINTS),
    ]
}

/// Each given-define file with each define set: valid WGSL, every entry point it has listed
/// by its launchers (or dispatched by a generated launcher), and each listed entry point's
/// bindings equal to the launcher's declaration.
#[test]
fn given_define_families_validate() {
    let mut checker = Checker::default();
    for family in given_families() {
        let mut listed: HashSet<&str> = family.entry_points.iter().map(|e| e.name).collect();
        listed.extend(
            GENERATED_ENTRIES
                .iter()
                .filter(|(file, _)| *file == family.file)
                .map(|(_, entry)| *entry),
        );
        for defines in &family.define_sets {
            for entry in &family.entry_points {
                let bindings = entry.bindings.slots();
                let spec = spec(family.file, family.source, entry.name, defines, bindings);
                checker.check(&spec, family.file, false);
            }
            for entry in checker.last_entry_points() {
                assert!(
                    listed.contains(entry),
                    "shaders/{}: entry point {entry} is in no launcher's ENTRY_POINTS, so its \
                     bindings are checked by no test",
                    family.file
                );
            }
        }
    }
    checker.report("Given-define families");
}

/// A new shader file must join a test here (or be listed as a snippet) before it can ship.
#[test]
fn every_shader_file_is_covered() {
    let mut covered: HashSet<&str> = given_families().iter().map(|f| f.file).collect();
    covered.extend(SNIPPETS);
    covered.extend([
        "qmatmul.wgsl",
        "attention.wgsl",
        "attention_backward.wgsl",
        "qkv_rope_scatter.wgsl",
    ]);
    let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/shaders");
    for entry in std::fs::read_dir(dir).expect("shaders/") {
        let name = entry.unwrap().file_name().into_string().unwrap();
        assert!(
            !name.ends_with(".wgsl") || covered.contains(name.as_str()),
            "shaders/{name} is validated by no test in gpu::kernels::wgsl_variants"
        );
    }
}
