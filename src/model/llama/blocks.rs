//! The layer blocks of a step, recorded into the caller's recorder: input embedding, each
//! layer's attention and MLP, and the linear projections with their unmerged LoRA updates.

use super::*;

use super::weights::DeviceLora;

use crate::gpu::kernels::attention::{attention_packed, seq_info, AttentionOptions};
use crate::gpu::kernels::elementwise::add;
use crate::gpu::kernels::matmul::{matmul, MatmulOptions};
use crate::gpu::kernels::norm::rms_norm;
use crate::gpu::kernels::qmatmul::{
    fused_rope_fits, qkv_rope_scatter, qmatmul, QMatmulOptions, QkvRope,
};
use crate::gpu::kernels::rope::RopeLayout;
use crate::gpu::{Recorder, Tensor};
use crate::model::error::{ModelError, ModelResult};
use crate::model::loaders::gguf::dequantize_ggml;

impl Llama {
    pub(super) fn embed_row(&self, id: u32, out: &mut [f32]) -> ModelResult<()> {
        let c = &self.config;
        if id as usize >= c.vocab {
            return Err(ModelError::Invalid(format!(
                "token id {id} is outside the vocabulary of {}",
                c.vocab
            )));
        }
        let i = id as usize;
        match &self.embed {
            HostEmbedding::F32(t) => out.copy_from_slice(&t[i * c.hidden..(i + 1) * c.hidden]),
            HostEmbedding::Ggml {
                ty,
                row_bytes,
                bytes,
            } => out.copy_from_slice(&dequantize_ggml(
                *ty,
                &bytes[i * row_bytes..(i + 1) * row_bytes],
            )),
        }
        Ok(())
    }

    /// Everything of a step up to the output of layer `layers - 1`, recorded into the
    /// caller's `rec` (which it flushes every LAYERS_PER_SUBMIT layers, so the device starts
    /// early; the caller records what follows and submits): the inputs embedded, the cache
    /// rows written, each layer recorded. None when no sequence has new tokens.
    pub(super) fn record_layers(
        &self,
        rec: &mut Recorder,
        cache: &mut LlamaCache,
        inputs: &[SeqInput],
        adapter: Option<&str>,
        layers: usize,
    ) -> ModelResult<Option<RecordedLayers>> {
        let c = &self.config;
        let gpu = &*self.gpu;
        let batch = cache.batch();
        if inputs.len() != batch {
            return Err(ModelError::Invalid(format!(
                "forward: {} inputs for a cache of {batch} sequences",
                inputs.len()
            )));
        }
        let lora = match adapter {
            None => None,
            Some(name) => Some(self.adapters.get(name).ok_or_else(|| {
                ModelError::Invalid(format!(
                    "no LoRA adapter named {name:?} is loaded (loaded: {:?})",
                    self.adapter_names()
                ))
            })?),
        };
        // The new rows of all sequences back to back (no padding to the longest): sequence b's
        // rows start at starts[b].
        let n_rows: Vec<usize> = inputs.iter().map(|s| s.tokens.len()).collect();
        let starts: Vec<usize> = n_rows
            .iter()
            .scan(0, |acc, &n| {
                let s = *acc;
                *acc += n;
                Some(s)
            })
            .collect();
        let total: usize = n_rows.iter().sum();
        if total == 0 {
            return Ok(None);
        }
        let h = c.hidden;
        let mut x_host = vec![0.0f32; total * h];
        for (b, s) in inputs.iter().enumerate() {
            let old = cache.lens[b];
            if old + s.tokens.len() > cache.max_len {
                return Err(ModelError::Invalid(format!(
                    "sequence {b}: {old} cached + {} new tokens exceed the cache's max_len {}",
                    s.tokens.len(),
                    cache.max_len
                )));
            }
            for (i, &id) in s.tokens.iter().enumerate() {
                let r = starts[b] + i;
                self.embed_row(id, &mut x_host[r * h..(r + 1) * h])?;
            }
            if let Some(p) = s.prefix {
                let n = p.embeddings.len() / h;
                if p.embeddings.len() % h != 0 || p.at + n > s.tokens.len() {
                    return Err(ModelError::Invalid(format!(
                        "sequence {b}: prefix embeddings of {} values are not [n, {h}] rows inside the {} tokens (at {})",
                        p.embeddings.len(),
                        s.tokens.len(),
                        p.at
                    )));
                }
                let r = starts[b] + p.at;
                x_host[r * h..(r + n) * h].copy_from_slice(p.embeddings);
            }
        }
        let old_lens = cache.lens.clone();
        let new_lens: Vec<usize> = old_lens.iter().zip(&n_rows).map(|(a, b)| a + b).collect();
        let seq = seq_info(gpu, &new_lens, &old_lens)?;
        // No query row sees more keys than the longest sequence that has rows this step.
        let max_keys = new_lens
            .iter()
            .zip(&n_rows)
            .filter(|(_, &n)| n > 0)
            .map(|(&len, _)| len)
            .max();
        let row_seq: Vec<u32> = n_rows
            .iter()
            .enumerate()
            .flat_map(|(b, &n)| (0..n as u32).flat_map(move |i| [b as u32, i]))
            .collect();
        let row_seq = Tensor::from_u32(gpu, &[total, 2], &row_seq)?;
        let mut x = Tensor::activation_from_f32(gpu, &[total, h], &x_host)?;
        let half_split = c.rope_layout == RopeLayout::HalfSplit;
        // The interleaved layout (GGUF) rotates pairs an invocation of the QKV projection holds
        // together, so RoPE and the cache writes become that dispatch's epilogue.
        let fuse_rope = !half_split && fused_rope_fits(gpu);
        // Per layer: QKV (RMSNorm fused) → RoPE + KV-cache scatter (fused into the QKV
        // projection for the interleaved layout) → attention → O + residual → gate/up/SwiGLU
        // (RMSNorm fused) → down + residual: five or six dispatches and attention's, without LoRA.
        for (l, layer) in self.layers.iter().enumerate().take(layers) {
            let ll = lora.map(|v| &v[l]);
            let qkv_lora = ll.and_then(|a| a.qkv.as_ref());
            let rope = QkvRope {
                seq: &seq,
                row_seq: &row_seq,
                k_cache: cache.k[l].as_kv(),
                v_cache: cache.v[l].as_kv(),
                n_heads: c.n_heads,
                theta: c.rope_theta,
            };
            let q = if fuse_rope && qkv_lora.is_none() {
                qmatmul(
                    rec,
                    &x,
                    &layer.w_qkv,
                    QMatmulOptions {
                        norm: Some((&layer.attn_norm, c.rms_eps)),
                        rope: Some(rope),
                        ..Default::default()
                    },
                )?
            } else {
                let qkv = normed_linear(
                    rec,
                    &x,
                    &layer.attn_norm,
                    c.rms_eps,
                    &layer.w_qkv,
                    qkv_lora,
                    false,
                )?;
                qkv_rope_scatter(
                    rec,
                    &qkv,
                    rope.seq,
                    rope.row_seq,
                    rope.k_cache,
                    rope.v_cache,
                    c.n_heads,
                    c.rope_theta,
                    half_split,
                )?
            };
            let att = attention_packed(
                rec,
                &q,
                cache.k[l].as_kv(),
                cache.v[l].as_kv(),
                &seq,
                &row_seq,
                AttentionOptions {
                    causal: true,
                    scale: None,
                    max_keys,
                },
            )?;
            let att = att.reshape(&[total, c.q_dim()])?;
            x = linear(
                rec,
                &att,
                &layer.wo,
                ll.and_then(|a| a.o.as_ref()),
                Some(&x),
            )?;
            let g = normed_linear(
                rec,
                &x,
                &layer.ffn_norm,
                c.rms_eps,
                &layer.w_gate_up,
                ll.and_then(|a| a.gate_up.as_ref()),
                true,
            )?;
            x = linear(
                rec,
                &g,
                &layer.w_down,
                ll.and_then(|a| a.down.as_ref()),
                Some(&x),
            )?;
            if (l + 1) % LAYERS_PER_SUBMIT == 0 {
                rec.flush();
            }
        }
        cache.lens = new_lens;
        Ok(Some(RecordedLayers { x, n_rows, starts }))
    }
}

