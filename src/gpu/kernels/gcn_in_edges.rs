//! A CSR adjacency's transpose for the CSR backward of gpu::kernels::gcn (re-exported from
//! gpu::kernels::gcn_backward): C = D^-1/2 Â D^-1/2 with row degrees is not symmetric for a
//! directed graph, so dH = Cᵀ dZ gathers over each node's in-edges.
use crate::gpu::error::{shape_error, GpuResult};
use crate::gpu::{Gpu, Tensor};

/// Errors are the backward launcher's.
const KERNEL: &str = "gcn_backward";

/// Every node's in-edges: the rows of Aᵀ for a CSR adjacency `row_ptr` [n + 1], `col_idx`
/// [nnz]. Build it from the same host arrays that were uploaded for the forward.
#[derive(Clone, Debug)]
pub struct InEdges {
    /// u32 [n + 1]: node j's in-edges are entries row_ptr[j]..row_ptr[j + 1].
    pub row_ptr: Tensor,
    /// u32 [m]: the edge's source node i (the forward's row).
    pub src: Tensor,
    /// u32 [m]: the edge's index e into the forward's `col_idx` / `values`.
    pub edge: Tensor,
    pub(super) nnz: usize,
}

impl InEdges {
    /// Counting sort of the edges by column, stable, so each node's in-edges are in increasing
    /// source order. Columns >= n are dropped, as the forward skips them.
    pub fn from_csr(gpu: &Gpu, row_ptr: &[u32], col_idx: &[u32]) -> GpuResult<Self> {
        let bad = |message: String| Err(shape_error(KERNEL, message));
        let Some(&last) = row_ptr.last() else {
            return bad("in-edges: CSR row_ptr is empty; it needs n + 1 entries".into());
        };
        if last as usize != col_idx.len() || row_ptr.windows(2).any(|w| w[0] > w[1]) {
            return bad(format!(
                "in-edges: CSR row_ptr must be non-decreasing and end at nnz = {} (col_idx's \
                 length); it runs {}..{last}",
                col_idx.len(),
                row_ptr[0]
            ));
        }
        let n = row_ptr.len() - 1;
        let mut start = vec![0u32; n + 1];
        for &j in col_idx.iter().filter(|&&j| (j as usize) < n) {
            start[j as usize + 1] += 1;
        }
        for j in 0..n {
            start[j + 1] += start[j];
        }
        let m = start[n] as usize;
        let (mut src, mut edge) = (vec![0u32; m], vec![0u32; m]);
        let mut next = start.clone();
        for i in 0..n {
            let lo = row_ptr[i] as usize;
            for (e, &j) in (lo..).zip(&col_idx[lo..row_ptr[i + 1] as usize]) {
                let j = j as usize;
                if j < n {
                    let q = next[j] as usize;
                    (src[q], edge[q]) = (i as u32, e as u32);
                    next[j] += 1;
                }
            }
        }
        Ok(InEdges {
            row_ptr: Tensor::from_u32(gpu, &[n + 1], &start)?,
            src: Tensor::from_u32(gpu, &[m], &src)?,
            edge: Tensor::from_u32(gpu, &[m], &edge)?,
            nnz: col_idx.len(),
        })
    }
}
