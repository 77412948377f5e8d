//! The BertModel forward pass on the device: embeddings -> LayerNorm -> N post-norm layers ->
//! token features, then masked mean pooling and L2 normalisation (sentence-transformers).
//! A batch of sequences of different lengths is recorded as one command buffer: products run
//! on the real tokens only (packed rows), attention and pooling on the grid padded to the
//! longest sequence, where padding keys and padding rows are masked.
use std::sync::Arc;

use super::weights::{BertLayerWeights, BertWeights, Linear, Norm};
use super::BertConfig;
use crate::gpu::kernels::attention::{attention, seq_info, AttentionOptions};
use crate::gpu::kernels::elementwise::add;
use crate::gpu::kernels::embedding::embedding;
use crate::gpu::kernels::matmul::{matmul, MatmulOptions};
use crate::gpu::kernels::norm::{layer_norm, rms_norm};
use crate::gpu::kernels::pool::mean_pool;
use crate::gpu::kernels::Activation;
use crate::gpu::{Gpu, GpuResult, Recorder, Tensor};
use crate::model::error::{ModelError, ModelResult};

/// What one forward returns, per input sequence in input order.
#[derive(Clone, Debug, Default)]
pub struct BertOutput {
    pub hidden_size: usize,
    pub token_ids: Vec<Vec<u32>>,
    /// Last hidden state, [len, hidden] row-major per sequence (padding rows dropped); empty
    /// vectors when the forward was asked for embeddings only.
    pub token_features: Vec<Vec<f32>>,
    /// Masked mean of the token features, L2-normalised: [hidden] per sequence.
    pub embeddings: Vec<Vec<f32>>,
}

/// A BertModel on one device.
pub struct BertModel {
    pub gpu: Arc<Gpu>,
    pub config: BertConfig,
    pub weights: BertWeights,
    /// Largest padded grid (sequences × longest length) one forward records; longer input
    /// lists run as several forwards so intermediates stay far below binding limits.
    pub max_grid_rows: usize,
    activation: Activation,
    /// [hidden] filled with 1/sqrt(hidden): RMSNorm with this weight is x / ||x||₂.
    l2_weight: Tensor,
}

impl BertModel {
    pub fn new(gpu: Arc<Gpu>, config: BertConfig, weights: BertWeights) -> ModelResult<Self> {
        let activation = config.activation().expect("validated with the config");
        let h = config.hidden_size;
        let l2_weight = Tensor::from_f32(&gpu, &[h], &vec![1.0 / (h as f32).sqrt(); h])?;
        Ok(BertModel {
            gpu,
            config,
            weights,
            max_grid_rows: DEFAULT_MAX_GRID_ROWS,
            activation,
            l2_weight,
        })
    }

    /// Run token id sequences (each with its [CLS] ... [SEP]) through the encoder, batched
    /// (one forward per `max_grid_rows` of padded grid); `with_tokens` also reads back the
    /// token features.
    pub fn forward(&self, ids: &[Vec<u32>], with_tokens: bool) -> ModelResult<BertOutput> {
        let max = self.config.max_position_embeddings;
        for (index, seq) in ids.iter().enumerate() {
            if seq.is_empty() {
                return Err(ModelError::EmptySequence { index });
            }
            if seq.len() > max {
                return Err(ModelError::SequenceTooLong {
                    index,
                    tokens: seq.len(),
                    max,
                });
            }
        }
        let mut out = BertOutput {
            hidden_size: self.config.hidden_size,
            ..Default::default()
        };
        let mut start = 0;
        while start < ids.len() {
            // Greedy: extend the batch while its padded grid fits (one sequence always does).
            let mut end = start + 1;
            let mut longest = ids[start].len();
            while end < ids.len()
                && (end + 1 - start) * longest.max(ids[end].len()) <= self.max_grid_rows
            {
                longest = longest.max(ids[end].len());
                end += 1;
            }
            let part = self.forward_batch(&ids[start..end], with_tokens)?;
            out.token_ids.extend(part.token_ids);
            out.token_features.extend(part.token_features);
            out.embeddings.extend(part.embeddings);
            start = end;
        }
        Ok(out)
    }

