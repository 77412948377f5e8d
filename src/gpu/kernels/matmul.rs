//! Launcher for shaders/matmul.wgsl: batched C = act(A·B + bias), B as [k,n] or transposed
//! [n,k], f32 or f16 B. One-row products go to the GEMV launcher.
pub use super::matmul_operands::MatmulOptions;
use super::matmul_operands::{b_defines, check_operands, MatmulParams, ProductShape};
use super::u32_of;
use crate::gpu::error::GpuResult;
use crate::gpu::{
    Binding, DType, Defines, EntryPoint, KernelSpec, Recorder, Slot, Tensor, Variant,
};

const SOURCE: &str = include_str!("../../../shaders/matmul.wgsl");
const KERNEL: &str = "matmul";

const PRODUCT: &[Slot] = &[
    Slot::read("a"),
    Slot::read("b"),
    Slot::read("bias"),
    Slot::read_write("c"),
];
const MATMUL_WORKGROUP: EntryPoint = EntryPoint::new("matmul_workgroup", PRODUCT);
const MATMUL_REGISTER_VEC4_BT: EntryPoint = EntryPoint::new("matmul_register_vec4_bt", PRODUCT);
const MATMUL_REGISTER_VEC4: EntryPoint = EntryPoint::new("matmul_register_vec4", PRODUCT);
const MATMUL_REGISTER: EntryPoint = EntryPoint::new("matmul_register", PRODUCT);
/// A row-major buffer (bound as `a`) into a texture.
const PACK_ROWS_RGBA: EntryPoint = EntryPoint::new(
    "pack_rows_rgba",
    &[Slot::read("a"), Slot::texture_write("packed_out")],
);
const MATMUL_TEXTURE: EntryPoint = EntryPoint::new(
    "matmul_texture",
    &[
        Slot::texture("a_tex"),
        Slot::texture("b_tex"),
        Slot::read("bias"),
        Slot::read_write("c"),
    ],
);
/// Every entry point this launcher dispatches, for the WGSL variants test.
#[cfg(test)]
pub(super) const ENTRY_POINTS: &[EntryPoint] = &[
    MATMUL_WORKGROUP,
    MATMUL_REGISTER_VEC4_BT,
    MATMUL_REGISTER_VEC4,
    MATMUL_REGISTER,
    PACK_ROWS_RGBA,
    MATMUL_TEXTURE,
];

/// C = act(A · B + bias). A f32 [.., m, k]; B f32/f16 [k, n] (or [n, k] with `transpose_b`),
/// optionally batched [batch, .., ..]; bias f32 [n]. Returns f32 [.., m, n].
#[track_caller]
pub fn matmul(
    rec: &mut Recorder,
    a: &Tensor,
    b: &Tensor,
    bias: Option<&Tensor>,
    opts: MatmulOptions,
) -> GpuResult<Tensor> {
    let s = check_operands(KERNEL, a, b, bias, opts.transpose_b)?;
    if s.m == 1 && s.batch == 1 {
        return super::gemv::gemv(rec, a, b, bias, opts);
    }
    let gpu = rec.gpu();
    if opts.transpose_b
        && !s.b_batched
        && s.k.is_multiple_of(32)
        && matches!(b.dtype(), DType::F32 | DType::F16)
        && gpu.registry.variant(KERNEL) == Variant::Register
        && (gpu.registry.subgroup_loads() || b.weight_texture().is_some())
    {
        // A Linear layer (one B [n, k] for every row): the quantized-matmul kernel, whose
        // lanes share each row's loads and which reads B's texture copy where it has one,
        // runs it 2-3x faster on lavapipe (BENCHMARKS.md).
        let qopts = super::qmatmul::QMatmulOptions {
            bias,
            activation: opts.activation,
            ..Default::default()
        };
        return super::qmatmul::qmatmul(rec, a, b, qopts);
    }
    let out = Tensor::empty(gpu, &s.out_shape, DType::F32)?;
    let (b_stride_k, b_stride_n) = if opts.transpose_b { (1, s.k) } else { (s.n, 1) };
    let params = MatmulParams {
        m: u32_of(s.m, KERNEL, "m")?,
        n: u32_of(s.n, KERNEL, "n")?,
        k: u32_of(s.k, KERNEL, "k")?,
        batch: u32_of(s.batch, KERNEL, "batch")?,
        a_batch: u32_of(s.m * s.k, KERNEL, "m*k")?,
        b_batch: if s.b_batched {
            u32_of(s.k * s.n, KERNEL, "k*n")?
        } else {
            0
        },
        b_stride_k: b_stride_k as u32,
        b_stride_n: b_stride_n as u32,
        has_bias: bias.is_some() as u32,
        act: opts.activation.code(),
        _pad: [0; 2],
    };
    let texture_ok = b.dtype() == DType::F32
        && !opts.transpose_b
        && s.batch == 1
        && s.k.div_ceil(4).max(s.n.div_ceil(4)).max(s.m).max(s.k)
            <= gpu.limits.max_texture_dimension_2d as usize;
    if texture_ok && gpu.registry.variant(KERNEL) == Variant::Register {
        // Texel fetches cost lavapipe fewer instructions than storage loads (BENCHMARKS.md).
        return matmul_texture(rec, a, b, bias, &s, params, out);
    }
    let vec4_ok = b.dtype() == DType::F32 && s.k % 4 == 0 && (opts.transpose_b || s.n % 4 == 0);
    let (entry, cols_per_group, rows_per_group) = match gpu.registry.variant(KERNEL) {
        Variant::Workgroup => (MATMUL_WORKGROUP, 64, 64),
        Variant::Register if vec4_ok && opts.transpose_b => (MATMUL_REGISTER_VEC4_BT, 32, 32),
        Variant::Register if vec4_ok => (MATMUL_REGISTER_VEC4, 64, 32),
        Variant::Register => (MATMUL_REGISTER, 32, 32),
    };
    let defines = b_defines(b.dtype());
    let spec = KernelSpec {
        family: KERNEL,
        source: SOURCE,
        entry: entry.name,
        defines: Defines::Given(&defines),
        bindings: entry.bindings,
    };
    // Without a bias, A stands in for the unused binding (both are read-only).
    let bias = bias.unwrap_or(a);
    let groups = [
        s.n.div_ceil(cols_per_group) as u32,
        s.m.div_ceil(rows_per_group) as u32,
        s.batch as u32,
    ];
    rec.dispatch(&spec, &params, &[a, b, bias, &out], groups)?;
    Ok(out)
}

