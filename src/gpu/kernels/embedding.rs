//! Launcher for shaders/embedding.wgsl: gather rows of an f32 or f16 table by token id.
use super::u32_of;
use crate::gpu::error::{guard, GpuResult};
use crate::gpu::{grid_1d, DType, Defines, EntryPoint, KernelSpec, Recorder, Slot, Tensor};

const SOURCE: &str = include_str!("../../../shaders/embedding.wgsl");
const KERNEL: &str = "embedding";

const GATHER_SLOTS: &[Slot] = &[
    Slot::read("ids"),
    Slot::read("table"),
    Slot::read_write("out"),
];
const GATHER: EntryPoint = EntryPoint::new("gather", GATHER_SLOTS);
const GATHER_VEC4: EntryPoint = EntryPoint::new("gather_vec4", GATHER_SLOTS);
/// An f16 table read four halves (one vec2<u32>) at a time.
const GATHER_F16X4: EntryPoint = EntryPoint::new(
    "gather_f16x4",
    &[
        Slot::read("ids"),
        Slot::read("table_h4"),
        Slot::read_write("out"),
    ],
);
/// Every entry point this launcher dispatches, for the WGSL variants test.
#[cfg(test)]
pub(super) const ENTRY_POINTS: &[EntryPoint] = &[GATHER, GATHER_VEC4, GATHER_F16X4];

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct EmbeddingParams {
    total: u32,
    d: u32,
    _pad: [u32; 2],
}

pub(super) fn table_defines(dtype: DType) -> Vec<(&'static str, String)> {
    let (word, load) = match dtype {
        DType::F16 => ("u32", "return unpack2x16float(table[i >> 1u])[i & 1u];"),
        _ => ("f32", "return table[i];"),
    };
    vec![
        ("TABLE_WORD", word.to_string()),
        ("TABLE_LOAD", load.to_string()),
    ]
}

/// out[r] = table[ids[r]] for a table f32 or f16 [vocab, d]; returns f32 [ids.len(), d].
/// Every id is checked against vocab on the host before anything is uploaded or recorded.
#[track_caller]
pub fn embedding(rec: &mut Recorder, table: &Tensor, ids: &[u32]) -> GpuResult<Tensor> {
    guard(
        matches!(table.dtype(), DType::F32 | DType::F16) && table.rank() == 2,
        KERNEL,
        || format!("table must be f32 or f16 [vocab, d], got {table:?}"),
    )?;
    let (vocab, d) = (table.dim(0), table.dim(1));
    if let Some((pos, &id)) = ids.iter().enumerate().find(|(_, &id)| id as usize >= vocab) {
        guard(false, KERNEL, || {
            format!(
                "token id {id} (at position {pos} of {} ids) is out of range for vocab size \
                 {vocab} (table {table:?}); check the tokenizer matches the weights",
                ids.len()
            )
        })?;
    }
    let gpu = rec.gpu();
    let n = ids.len();
    let out = Tensor::empty(gpu, &[n, d], DType::F32)?;
    let total = n * d;
    let (entry, width) = match table.dtype() {
        DType::F32 if d % 4 == 0 => (GATHER_VEC4, 4),
        DType::F16 if d % 4 == 0 => (GATHER_F16X4, 4),
        _ => (GATHER, 1),
    };
    let params = EmbeddingParams {
        total: u32_of(total / width, KERNEL, "ids*d")?,
        d: u32_of((d / width).max(1), KERNEL, "d")?,
        _pad: [0; 2],
    };
    if total == 0 {
        return Ok(out);
    }
    let ids_t = Tensor::from_u32(gpu, &[n], ids)?;
    let defines = table_defines(table.dtype());
    let spec = KernelSpec {
        family: KERNEL,
        source: SOURCE,
        entry: entry.name,
        defines: Defines::Given(&defines),
        bindings: entry.bindings,
    };
    let groups = grid_1d(gpu, params.total.div_ceil(64));
    rec.dispatch(&spec, &params, &[&ids_t, table, &out], groups)?;
    Ok(out)
}
