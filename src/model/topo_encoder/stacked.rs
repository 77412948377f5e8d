//! A batch of maps as the encoder's kernels take it: graphs stacked block-diagonally into one
//! CSR matrix (a batch costs the dispatches of one map), the segment-averaging matrix of the
//! mean pool and the image regions padded to the longest (a map without images attends to
//! the learned token, copied into its slot 0).
use super::{MapInput, TopoEncoderConfig};
use crate::gpu::kernels::attention::seq_info;
use crate::gpu::kernels::gcn::Adjacency;
use crate::gpu::{Gpu, Tensor};
use crate::model::error::{ModelError, ModelResult};

pub(super) struct Stacked {
    pub batch: usize,
    /// Map b owns stacked rows offsets[b]..offsets[b+1].
    pub offsets: Vec<usize>,
    pub row_ptr_host: Vec<u32>,
    pub col_host: Vec<u32>,
    pub x: Tensor,
    pub row_ptr: Tensor,
    pub col: Tensor,
    /// [batch, nodes]: row b averages map b's nodes.
    pub seg: Tensor,
    /// [batch * max_regions, image_dim], zeros where padded or where the token goes.
    pub regions: Tensor,
    pub max_regions: usize,
    /// Rows of the key/value matrices that hold the learned no-image token.
    pub token_slots: Vec<usize>,
    pub seq: Tensor,
}

impl Stacked {
    pub fn new(gpu: &Gpu, c: &TopoEncoderConfig, maps: &[MapInput]) -> ModelResult<Self> {
        if maps.is_empty() {
            return Err(ModelError::Invalid("topology encoder: empty batch".into()));
        }
        let mut features = Vec::new();
        let mut row_ptr = vec![0u32];
        let mut col = Vec::new();
        let mut offsets = Vec::with_capacity(maps.len() + 1);
        let mut total = 0usize;
        for (b, m) in maps.iter().enumerate() {
            let nodes = m.row_ptr.len().saturating_sub(1);
            if nodes == 0 || m.features.len() != nodes * c.node_features {
                return Err(ModelError::Invalid(format!(
                    "topology encoder: map {b} has {} feature values for {nodes} nodes of {} features",
                    m.features.len(),
                    c.node_features
                )));
            }
            if m.row_ptr.windows(2).any(|w| w[0] > w[1])
                || m.row_ptr[nodes] as usize > m.col.len()
                || m.col.iter().any(|&j| j as usize >= nodes)
            {
                return Err(ModelError::Invalid(format!(
                    "topology encoder: map {b}'s adjacency is no CSR over its {nodes} nodes"
                )));
            }
            offsets.push(total);
            features.extend_from_slice(m.features);
            for i in 0..nodes {
                let (lo, hi) = (m.row_ptr[i] as usize, m.row_ptr[i + 1] as usize);
                col.extend(m.col[lo..hi].iter().map(|&j| j + total as u32));
                row_ptr.push(col.len() as u32);
            }
            total += nodes;
        }
        offsets.push(total);
        let batch = maps.len();
        let mut seg = vec![0f32; batch * total];
        for b in 0..batch {
            let (lo, hi) = (offsets[b], offsets[b + 1]);
            for i in lo..hi {
                seg[b * total + i] = 1.0 / (hi - lo) as f32;
            }
        }
        let max_regions = maps
            .iter()
            .map(|m| m.regions.map_or(1, |r| r.len() / c.image_dim))
            .max()
            .unwrap_or(1)
            .max(1);
        let mut kv_lens = Vec::with_capacity(batch);
        let mut token_slots = Vec::new();
        let mut regions = vec![0f32; batch * max_regions * c.image_dim];
        for (b, m) in maps.iter().enumerate() {
            match m.regions {
                Some(r) if !r.is_empty() => {
                    if r.len() % c.image_dim != 0 {
                        return Err(ModelError::Invalid(format!(
                            "topology encoder: map {b} has {} region values, not a multiple of image_dim {}",
                            r.len(),
                            c.image_dim
                        )));
                    }
                    regions[b * max_regions * c.image_dim..][..r.len()].copy_from_slice(r);
                    kv_lens.push(r.len() / c.image_dim);
                }
                _ => {
                    token_slots.push(b * max_regions);
                    kv_lens.push(1);
                }
            }
        }
        Ok(Self {
            batch,
            x: Tensor::from_f32(gpu, &[total, c.node_features], &features)?,
            row_ptr: Tensor::from_u32(gpu, &[total + 1], &row_ptr)?,
            col: Tensor::from_u32(
                gpu,
                &[col.len().max(1)],
                if col.is_empty() { &[u32::MAX] } else { &col },
            )?,
            seg: Tensor::from_f32(gpu, &[batch, total], &seg)?,
            regions: Tensor::from_f32(gpu, &[batch * max_regions, c.image_dim], &regions)?,
            max_regions,
            token_slots,
            seq: seq_info(gpu, &kv_lens, &vec![0; batch])?,
            offsets,
            row_ptr_host: row_ptr,
            col_host: col,
        })
    }

    pub fn nodes(&self) -> usize {
        *self.offsets.last().expect("at least one map")
    }

    pub fn adjacency(&self) -> Adjacency<'_> {
        Adjacency::Csr {
            row_ptr: &self.row_ptr,
            col_idx: &self.col,
            values: None,
        }
    }
}
