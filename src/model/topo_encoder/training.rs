//! Training the topology-map encoder, cross-attention and projector (paper: trained jointly
//! with the LoRA adapters). The forward keeps every activation its backward reads
//! ([`Activations`]); the backward walks the encoder in reverse from dL/d(prefix embeddings),
//! which the LLM's backward returns at the map's placeholder rows, and from dL/dZ of the map
//! loss (see `gpu::kernels::map_decoder` for how A_S is read off the node embeddings Z).
//! Gradients are added into [`EncoderGrads`], one f32 tensor per weight, named as the
//! safetensors file names them.
use std::collections::BTreeMap;

use super::stacked::Stacked;
use super::{gcn1_options, gcn2_options, MapInput, TopoEncoder, PROJECTOR_ACTIVATION};
use crate::gpu::kernels::attention::AttentionOptions;
use crate::gpu::kernels::attention_backward::attention_backward;
use crate::gpu::kernels::elementwise::{activation_backward, add};
use crate::gpu::kernels::gcn_backward::{first_layer_backward, gcn_layer_backward, InEdges};
use crate::gpu::kernels::map_decoder::{adjacency_loss, MapBlocks};
use crate::gpu::kernels::matmul_backward::{matmul_product, ProductOptions};
use crate::gpu::kernels::optimizer::{add_scaled_in_place, fill_zero};
use crate::gpu::{Gpu, Recorder, Tensor};
use crate::model::error::{ModelError, ModelResult};

/// What the encoder's backward reads, saved by [`TopoEncoder::forward_for_training`].
pub struct Activations {
    pub(super) h1: Tensor,
    /// The second GCN layer's output: the node embeddings Z of the map loss.
    pub(super) h2: Tensor,
    pub(super) pooled: Tensor,
    pub(super) q4: Tensor,
    pub(super) k4: Tensor,
    pub(super) v4: Tensor,
    pub(super) attended: Tensor,
    pub(super) lse: Tensor,
    pub(super) m: Tensor,
    pub(super) pre1: Tensor,
    pub(super) hidden: Tensor,
    pub(super) token_row: Tensor,
}

/// One training forward: the prefix embeddings and what the backward needs.
pub struct EncoderPass {
    /// f32 [maps, prefix_tokens, llm_hidden].
    pub prefix: Tensor,
    stacked: Stacked,
    acts: Activations,
}

/// A map's ground-truth adjacency A_C as CSR over its own nodes (symmetric, no self loops).
#[derive(Clone, Copy, Debug)]
pub struct CompleteAdjacency<'a> {
    pub row_ptr: &'a [u32],
    pub col: &'a [u32],
}

/// Gradient (or Adam moment) per weight, named and shaped as [`TopoEncoder`]'s weights.
pub type EncoderGrads = BTreeMap<String, Tensor>;

const TRANSPOSE_A: ProductOptions = ProductOptions {
    transpose_a: true,
    transpose_b: false,
};
const TRANSPOSE_B: ProductOptions = ProductOptions {
    transpose_a: false,
    transpose_b: true,
};
const PLAIN: ProductOptions = ProductOptions {
    transpose_a: false,
    transpose_b: false,
};

impl TopoEncoder {
    /// Every weight in name order (the order optimizers and checkpoints use).
    pub fn parameters(&self) -> Vec<(&str, &Tensor)> {
        self.weights.iter().map(|(k, v)| (k.as_str(), v)).collect()
    }

    /// f32 zeros shaped as every weight.
    pub fn zeros_like(&self, gpu: &Gpu) -> ModelResult<EncoderGrads> {
        self.weights
            .iter()
            .map(|(k, v)| {
                Ok((
                    k.clone(),
                    Tensor::from_f32(gpu, v.shape(), &vec![0.0; v.numel()])?,
                ))
            })
            .collect()
    }

    /// The forward of [`TopoEncoder::forward`] (the same values), keeping its activations.
    pub fn forward_for_training(
        &self,
        rec: &mut Recorder,
        maps: &[MapInput],
    ) -> ModelResult<EncoderPass> {
        let stacked = Stacked::new(rec.gpu(), &self.config, maps)?;
        let (prefix, acts) = self.record(rec, &stacked, true)?;
        Ok(EncoderPass {
            prefix,
            stacked,
            acts: acts.expect("kept"),
        })
    }

