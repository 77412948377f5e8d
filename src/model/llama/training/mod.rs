//! Training through the LLaMA decoder, llm.c-style: each block is a forward that saves what
//! its backward needs (the block's inputs, q/k after RoPE, v, the attention output and its
//! log-sum-exp, the SwiGLU inputs, each adapter's input after its dropout and x·Aᵀ) and a
//! backward that reads them in
//! reverse. The base weights stay frozen in their file format (GGUF blocks, f16, f32): the
//! input gradient goes through them with `linear_input_grad`, so no dequantized copy exists.
//!
//! The fused projections of the inference path are kept (one q|k|v weight, gate/up
//! interleaved); their outputs are split into parts with `gather_columns` and the parts'
//! gradients put back with `scatter_columns`. Adapters act on the parts, as PEFT's do on
//! q_proj, v_proj, ….
//!
//! Layers below the first trained one see no adapter, so their output is the same for every
//! step: a trainer runs them once per sequence ([`Llama::frozen_hidden`]) and trains from there.
mod adapters;

use std::collections::BTreeMap;

use super::{Llama, Prefix, SeqInput};
use crate::gpu::kernels::attention::{attention_with_lse, AttentionOptions};
use crate::gpu::kernels::attention_backward::attention_backward;
use crate::gpu::kernels::columns::{gather_columns, scatter_columns, ColumnView};
use crate::gpu::kernels::dropout::{dropout, DropoutMask};
use crate::gpu::kernels::elementwise::{add, scale, swiglu, swiglu_backward};
use crate::gpu::kernels::embedding::embedding;
use crate::gpu::kernels::matmul::{matmul, MatmulOptions};
use crate::gpu::kernels::matmul_backward::{linear_input_grad, matmul_product, ProductOptions};
use crate::gpu::kernels::norm::{rms_norm, rms_norm_backward};
use crate::gpu::kernels::qmatmul::{qmatmul, QMatmulOptions};
use crate::gpu::kernels::rope::{rope, rope_backward, RopeOptions};
use crate::gpu::kernels::softmax::cross_entropy;
use crate::gpu::{DType, Recorder, Tensor};
use crate::model::error::{ModelError, ModelResult};
use adapters::check_targets;
pub use adapters::{LoraPair, LoraSet, LossTargets, Projection};

/// The loss of one sequence and the gradient with respect to the trained stack's input.
pub struct SequenceLoss {
    /// Σ weights[i] · (−log p(tokens[i])).
    pub loss: f64,
    /// dLoss/d(input hidden states) [T, hidden]: the gradient into prefix embeddings when the
    /// stack starts at layer 0.
    pub d_input: Tensor,
}

/// The adapters of one pass, their gradients and the seed of their dropout masks.
#[derive(Clone, Copy)]
struct Pass<'a> {
    lora: &'a LoraSet,
    grads: &'a LoraSet,
    dropout_seed: u64,
}

/// What a block's backward reads, saved by its forward.
struct BlockSaved {
    x: Tensor,
    q: Tensor,
    k: Tensor,
    v: Tensor,
    att: Tensor,
    lse: Tensor,
    x1: Tensor,
    gate: Tensor,
    up: Tensor,
    /// scale·(input·Aᵀ) per adapted projection.
    lora_u: BTreeMap<Projection, Tensor>,
    /// Each adapted projection's input after its dropout (the input itself without dropout).
    lora_x: BTreeMap<Projection, Tensor>,
}

fn attention_opts() -> AttentionOptions {
    AttentionOptions {
        causal: true,
        scale: None,
        max_keys: None,
    }
}

/// delta = (s·x·Aᵀ)·Bᵀ; returns (delta, s·x·Aᵀ).
fn lora_forward(
    rec: &mut Recorder,
    x: &Tensor,
    pair: &LoraPair,
    s: f32,
) -> ModelResult<(Tensor, Tensor)> {
    let bt = MatmulOptions {
        transpose_b: true,
        ..Default::default()
    };
    let xa = matmul(rec, x, &pair.a, None, bt)?;
    let u = scale(rec, &xa, s)?;
    let delta = matmul(rec, &u, &pair.b, None, bt)?;
    Ok((delta, u))
}