    /// One recorded forward of a batch of checked, non-empty sequences.
    fn forward_batch(&self, ids: &[Vec<u32>], with_tokens: bool) -> ModelResult<BertOutput> {
        let h = self.config.hidden_size;
        let mut out = BertOutput {
            hidden_size: h,
            token_ids: ids.to_vec(),
            ..Default::default()
        };
        if ids.is_empty() {
            return Ok(out);
        }
        let rows = Rows::new(ids);
        let (batch, len) = (rows.batch, rows.len);
        let lens: Vec<usize> = ids.iter().map(Vec::len).collect();
        let flat_ids: Vec<u32> = ids.iter().flatten().copied().collect();
        let positions: Vec<u32> = ids.iter().flat_map(|s| 0..s.len() as u32).collect();
        let mask: Vec<u32> = ids
            .iter()
            .flat_map(|s| (0..len).map(|p| (p < s.len()) as u32))
            .collect();
        let gpu = &*self.gpu;
        let mask_t = Tensor::from_u32(gpu, &[batch, len], &mask)?;
        let seq_t = seq_info(gpu, &lens, &vec![0; batch])?;

        let (features, embeddings) = gpu.record(|rec| {
            let mut x = self.embed(rec, &flat_ids, &positions)?;
            for layer in &self.weights.layers {
                x = self.layer(rec, &x, layer, &rows, &seq_t)?;
            }
            let grid = rows.pad(rec, &x)?.reshape(&[batch, len, h])?;
            let pooled = mean_pool(rec, &grid, Some(&mask_t))?;
            // x / sqrt(Σx² + h·eps) with eps tiny: F.normalize's x / max(||x||, 1e-12) for
            // every non-zero pooled vector.
            let embeddings = rms_norm(rec, &pooled, &self.l2_weight, 1e-24 / h as f32)?;
            Ok((x, embeddings))
        })?;

        let emb = embeddings.read_f32(gpu)?;
        out.embeddings = emb.chunks_exact(h).map(<[f32]>::to_vec).collect();
        if with_tokens {
            let all = features.read_f32(gpu)?;
            let mut start = 0;
            out.token_features = lens
                .iter()
                .map(|&n| {
                    start += n;
                    all[(start - n) * h..start * h].to_vec()
                })
                .collect();
        } else {
            out.token_features = vec![Vec::new(); batch];
        }
        Ok(out)
    }

    /// word + (position + token type 0) embeddings, LayerNorm: [tokens, hidden], packed.
    fn embed(&self, rec: &mut Recorder, ids: &[u32], positions: &[u32]) -> GpuResult<Tensor> {
        let w = &self.weights;
        let words = embedding(rec, &w.word_embeddings, ids)?;
        let pos = embedding(rec, &w.position_and_type0, positions)?;
        let x = add(rec, &words, &pos)?;
        self.norm(rec, &x, &w.embedding_norm)
    }