    /// The map loss of a pass: (row_loss f32 [nodes], dL/dZ f32 [nodes, hidden]); the loss is
    /// Σ row_loss, `weight` times the mean over maps of each map's mean squared error between
    /// A_S = sigmoid(Z Zᵀ/√d) and `complete[b]` over ordered pairs of distinct nodes.
    pub fn map_loss(
        &self,
        rec: &mut Recorder,
        pass: &EncoderPass,
        complete: &[CompleteAdjacency],
        weight: f32,
    ) -> ModelResult<(Tensor, Tensor)> {
        let s = &pass.stacked;
        if complete.len() != s.batch {
            return Err(ModelError::Invalid(format!(
                "map loss: {} target adjacencies for {} maps",
                complete.len(),
                s.batch
            )));
        }
        let mut map_of = Vec::with_capacity(s.nodes());
        let mut row_ptr = vec![0u32];
        let mut col = Vec::new();
        for (b, target) in complete.iter().enumerate() {
            let (lo, hi) = (s.offsets[b], s.offsets[b + 1]);
            let n = hi - lo;
            let ok = target.row_ptr.len() == n + 1
                && target.row_ptr.windows(2).all(|w| w[0] <= w[1])
                && target.row_ptr[n] as usize == target.col.len()
                && target.col.iter().all(|&j| (j as usize) < n);
            if !ok {
                return Err(ModelError::Invalid(format!(
                    "map loss: the target adjacency of map {b} is no CSR over its {n} nodes"
                )));
            }
            map_of.extend(std::iter::repeat_n(b as u32, n));
            for i in 0..n {
                let (a, z) = (target.row_ptr[i] as usize, target.row_ptr[i + 1] as usize);
                col.extend(target.col[a..z].iter().map(|&j| j + lo as u32));
                row_ptr.push(col.len() as u32);
            }
        }
        let gpu = rec.gpu();
        let offsets: Vec<u32> = s.offsets.iter().map(|&o| o as u32).collect();
        let map_of = Tensor::from_u32(gpu, &[map_of.len()], &map_of)?;
        let offsets = Tensor::from_u32(gpu, &[offsets.len()], &offsets)?;
        let row_ptr = Tensor::from_u32(gpu, &[row_ptr.len()], &row_ptr)?;
        let col = if col.is_empty() { vec![u32::MAX] } else { col };
        let col = Tensor::from_u32(gpu, &[col.len()], &col)?;
        let blocks = MapBlocks {
            map_of: &map_of,
            offsets: &offsets,
            row_ptr: &row_ptr,
            col: &col,
        };
        let weight = weight / s.batch as f32;
        Ok(adjacency_loss(rec, &pass.acts.h2, &blocks, weight)?)
    }

    /// Adds dL/d(every weight) into `grads`, from dL/d(prefix) f32 [maps, prefix_tokens,
    /// llm_hidden] (None: the prefix carries no loss) and dL/dZ from [`Self::map_loss`].
    pub fn backward(
        &self,
        rec: &mut Recorder,
        pass: &EncoderPass,
        d_prefix: Option<&Tensor>,
        d_z: Option<&Tensor>,
        grads: &EncoderGrads,
    ) -> ModelResult<()> {
        let c = &self.config;
        let (s, a) = (&pass.stacked, &pass.acts);
        let gpu = rec.gpu();
        let batch = s.batch;
        let g = |name: &str| &grads[name];
        let ones = Tensor::from_f32(gpu, &[batch, 1], &vec![1.0; batch])?;
        let width = c.prefix_tokens * c.llm_hidden;
        let d_out = match d_prefix {
            Some(d) if d.shape() == pass.prefix.shape() => d.reshape(&[batch, width])?,
            Some(d) => {
                return Err(ModelError::Invalid(format!(
                    "encoder backward: d_prefix {d:?} is not the prefix's shape {:?}",
                    pass.prefix.shape()
                )))
            }
            None => Tensor::from_f32(gpu, &[batch, width], &vec![0.0; batch * width])?,
        };
        // Projector: out = hidden·W2 + b2, hidden = gelu(pre1), pre1 = m·W1 + b1.
        matmul_product(
            rec,
            &a.hidden,
            &d_out,
            TRANSPOSE_A,
            Some(g("proj.fc2.weight")),
        )?;
        bias_grad(rec, &ones, &d_out, g("proj.fc2.bias"))?;
        let d_hidden = matmul_product(rec, &d_out, self.w("proj.fc2.weight"), TRANSPOSE_B, None)?;
        let d_pre1 = activation_backward(rec, &a.pre1, &d_hidden, PROJECTOR_ACTIVATION)?;
        matmul_product(rec, &a.m, &d_pre1, TRANSPOSE_A, Some(g("proj.fc1.weight")))?;
        bias_grad(rec, &ones, &d_pre1, g("proj.fc1.bias"))?;
        let d_m = matmul_product(rec, &d_pre1, self.w("proj.fc1.weight"), TRANSPOSE_B, None)?;

        // m = q + attention(q, k, v): the residual and the attention both reach q.
        let d_att = d_m.reshape(&[batch, 1, 1, c.attn_dim])?;
        let (dq, dk, dv) = attention_backward(
            rec,
            &a.q4,
            &a.k4,
            &a.v4,
            &a.attended,
            &a.lse,
            &d_att,
            Some(&s.seq),
            AttentionOptions::default(),
        )?;
        let d_q = add(rec, &d_m, &dq.reshape(&[batch, c.attn_dim])?)?;
        let rows = batch * s.max_regions;
        let dk = dk.reshape(&[rows, c.attn_dim])?;
        let dv = dv.reshape(&[rows, c.attn_dim])?;
        // Region rows: k = regions·Wk (the token's slots hold zeros in `regions`).
        matmul_product(rec, &s.regions, &dk, TRANSPOSE_A, Some(g("xattn.w_k")))?;
        matmul_product(rec, &s.regions, &dv, TRANSPOSE_A, Some(g("xattn.w_v")))?;
        if !s.token_slots.is_empty() {
            self.token_backward(rec, s, a, &dk, &dv, grads)?;
        }
        matmul_product(rec, &a.pooled, &d_q, TRANSPOSE_A, Some(g("xattn.w_q")))?;
        let d_pooled = matmul_product(rec, &d_q, self.w("xattn.w_q"), TRANSPOSE_B, None)?;

        // Mean pool: pooled = seg·h2, so dh2 = segᵀ·d_pooled, plus the map loss's dZ.
        let d_h2 = matmul_product(rec, &s.seg, &d_pooled, TRANSPOSE_A, None)?;
        if let Some(d_z) = d_z {
            add_scaled_in_place(rec, &d_h2, d_z, 1.0)?;
        }
        let adj = s.adjacency();
        let in_edges = InEdges::from_csr(gpu, &s.row_ptr_host, &s.col_host)?;
        let g2 = gcn_layer_backward(
            rec,
            &adj,
            Some(&in_edges),
            &a.h1,
            self.w("gcn2.weight"),
            Some(self.w("gcn2.bias")),
            gcn2_options(),
            &a.h2,
            &d_h2,
        )?;
        add_scaled_in_place(rec, g("gcn2.weight"), &g2.d_weight, 1.0)?;
        if let Some(db) = &g2.d_bias {
            add_scaled_in_place(rec, g("gcn2.bias"), db, 1.0)?;
        }
        let g1 = first_layer_backward(
            rec,
            &adj,
            Some(&in_edges),
            &s.x,
            self.w("gcn1.w_self"),
            self.w("gcn1.w_neighbour"),
            Some(self.w("gcn1.bias")),
            gcn1_options(),
            &a.h1,
            &g2.d_input,
        )?;
        add_scaled_in_place(rec, g("gcn1.w_self"), &g1.d_w_self, 1.0)?;
        add_scaled_in_place(rec, g("gcn1.w_neighbour"), &g1.d_w_neighbour, 1.0)?;
        if let Some(db) = &g1.d_bias {
            add_scaled_in_place(rec, g("gcn1.bias"), db, 1.0)?;
        }
        Ok(())
    }