/// Given dY of the adapter's output: dB += dYᵀ·u, du = s·dY·B, dA += duᵀ·x, d_x += du·A
/// (through the same dropout mask as the forward, when there is one; x is the dropped input).
#[allow(clippy::too_many_arguments)]
fn lora_backward(
    rec: &mut Recorder,
    x: &Tensor,
    u: &Tensor,
    pair: &LoraPair,
    grad: &LoraPair,
    s: f32,
    dy: &Tensor,
    d_x: &Tensor,
    mask: Option<DropoutMask>,
) -> ModelResult<()> {
    let ta = ProductOptions {
        transpose_a: true,
        transpose_b: false,
    };
    let nn = ProductOptions::default();
    matmul_product(rec, dy, u, ta, Some(&grad.b))?;
    let dub = matmul_product(rec, dy, &pair.b, nn, None)?;
    let du = scale(rec, &dub, s)?;
    matmul_product(rec, &du, x, ta, Some(&grad.a))?;
    match mask {
        None => {
            matmul_product(rec, &du, &pair.a, nn, Some(d_x))?;
        }
        Some(mask) => {
            let d_dropped = matmul_product(rec, &du, &pair.a, nn, None)?;
            dropout(rec, &d_dropped, mask, Some(d_x))?;
        }
    }
    Ok(())
}

impl Llama {
    fn rope_opts(&self) -> RopeOptions {
        RopeOptions {
            layout: self.config.rope_layout,
            theta: self.config.rope_theta,
            rotary_dim: None,
        }
    }

    /// Token embeddings of a whole sequence on the host, prefix rows replaced.
    pub fn embed_sequence(&self, tokens: &[u32], prefix: Option<Prefix>) -> ModelResult<Vec<f32>> {
        let h = self.config.hidden;
        let mut x = vec![0.0f32; tokens.len() * h];
        for (i, &id) in tokens.iter().enumerate() {
            self.embed_row(id, &mut x[i * h..(i + 1) * h])?;
        }
        if let Some(p) = prefix {
            let n = p.embeddings.len() / h;
            if p.embeddings.len() % h != 0 || p.at + n > tokens.len() {
                return Err(ModelError::Invalid(format!(
                    "prefix embeddings of {} values are not [n, {h}] rows inside the {} tokens (at {})",
                    p.embeddings.len(),
                    tokens.len(),
                    p.at
                )));
            }
            x[p.at * h..(p.at + n) * h].copy_from_slice(p.embeddings);
        }
        Ok(x)
    }

    /// Hidden states [T, hidden] entering layer `layers` (0 = the embeddings), without any
    /// adapter: through the fused inference path, which is faster than the training blocks.
    pub fn frozen_hidden(
        &self,
        tokens: &[u32],
        prefix: Option<Prefix>,
        layers: usize,
    ) -> ModelResult<Vec<f32>> {
        if layers == 0 {
            return self.embed_sequence(tokens, prefix);
        }
        self.hidden_states(SeqInput { tokens, prefix }, layers)
    }

    /// Loss of one sequence whose hidden states entering layer `first_layer` are `input`
    /// [T, hidden], with `lora` on the layers from there up; the adapters' gradients are
    /// added into `grads` (same keys and shapes as `lora`). With `lora.dropout` > 0 the
    /// adapters' dropout masks are drawn from `dropout_seed` (one value per pass).
    pub fn lora_loss_and_grads(
        &self,
        input: &[f32],
        first_layer: usize,
        lora: &LoraSet,
        grads: &LoraSet,
        targets: LossTargets,
        dropout_seed: u64,
    ) -> ModelResult<SequenceLoss> {
        let c = &self.config;
        let h = c.hidden;
        let t = input.len() / h;
        check_targets(self, t, first_layer, lora, grads, &targets)?;
        let gpu = &*self.gpu;
        let positions = positions(self, t)?;
        let mut rec = Recorder::new(gpu);
        let mut x = Tensor::from_f32(gpu, &[t, h], input)?;
        let mut saved = Vec::new();
        for l in first_layer..c.n_layers {
            let (next, s) = self.block_forward(&mut rec, l, &x, &positions, lora, dropout_seed)?;
            saved.push(s);
            x = next;
        }
        // The LM head only at the rows that carry loss.
        let xs = embedding(&mut rec, &x, targets.rows)?;
        let hn = rms_norm(&mut rec, &xs, &self.final_norm, c.rms_eps)?;
        let logits = qmatmul(&mut rec, &hn, &self.lm_head, QMatmulOptions::default())?;
        let n = targets.rows.len();
        let tok = Tensor::from_u32(gpu, &[n], targets.tokens)?;
        let wt = Tensor::from_f32(gpu, &[n], targets.weights)?;
        let (loss, d_logits) = cross_entropy(&mut rec, &logits, &tok, &wt)?;
        let d_hn = linear_input_grad(&mut rec, &d_logits, &self.lm_head, None)?;
        let d_xs = rms_norm_backward(&mut rec, &xs, &self.final_norm, &d_hn, c.rms_eps)?;
        let mut dx = Tensor::from_f32(gpu, &[t, h], &vec![0.0; t * h])?;
        for (i, &r) in targets.rows.iter().enumerate() {
            let row = (h * 4) as u64;
            rec.copy(&d_xs, i as u64 * row, &dx, r as u64 * row, row);
        }
        for (l, s) in (first_layer..c.n_layers).zip(&saved).rev() {
            let pass = Pass {
                lora,
                grads,
                dropout_seed,
            };
            dx = self.block_backward(&mut rec, l, s, &dx, &positions, pass)?;
            rec.flush();
        }
        rec.submit();
        let loss = loss.read_f32(gpu)?.iter().map(|&v| v as f64).sum();
        Ok(SequenceLoss { loss, d_input: dx })
    }