/// A row-major f32 matrix packed into an rgba32float texture, four columns per texel.
fn pack_texture(
    rec: &mut Recorder,
    src: &Tensor,
    rows: usize,
    cols: usize,
) -> GpuResult<wgpu::TextureView> {
    let gpu = rec.gpu();
    let width = cols.div_ceil(4) as u32;
    let texture = crate::gpu::weight_texture::texture_2d(
        gpu,
        "matmul operand",
        [width, rows as u32],
        wgpu::TextureFormat::Rgba32Float,
        wgpu::TextureUsages::STORAGE_BINDING,
    )?;
    let view = texture.create_view(&Default::default());
    let params = MatmulParams {
        m: rows as u32,
        k: cols as u32,
        ..bytemuck::Zeroable::zeroed()
    };
    let defines = b_defines(DType::F32);
    let spec = KernelSpec {
        family: KERNEL,
        source: SOURCE,
        entry: PACK_ROWS_RGBA.name,
        defines: Defines::Given(&defines),
        bindings: PACK_ROWS_RGBA.bindings,
    };
    let groups = [width.div_ceil(8), (rows as u32).div_ceil(8), 1];
    rec.dispatch_bindings(
        &spec,
        &params,
        &[Binding::Tensor(src), Binding::Texture(&view)],
        groups,
    )?;
    Ok(view)
}

fn matmul_texture(
    rec: &mut Recorder,
    a: &Tensor,
    b: &Tensor,
    bias: Option<&Tensor>,
    s: &ProductShape,
    params: MatmulParams,
    out: Tensor,
) -> GpuResult<Tensor> {
    let a_view = pack_texture(rec, a, s.m, s.k)?;
    let b_view = pack_texture(rec, b, s.k, s.n)?;
    let defines = b_defines(DType::F32);
    let spec = KernelSpec {
        family: KERNEL,
        source: SOURCE,
        entry: MATMUL_TEXTURE.name,
        defines: Defines::Given(&defines),
        bindings: MATMUL_TEXTURE.bindings,
    };
    let bias = bias.unwrap_or(a);
    let groups = [s.n.div_ceil(64) as u32, s.m.div_ceil(64) as u32, 1];
    rec.dispatch_bindings(
        &spec,
        &params,
        &[
            Binding::Texture(&a_view),
            Binding::Texture(&b_view),
            Binding::Tensor(bias),
            Binding::Tensor(&out),
        ],
        groups,
    )?;
    Ok(out)
}
