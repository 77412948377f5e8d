//! A LLaMA-family decoder on the engine's kernels: token embedding (gathered on the host, so
//! prefix embeddings simply replace rows), RMSNorm, RoPE, grouped-query attention over a KV
//! cache, SwiGLU MLP, final norm, (tied) LM head. One [`Llama::forward`] records every dispatch
//! of a step into one Recorder, runs a batch of independent sequences of different lengths
//! (prefill and decode alike, their new rows packed back to back with no padding), and reads
//! back only the logits asked for.
//!
//! A layer is six dispatches (without LoRA): the fused QKV projection with its RMSNorm folded
//! in, `qkv_rope_scatter` (RoPE on q and k, k and v written into the cache), attention (two
//! passes in its split decode path), the output projection plus residual, gate/up/SwiGLU with
//! RMSNorm folded in, and the down projection plus residual. With the interleaved RoPE layout
//! (GGUF models) the scatter is the QKV projection's epilogue ([`QkvRope`]), one dispatch
//! fewer. The final norm is folded into the LM head, which only sees the rows whose logits
//! are read back.
//!
//! Numerics: weights stay in their file format on the device (GGUF Q8_0/Q4_0/Q4_1 blocks,
//! f16, f32) and are expanded to f32 inside `qmatmul`; all arithmetic is f32. Activations are
//! never quantized (llama.cpp quantizes them to 8 bits, which moves logits by 0.2-0.5).
mod blocks;
pub mod config;
mod forward;
mod load;
pub mod sampling;
pub mod training;
pub mod weights;

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Arc;

pub use config::LlamaConfig;
pub use sampling::{log_softmax, Sampler, Sampling};
use weights::DeviceLora;

use crate::gpu::kernels::attention::KvStore;
use crate::gpu::{Gpu, Recorder, Tensor};
use crate::model::error::{ModelError, ModelResult};
use crate::model::loaders::gguf::GgmlType;
use crate::model::tokenizer::TextTokenizer;

/// Layers recorded per submission in `forward`: the device runs the first layers while the
/// host records the rest (recording a SmolLM2 decode step takes 2-3 ms of host time). Every 5
/// of 30 layers gave 3-25 % more decode tokens/s on lavapipe than one submission per step.
const LAYERS_PER_SUBMIT: usize = 5;

/// How to load: LoRA adapters by name (directories in PEFT's layout), merged or not.
#[derive(Clone, Debug, Default)]
pub struct LoadOptions {
    pub adapters: Vec<(String, PathBuf)>,
    /// Fold the (single) adapter into the weights on load (`--merge-lora`); the merged
    /// projections are held as f32.
    pub merge_lora: bool,
}

struct Layer {
    attn_norm: Tensor,
    /// q, k and v rows stacked: one projection, then qkv_rope_scatter.
    w_qkv: Tensor,
    wo: Tensor,
    ffn_norm: Tensor,
    /// gate and up rows interleaved, for qmatmul's fused SwiGLU.
    w_gate_up: Tensor,
    w_down: Tensor,
}

#[derive(Default)]
struct LayerLora {
    qkv: Option<DeviceLora>,
    o: Option<DeviceLora>,
    gate_up: Option<DeviceLora>,
    down: Option<DeviceLora>,
}

/// The token embedding table on the host, in its file format (rows dequantized on demand).
enum HostEmbedding {
    F32(Vec<f32>),
    Ggml {
        ty: GgmlType,
        row_bytes: usize,
        bytes: Vec<u8>,
    },
}

pub struct Llama {
    pub config: LlamaConfig,
    pub gpu: Arc<Gpu>,
    /// Present for GGUF files (built from their metadata) and HF folders with tokenizer.json.
    pub tokenizer: Option<TextTokenizer>,
    embed: HostEmbedding,
    layers: Vec<Layer>,
    final_norm: Tensor,
    lm_head: Tensor,
    adapters: BTreeMap<String, Vec<LayerLora>>,
}

