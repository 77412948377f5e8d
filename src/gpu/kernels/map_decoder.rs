//! Launcher for shaders/map_decoder.wgsl: the paper's map loss ‖A_S − A_C‖² made trainable.
//! NavAgent (../shared/NAVAGENT.md) compares the adjacency of the map the model builds, A_S,
//! with the ground truth A_C but does not say how A_S depends on the encoder; we read it off
//! the node embeddings with an inner-product decoder (as graph auto-encoders do),
//! A_S = sigmoid(Z Zᵀ/√d), and take A_C as the full street graph's links among the map's
//! nodes. Each map's term is its mean over ordered node pairs i ≠ j, so small and large maps
//! weigh alike; the loss and dL/dZ come from one dispatch, like the cross-entropy's.
use super::u32_of;
use crate::gpu::error::{guard, GpuResult};
use crate::gpu::{grid_1d, DType, Defines, EntryPoint, KernelSpec, Recorder, Slot, Tensor};

const SOURCE: &str = include_str!("../../../shaders/map_decoder.wgsl");
const KERNEL: &str = "map_decoder";

const ADJACENCY_LOSS: EntryPoint = EntryPoint::new(
    "adjacency_loss",
    &[
        Slot::read("z"),
        Slot::read("map_of"),
        Slot::read("offsets"),
        Slot::read("row_ptr"),
        Slot::read("col"),
        Slot::read_write("row_loss"),
        Slot::read_write("d_z"),
    ],
);
/// Every entry point this launcher dispatches, for the WGSL variants test.
#[cfg(test)]
pub(super) const ENTRY_POINTS: &[EntryPoint] = &[ADJACENCY_LOSS];
/// The gradient row is kept in registers: wider embeddings than this are refused.
pub const MAX_DIM: usize = 256;

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct DecoderParams {
    nodes: u32,
    d: u32,
    scale: f32,
    weight: f32,
}

/// Which rows of Z belong to which map, and each node's target neighbours (global row
/// indices, symmetric, no self loops).
pub struct MapBlocks<'a> {
    /// u32 [nodes]: the map of each row.
    pub map_of: &'a Tensor,
    /// u32 [maps + 1]: map b owns rows offsets[b]..offsets[b+1].
    pub offsets: &'a Tensor,
    /// u32 [nodes + 1] and u32 [max(nnz, 1)]: A_C as CSR over the stacked rows.
    pub row_ptr: &'a Tensor,
    pub col: &'a Tensor,
}

/// Returns (row_loss f32 [nodes], d_z f32 [nodes, d]) for z f32 [nodes, d]; the loss is
/// Σ row_loss = Σ_b weight/(n_b(n_b−1)) Σ_{i≠j∈b} (sigmoid(z_i·z_j/√d) − c_ij)² (a map of one
/// node adds nothing). The caller sums row_loss (in a fixed order: deterministic).
#[track_caller]
pub fn adjacency_loss(
    rec: &mut Recorder,
    z: &Tensor,
    blocks: &MapBlocks,
    weight: f32,
) -> GpuResult<(Tensor, Tensor)> {
    guard(z.dtype() == DType::F32 && z.rank() == 2, KERNEL, || {
        format!("z must be f32 [nodes, d], got {z:?}")
    })?;
    let (nodes, d) = (z.dim(0), z.dim(1));
    guard((1..=MAX_DIM).contains(&d), KERNEL, || {
        format!("embedding width {d} must be in 1..={MAX_DIM}")
    })?;
    let u32_vec = |t: &Tensor, len: Option<usize>| {
        t.dtype() == DType::U32 && t.rank() == 1 && len.is_none_or(|l| t.numel() == l)
    };
    guard(u32_vec(blocks.map_of, Some(nodes)), KERNEL, || {
        format!("map_of must be u32 [{nodes}], got {:?}", blocks.map_of)
    })?;
    guard(
        u32_vec(blocks.offsets, None) && blocks.offsets.numel() >= 2,
        KERNEL,
        || format!("offsets must be u32 [maps + 1], got {:?}", blocks.offsets),
    )?;
    guard(u32_vec(blocks.row_ptr, Some(nodes + 1)), KERNEL, || {
        format!(
            "row_ptr must be u32 [{}], got {:?}",
            nodes + 1,
            blocks.row_ptr
        )
    })?;
    guard(
        u32_vec(blocks.col, None) && blocks.col.numel() >= 1,
        KERNEL,
        || format!("col must be u32 [max(nnz, 1)], got {:?}", blocks.col),
    )?;
    let gpu = rec.gpu();
    let row_loss = Tensor::empty(gpu, &[nodes], DType::F32)?;
    let d_z = Tensor::empty(gpu, &[nodes, d], DType::F32)?;
    let params = DecoderParams {
        nodes: u32_of(nodes, KERNEL, "nodes")?,
        d: d as u32,
        scale: 1.0 / (d as f32).sqrt(),
        weight,
    };
    let defines = [("DIM", d.to_string())];
    let spec = KernelSpec {
        family: KERNEL,
        source: SOURCE,
        entry: ADJACENCY_LOSS.name,
        defines: Defines::Given(&defines),
        bindings: ADJACENCY_LOSS.bindings,
    };
    let groups = grid_1d(gpu, params.nodes.div_ceil(64));
    rec.dispatch(
        &spec,
        &params,
        &[
            z,
            blocks.map_of,
            blocks.offsets,
            blocks.row_ptr,
            blocks.col,
            &row_loss,
            &d_z,
        ],
        groups,
    )?;
    Ok((row_loss, d_z))
}
