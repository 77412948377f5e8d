//! Launcher for shaders/columns.wgsl: strided column views of a row-major f32 matrix. A fused
//! projection's output splits into its parts (q | k | v side by side, gate/up interleaved)
//! with `gather_columns`, and the parts' gradients are put back with `scatter_columns`, the
//! gather's adjoint.
use super::u32_of;
use crate::gpu::error::{guard, GpuResult};
use crate::gpu::{grid_1d, DType, Defines, EntryPoint, KernelSpec, Recorder, Slot, Tensor};

const SOURCE: &str = include_str!("../../../shaders/columns.wgsl");
const KERNEL: &str = "columns";

const COPY: &[Slot] = &[Slot::read("src"), Slot::read_write("dst")];
const GATHER_COLUMNS: EntryPoint = EntryPoint::new("gather_columns", COPY);
const SCATTER_COLUMNS: EntryPoint = EntryPoint::new("scatter_columns", COPY);
/// Every entry point this launcher dispatches, for the WGSL variants test.
#[cfg(test)]
pub(super) const ENTRY_POINTS: &[EntryPoint] = &[GATHER_COLUMNS, SCATTER_COLUMNS];

/// Columns `first, first + step, …` (`width` of them) of a `[rows, cols]` matrix.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ColumnView {
    pub first: usize,
    pub step: usize,
    pub width: usize,
}

impl ColumnView {
    /// `width` adjacent columns from `first`.
    pub fn range(first: usize, width: usize) -> Self {
        Self {
            first,
            step: 1,
            width,
        }
    }
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct ColumnsParams {
    rows: u32,
    cols: u32,
    width: u32,
    first: u32,
    step: u32,
    _pad: [u32; 3],
}

#[track_caller]
fn check(matrix: &Tensor, view: ColumnView) -> GpuResult<(usize, usize)> {
    guard(
        matrix.dtype() == DType::F32 && matrix.rank() == 2,
        KERNEL,
        || format!("the matrix must be f32 [rows, cols], got {matrix:?}"),
    )?;
    let cols = matrix.dim(1);
    let last = view.first + view.step * view.width.saturating_sub(1);
    guard(
        view.width > 0 && view.step > 0 && last < cols,
        KERNEL,
        || format!("column view {view:?} does not lie inside the {cols} columns of {matrix:?}"),
    )?;
    Ok((matrix.dim(0), cols))
}

fn record(
    rec: &mut Recorder,
    entry: EntryPoint,
    rows: usize,
    cols: usize,
    view: ColumnView,
    src: &Tensor,
    dst: &Tensor,
) -> GpuResult<()> {
    let params = ColumnsParams {
        rows: u32_of(rows, KERNEL, "rows")?,
        cols: u32_of(cols, KERNEL, "cols")?,
        width: u32_of(view.width, KERNEL, "width")?,
        first: view.first as u32,
        step: view.step as u32,
        _pad: [0; 3],
    };
    let total = u32_of(rows * view.width, KERNEL, "rows * width")?;
    let spec = KernelSpec {
        family: KERNEL,
        source: SOURCE,
        entry: entry.name,
        defines: Defines::Given(&[]),
        bindings: entry.bindings,
    };
    let groups = grid_1d(rec.gpu(), total.div_ceil(64));
    rec.dispatch(&spec, &params, &[src, dst], groups)
}

/// out[r, j] = matrix[r, first + j·step]; returns f32 [rows, width].
#[track_caller]
pub fn gather_columns(rec: &mut Recorder, matrix: &Tensor, view: ColumnView) -> GpuResult<Tensor> {
    let (rows, cols) = check(matrix, view)?;
    let out = Tensor::empty(rec.gpu(), &[rows, view.width], DType::F32)?;
    record(rec, GATHER_COLUMNS, rows, cols, view, matrix, &out)?;
    Ok(out)
}

/// matrix[r, first + j·step] = part[r, j] in place (the other columns are left as they are).
#[track_caller]
pub fn scatter_columns(
    rec: &mut Recorder,
    part: &Tensor,
    matrix: &Tensor,
    view: ColumnView,
) -> GpuResult<()> {
    let (rows, cols) = check(matrix, view)?;
    guard(
        part.dtype() == DType::F32 && part.shape() == [rows, view.width],
        KERNEL,
        || format!("part must be f32 [{rows}, {}], got {part:?}", view.width),
    )?;
    record(rec, SCATTER_COLUMNS, rows, cols, view, part, matrix)
}