/// Keys and values of `batch` independent sequences per layer, `[batch, max_len, n_kv, hd]`.
pub struct LlamaCache {
    /// Texel tensors on CPU adapters (attention reads them with vector gathers), else buffers.
    k: Vec<KvStore>,
    v: Vec<KvStore>,
    lens: Vec<usize>,
    max_len: usize,
}

impl LlamaCache {
    pub fn batch(&self) -> usize {
        self.lens.len()
    }
    pub fn max_len(&self) -> usize {
        self.max_len
    }
    /// Tokens held per sequence.
    pub fn lens(&self) -> &[usize] {
        &self.lens
    }
    /// Whether the layers live in texel tensors (else storage buffers).
    pub fn in_textures(&self) -> bool {
        self.k.first().is_some_and(|k| k.as_kv().is_texture())
    }
    /// Forget sequence `b` (the slot is reused by the next episode).
    pub fn reset(&mut self, b: usize) {
        self.lens[b] = 0;
    }
    /// Elements of one token row of one layer's K (or V).
    fn row_elements(&self) -> usize {
        let s = self.k[0].as_kv().shape();
        s[2] * s[3]
    }
    /// Record copies of sequence `src`'s rows (of `from`) into sequence `dst` of this cache.
    pub fn copy_sequence(
        &mut self,
        rec: &mut Recorder,
        from: &LlamaCache,
        src: usize,
        dst: usize,
    ) -> ModelResult<()> {
        let n = from.lens[src];
        if n > self.max_len || self.k.len() != from.k.len() {
            return Err(ModelError::Invalid(format!(
                "copy_sequence: {n} rows do not fit a cache of max_len {} (or the layer counts differ)",
                self.max_len
            )));
        }
        let row = self.row_elements();
        let (s, d) = (src * from.max_len * row, dst * self.max_len * row);
        for l in 0..self.k.len() {
            KvStore::record_copy(rec, &from.k[l], s, &self.k[l], d, n * row)?;
            KvStore::record_copy(rec, &from.v[l], s, &self.v[l], d, n * row)?;
        }
        self.lens[dst] = n;
        Ok(())
    }
}

/// Extra input embeddings replacing the rows of `tokens[at..at + n]` (placeholders), with
/// `embeddings` f32 `[n, hidden]`: how the topology-map tokens enter the prompt.
#[derive(Clone, Copy, Debug)]
pub struct Prefix<'a> {
    pub at: usize,
    pub embeddings: &'a [f32],
}

/// The new tokens of one sequence for one step (may be empty: the sequence sits this out).
#[derive(Clone, Copy, Debug, Default)]
pub struct SeqInput<'a> {
    pub tokens: &'a [u32],
    pub prefix: Option<Prefix<'a>>,
}

impl<'a> SeqInput<'a> {
    pub fn tokens(tokens: &'a [u32]) -> Self {
        SeqInput {
            tokens,
            prefix: None,
        }
    }
}

/// A step recorded up to some layer (into the caller's recorder, not yet submitted): the
/// hidden states, and where each sequence's new rows start.
struct RecordedLayers {
    x: Tensor,
    n_rows: Vec<usize>,
    starts: Vec<usize>,
}

/// Which rows' logits a forward pass reads back.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LogitRows {
    /// The last new token of each sequence: `vocab` values (none for an empty input).
    Last,
    /// Every new token: `tokens.len() * vocab` values.
    All,
}

/// A finished generation with its timings.
#[derive(Clone, Debug)]
pub struct Generation {
    pub tokens: Vec<u32>,
    pub prompt_tokens: usize,
    pub prefill_secs: f64,
    pub decode_secs: f64,
    /// Decode steps run (the first token comes from the prefill).
    pub decode_steps: usize,
}

#[derive(Clone, Debug, Default)]
pub struct GenerateOptions {
    pub max_tokens: usize,
    pub sampling: Sampling,
    /// Generation stops after any of these (defaults: the model's eos ids when empty).
    pub stop: Vec<u32>,
    /// LoRA adapter by name (loaded with [`LoadOptions::adapters`]); None = the base model.
    pub adapter: Option<String>,
}