    /// One block with its adapters, saving the activations its backward needs.
    fn block_forward(
        &self,
        rec: &mut Recorder,
        l: usize,
        x: &Tensor,
        positions: &Tensor,
        lora: &LoraSet,
        dropout_seed: u64,
    ) -> ModelResult<(Tensor, BlockSaved)> {
        let c = &self.config;
        let w = &self.layers[l];
        let t = x.dim(0);
        let (qd, kvd) = (c.q_dim(), c.kv_dim());
        let mut lora_u = BTreeMap::new();
        let mut lora_x = BTreeMap::new();
        let s = lora.scale();
        // part + its adapter's delta, remembering s·x·Aᵀ and the dropped x for the backward.
        let mut adapt = |rec: &mut Recorder,
                         p: Projection,
                         input: &Tensor,
                         part: Tensor|
         -> ModelResult<Tensor> {
            match lora.get(l, p) {
                None => Ok(part),
                Some(pair) => {
                    let dropped = match lora.dropout_mask(dropout_seed, l, p) {
                        Some(mask) => dropout(rec, input, mask, None)?,
                        None => input.clone(),
                    };
                    let (delta, u) = lora_forward(rec, &dropped, pair, s)?;
                    lora_u.insert(p, u);
                    lora_x.insert(p, dropped);
                    Ok(add(rec, &part, &delta)?)
                }
            }
        };
        let hn = rms_norm(rec, x, &w.attn_norm, c.rms_eps)?;
        let qkv = qmatmul(rec, &hn, &w.w_qkv, QMatmulOptions::default())?;
        let q = gather_columns(rec, &qkv, ColumnView::range(0, qd))?;
        let k = gather_columns(rec, &qkv, ColumnView::range(qd, kvd))?;
        let v = gather_columns(rec, &qkv, ColumnView::range(qd + kvd, kvd))?;
        let q = adapt(rec, Projection::Q, &hn, q)?;
        let k = adapt(rec, Projection::K, &hn, k)?;
        let v = adapt(rec, Projection::V, &hn, v)?;
        let ro = self.rope_opts();
        let q = rope(rec, &q.reshape(&[t, c.n_heads, c.head_dim])?, positions, ro)?;
        let k = rope(
            rec,
            &k.reshape(&[t, c.n_kv_heads, c.head_dim])?,
            positions,
            ro,
        )?;
        let q = q.reshape(&[1, t, c.n_heads, c.head_dim])?;
        let k = k.reshape(&[1, t, c.n_kv_heads, c.head_dim])?;
        let v = v.reshape(&[1, t, c.n_kv_heads, c.head_dim])?;
        let (att, lse) = attention_with_lse(rec, &q, &k, &v, None, attention_opts())?;
        let att = att.reshape(&[t, qd])?;
        let residual = QMatmulOptions {
            residual: Some(x),
            ..Default::default()
        };
        let x1 = qmatmul(rec, &att, &w.wo, residual)?;
        let x1 = adapt(rec, Projection::O, &att, x1)?;
        let hn2 = rms_norm(rec, &x1, &w.ffn_norm, c.rms_eps)?;
        let gu = qmatmul(rec, &hn2, &w.w_gate_up, QMatmulOptions::default())?;
        let inter = c.intermediate;
        let gate = gather_columns(rec, &gu, interleaved(0, inter))?;
        let up = gather_columns(rec, &gu, interleaved(1, inter))?;
        let gate = adapt(rec, Projection::Gate, &hn2, gate)?;
        let up = adapt(rec, Projection::Up, &hn2, up)?;
        let m = swiglu(rec, &gate, &up)?;
        let residual = QMatmulOptions {
            residual: Some(&x1),
            ..Default::default()
        };
        let x2 = qmatmul(rec, &m, &w.w_down, residual)?;
        let x2 = adapt(rec, Projection::Down, &m, x2)?;
        let saved = BlockSaved {
            x: x.clone(),
            q,
            k,
            v,
            att,
            lse,
            x1,
            gate,
            up,
            lora_u,
            lora_x,
        };
        Ok((x2, saved))
    }