    fn layer(
        &self,
        rec: &mut Recorder,
        x: &Tensor,
        w: &BertLayerWeights,
        rows: &Rows,
        seq: &Tensor,
    ) -> GpuResult<Tensor> {
        let heads = self.config.num_attention_heads;
        let hd = self.config.head_dim();
        let h = self.config.hidden_size;
        // [tokens, 3h] viewed as [3·tokens, h]: row 3r + j is part j of token r.
        let qkv = linear(rec, x, &w.qkv, Activation::None)?;
        let qkv = qkv.reshape(&[3 * qkv.dim(0), h])?;
        let mut parts = Vec::with_capacity(3);
        for ids in &rows.grid_from_qkv {
            let part = embedding(rec, &qkv, ids)?;
            parts.push(part.reshape(&[rows.batch, rows.len, heads, hd])?);
        }
        let (q, k, v) = (&parts[0], &parts[1], &parts[2]);
        // Non-causal; keys past each sequence's length (padding) are masked by `seq`.
        let ctx = attention(rec, q, k, v, Some(seq), AttentionOptions::default())?;
        let ctx = rows.unpad(rec, &ctx.reshape(&[rows.batch * rows.len, h])?)?;
        let a = linear(rec, &ctx, &w.attention_output, Activation::None)?;
        let res = add(rec, &a, x)?;
        let x = self.norm(rec, &res, &w.attention_norm)?;
        let inter = linear(rec, &x, &w.intermediate, self.activation)?;
        let o = linear(rec, &inter, &w.output, Activation::None)?;
        let res = add(rec, &o, &x)?;
        self.norm(rec, &res, &w.output_norm)
    }

    fn norm(&self, rec: &mut Recorder, x: &Tensor, n: &Norm) -> GpuResult<Tensor> {
        layer_norm(
            rec,
            x,
            &n.weight,
            &n.bias,
            self.config.layer_norm_eps as f32,
        )
    }
}

/// Where each token's row lives. Products, norms and adds run on packed rows (the real
/// tokens, sequence after sequence, so padding costs no FLOPs); attention and pooling need
/// the padded [batch, len] grid. Moving between the two is a row gather.
struct Rows {
    batch: usize,
    len: usize,
    /// Grid row -> packed row; padding rows point at row 0 (they are masked).
    grid_from_packed: Vec<u32>,
    /// Packed row -> grid row.
    packed_from_grid: Vec<u32>,
    /// Grid row -> row of the stacked [3·tokens, h] query/key/value product, per part.
    grid_from_qkv: [Vec<u32>; 3],
}

impl Rows {
    fn new(ids: &[Vec<u32>]) -> Rows {
        let len = ids.iter().map(Vec::len).max().unwrap_or(0);
        let mut grid_from_packed = vec![0u32; ids.len() * len];
        let mut packed_from_grid = Vec::new();
        for (b, seq) in ids.iter().enumerate() {
            for p in 0..seq.len() {
                grid_from_packed[b * len + p] = packed_from_grid.len() as u32;
                packed_from_grid.push((b * len + p) as u32);
            }
        }
        let grid_from_qkv =
            [0, 1, 2].map(|j| grid_from_packed.iter().map(|&r| 3 * r + j).collect());
        Rows {
            batch: ids.len(),
            len,
            grid_from_packed,
            packed_from_grid,
            grid_from_qkv,
        }
    }

    /// Every sequence has the longest length: packed and grid rows coincide.
    fn same_lengths(&self) -> bool {
        self.packed_from_grid.len() == self.batch * self.len
    }

    /// [tokens, d] -> [batch·len, d].
    fn pad(&self, rec: &mut Recorder, x: &Tensor) -> GpuResult<Tensor> {
        if self.same_lengths() {
            return Ok(x.clone());
        }
        embedding(rec, x, &self.grid_from_packed)
    }

    /// [batch·len, d] -> [tokens, d].
    fn unpad(&self, rec: &mut Recorder, x: &Tensor) -> GpuResult<Tensor> {
        if self.same_lengths() {
            return Ok(x.clone());
        }
        embedding(rec, x, &self.packed_from_grid)
    }
}

/// 4096 grid rows: MiniLM's largest intermediate is then 4096 × 1536 f32 = 25 MB.
const DEFAULT_MAX_GRID_ROWS: usize = 4096;

/// act(x · Wᵀ + b).
fn linear(rec: &mut Recorder, x: &Tensor, l: &Linear, activation: Activation) -> GpuResult<Tensor> {
    let opts = MatmulOptions {
        transpose_b: true,
        activation,
    };
    matmul(rec, x, &l.weight, Some(&l.bias), opts)
}
