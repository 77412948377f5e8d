//! Launcher for shaders/gemv.wgsl: y = act(x · B + bias) for a single row x (decode steps).
use super::matmul_operands::{b_defines, check_operands, MatmulOptions, MatmulParams};
use super::u32_of;
use crate::gpu::error::{guard, GpuResult};
use crate::gpu::{
    grid_1d, DType, Defines, EntryPoint, KernelSpec, Recorder, Slot, Tensor, Variant,
};

const SOURCE: &str = include_str!("../../../shaders/gemv.wgsl");
const KERNEL: &str = "gemv";

const GEMV: &[Slot] = &[
    Slot::read("x"),
    Slot::read("b"),
    Slot::read("bias"),
    Slot::read_write("y"),
];
const GEMV_ROWS_WORKGROUP: EntryPoint = EntryPoint::new("gemv_rows_workgroup", GEMV);
const GEMV_ROWS_VEC4: EntryPoint = EntryPoint::new("gemv_rows_vec4", GEMV);
const GEMV_ROWS: EntryPoint = EntryPoint::new("gemv_rows", GEMV);
const GEMV_COLS: EntryPoint = EntryPoint::new("gemv_cols", GEMV);
/// Every entry point this launcher dispatches, for the WGSL variants test.
#[cfg(test)]
pub(super) const ENTRY_POINTS: &[EntryPoint] =
    &[GEMV_ROWS_WORKGROUP, GEMV_ROWS_VEC4, GEMV_ROWS, GEMV_COLS];

/// x f32 [.., 1, k] (or [k]); B f32/f16 [k, n] or [n, k] with `transpose_b`; bias f32 [n].
#[track_caller]
pub fn gemv(
    rec: &mut Recorder,
    x: &Tensor,
    b: &Tensor,
    bias: Option<&Tensor>,
    opts: MatmulOptions,
) -> GpuResult<Tensor> {
    let x2 = if x.rank() == 1 {
        x.reshape(&[1, x.numel()])?
    } else {
        x.clone()
    };
    let s = check_operands(KERNEL, &x2, b, bias, opts.transpose_b)?;
    guard(s.m == 1 && s.batch == 1 && !s.b_batched, KERNEL, || {
        format!("gemv takes one row and one B; got x {x:?}, B {b:?} (use matmul)")
    })?;
    let gpu = rec.gpu();
    let out_shape = if x.rank() == 1 {
        vec![s.n]
    } else {
        s.out_shape.clone()
    };
    let out = Tensor::empty(gpu, &out_shape, DType::F32)?;
    let params = MatmulParams {
        m: 1,
        n: u32_of(s.n, KERNEL, "n")?,
        k: u32_of(s.k, KERNEL, "k")?,
        batch: 1,
        a_batch: 0,
        b_batch: 0,
        b_stride_k: if opts.transpose_b { 1 } else { s.n as u32 },
        b_stride_n: if opts.transpose_b { s.k as u32 } else { 1 },
        has_bias: bias.is_some() as u32,
        act: opts.activation.code(),
        _pad: [0; 2],
    };
    let (entry, outputs_per_group) = match (opts.transpose_b, gpu.registry.variant(KERNEL)) {
        (true, Variant::Workgroup) => (GEMV_ROWS_WORKGROUP, 1),
        (true, Variant::Register) if b.dtype() == DType::F32 && s.k % 4 == 0 => {
            (GEMV_ROWS_VEC4, 256)
        }
        (true, Variant::Register) => (GEMV_ROWS, 256),
        (false, _) => (GEMV_COLS, 256),
    };
    let defines = b_defines(b.dtype());
    let spec = KernelSpec {
        family: KERNEL,
        source: SOURCE,
        entry: entry.name,
        defines: Defines::Given(&defines),
        bindings: entry.bindings,
    };
    let bias = bias.unwrap_or(x);
    let groups = grid_1d(gpu, s.n.div_ceil(outputs_per_group) as u32);
    rec.dispatch(&spec, &params, &[&x2, b, bias, &out], groups)?;
    Ok(out)
}