/// x·Wᵀ (+ residual), with an unmerged LoRA update (x·Aᵀ)·Bᵀ folded into the addend.
pub(super) fn linear(
    rec: &mut Recorder,
    x: &Tensor,
    w: &Tensor,
    lora: Option<&DeviceLora>,
    residual: Option<&Tensor>,
) -> ModelResult<Tensor> {
    let addend = match lora {
        None => residual.cloned(),
        Some(l) => {
            let d = lora_delta(rec, x, l)?;
            Some(match residual {
                Some(r) => add(rec, &d, r)?,
                None => d,
            })
        }
    };
    Ok(qmatmul(
        rec,
        x,
        w,
        QMatmulOptions {
            residual: addend.as_ref(),
            ..Default::default()
        },
    )?)
}

/// RMSNorm(x)·Wᵀ (SwiGLU'd when `swiglu`): the norm fused into the matmul, unless an unmerged
/// LoRA update needs the normalised x, which then gets its own dispatch.
pub(super) fn normed_linear(
    rec: &mut Recorder,
    x: &Tensor,
    norm: &Tensor,
    eps: f32,
    w: &Tensor,
    lora: Option<&DeviceLora>,
    swiglu: bool,
) -> ModelResult<Tensor> {
    match lora {
        None => Ok(qmatmul(
            rec,
            x,
            w,
            QMatmulOptions {
                norm: Some((norm, eps)),
                swiglu,
                ..Default::default()
            },
        )?),
        Some(_) => {
            let hn = rms_norm(rec, x, norm, eps)?;
            if swiglu {
                swiglu_linear(rec, &hn, w, lora)
            } else {
                linear(rec, &hn, w, lora, None)
            }
        }
    }
}

pub(super) fn swiglu_linear(
    rec: &mut Recorder,
    x: &Tensor,
    w: &Tensor,
    lora: Option<&DeviceLora>,
) -> ModelResult<Tensor> {
    let pre = match lora {
        None => None,
        Some(l) => Some(lora_delta(rec, x, l)?),
    };
    Ok(qmatmul(
        rec,
        x,
        w,
        QMatmulOptions {
            swiglu: true,
            pre_swiglu: pre.as_ref(),
            ..Default::default()
        },
    )?)
}

pub(super) fn lora_delta(rec: &mut Recorder, x: &Tensor, l: &DeviceLora) -> ModelResult<Tensor> {
    let bt = MatmulOptions {
        transpose_b: true,
        ..Default::default()
    };
    let u = matmul(rec, x, &l.a, None, bt)?;
    Ok(matmul(rec, &u, &l.b, None, bt)?)
}