    /// The learned no-image token: its key and value were copied into `s.token_slots`, so
    /// their gradients are the sums of dk and dv over those rows.
    fn token_backward(
        &self,
        rec: &mut Recorder,
        s: &Stacked,
        a: &Activations,
        dk: &Tensor,
        dv: &Tensor,
        grads: &EncoderGrads,
    ) -> ModelResult<()> {
        let c = &self.config;
        let rows = dk.dim(0);
        let mut select = vec![0f32; rows];
        for &slot in &s.token_slots {
            select[slot] = 1.0;
        }
        let select = Tensor::from_f32(rec.gpu(), &[1, rows], &select)?;
        let d_token_k = matmul_product(rec, &select, dk, PLAIN, None)?;
        let d_token_v = matmul_product(rec, &select, dv, PLAIN, None)?;
        matmul_product(
            rec,
            &a.token_row,
            &d_token_k,
            TRANSPOSE_A,
            Some(&grads["xattn.w_k"]),
        )?;
        matmul_product(
            rec,
            &a.token_row,
            &d_token_v,
            TRANSPOSE_A,
            Some(&grads["xattn.w_v"]),
        )?;
        let token_grad = grads["xattn.no_image_token"].reshape(&[1, c.image_dim])?;
        matmul_product(
            rec,
            &d_token_k,
            self.w("xattn.w_k"),
            TRANSPOSE_B,
            Some(&token_grad),
        )?;
        matmul_product(
            rec,
            &d_token_v,
            self.w("xattn.w_v"),
            TRANSPOSE_B,
            Some(&token_grad),
        )?;
        Ok(())
    }
}

/// d_bias += Σ_rows d (as onesᵀ·d into the bias viewed as one row).
fn bias_grad(rec: &mut Recorder, ones: &Tensor, d: &Tensor, bias: &Tensor) -> ModelResult<()> {
    let row = bias.reshape(&[1, bias.numel()])?;
    matmul_product(rec, ones, d, TRANSPOSE_A, Some(&row))?;
    Ok(())
}

/// Sets every gradient to zero (before a step's accumulation).
pub fn zero_grads(rec: &mut Recorder, grads: &EncoderGrads) -> ModelResult<()> {
    for t in grads.values() {
        fill_zero(rec, t)?;
    }
    Ok(())
}