    /// dLoss/dx of one block from dLoss/d(its output); adapter gradients added into `grads`.
    fn block_backward(
        &self,
        rec: &mut Recorder,
        l: usize,
        sv: &BlockSaved,
        dx2: &Tensor,
        positions: &Tensor,
        pass: Pass,
    ) -> ModelResult<Tensor> {
        let Pass {
            lora,
            grads,
            dropout_seed,
        } = pass;
        let c = &self.config;
        let w = &self.layers[l];
        let t = dx2.dim(0);
        let (qd, kvd, inter) = (c.q_dim(), c.kv_dim(), c.intermediate);
        let s = lora.scale();
        // Adds the adapter's share of d(input) into `d_input` and its gradients into `grads`.
        let adapter_back =
            |rec: &mut Recorder, p: Projection, dy: &Tensor, d_input: &Tensor| -> ModelResult<()> {
                if let (Some(pair), Some(grad), Some(u), Some(x)) = (
                    lora.get(l, p),
                    grads.get(l, p),
                    sv.lora_u.get(&p),
                    sv.lora_x.get(&p),
                ) {
                    let mask = lora.dropout_mask(dropout_seed, l, p);
                    lora_backward(rec, x, u, pair, grad, s, dy, d_input, mask)?;
                }
                Ok(())
            };
        // MLP: x2 = x1 + down(swiglu(gate, up)).
        let d_m = linear_input_grad(rec, dx2, &w.w_down, None)?;
        adapter_back(rec, Projection::Down, dx2, &d_m)?;
        let (d_gate, d_up) = swiglu_backward(rec, &sv.gate, &sv.up, &d_m)?;
        let d_gu = Tensor::empty(rec.gpu(), &[t, 2 * inter], DType::F32)?;
        scatter_columns(rec, &d_gate, &d_gu, interleaved(0, inter))?;
        scatter_columns(rec, &d_up, &d_gu, interleaved(1, inter))?;
        let d_hn2 = linear_input_grad(rec, &d_gu, &w.w_gate_up, None)?;
        adapter_back(rec, Projection::Gate, &d_gate, &d_hn2)?;
        adapter_back(rec, Projection::Up, &d_up, &d_hn2)?;
        let d_norm2 = rms_norm_backward(rec, &sv.x1, &w.ffn_norm, &d_hn2, c.rms_eps)?;
        let dx1 = add(rec, dx2, &d_norm2)?;
        // Attention: x1 = x + o(attention(rope(q), rope(k), v)).
        let d_att = linear_input_grad(rec, &dx1, &w.wo, None)?;
        adapter_back(rec, Projection::O, &dx1, &d_att)?;
        let att4 = sv.att.reshape(&[1, t, c.n_heads, c.head_dim])?;
        let d_att4 = d_att.reshape(&[1, t, c.n_heads, c.head_dim])?;
        let (dq, dk, dv) = attention_backward(
            rec,
            &sv.q,
            &sv.k,
            &sv.v,
            &att4,
            &sv.lse,
            &d_att4,
            None,
            attention_opts(),
        )?;
        let ro = self.rope_opts();
        let dq = rope_backward(
            rec,
            &dq.reshape(&[t, c.n_heads, c.head_dim])?,
            positions,
            ro,
        )?;
        let dk = rope_backward(
            rec,
            &dk.reshape(&[t, c.n_kv_heads, c.head_dim])?,
            positions,
            ro,
        )?;
        let (dq, dk, dv) = (
            dq.reshape(&[t, qd])?,
            dk.reshape(&[t, kvd])?,
            dv.reshape(&[t, kvd])?,
        );
        let d_qkv = Tensor::empty(rec.gpu(), &[t, qd + 2 * kvd], DType::F32)?;
        scatter_columns(rec, &dq, &d_qkv, ColumnView::range(0, qd))?;
        scatter_columns(rec, &dk, &d_qkv, ColumnView::range(qd, kvd))?;
        scatter_columns(rec, &dv, &d_qkv, ColumnView::range(qd + kvd, kvd))?;
        let d_hn = linear_input_grad(rec, &d_qkv, &w.w_qkv, None)?;
        adapter_back(rec, Projection::Q, &dq, &d_hn)?;
        adapter_back(rec, Projection::K, &dk, &d_hn)?;
        adapter_back(rec, Projection::V, &dv, &d_hn)?;
        let d_norm1 = rms_norm_backward(rec, &sv.x, &w.attn_norm, &d_hn, c.rms_eps)?;
        Ok(add(rec, &dx1, &d_norm1)?)
    }
}

/// Gate (`part` 0) or up (1) columns of the interleaved gate/up projection's output.
fn interleaved(part: usize, inter: usize) -> ColumnView {
    ColumnView {
        first: part,
        step: 2,
        width: inter,
    }
}

fn positions(m: &Llama, t: usize) -> ModelResult<Tensor> {
    let ids: Vec<u32> = (0..t as u32).collect();
    Ok(Tensor::from_u32(&m.gpu, &[t], &ids)?)
}
