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
pub mod config;
pub mod sampling;
pub mod training;
pub mod weights;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

pub use config::LlamaConfig;
pub use sampling::{log_softmax, Sampler, Sampling};
use weights::{
    concat_rows, interleave, merge_into, module_shape, same_format, DeviceLora, LoraAdapterFile,
    Raw, Source,
};

use crate::gpu::kernels::attention::{attention_packed, seq_info, AttentionOptions, KvStore};
use crate::gpu::kernels::elementwise::add;
use crate::gpu::kernels::matmul::{matmul, MatmulOptions};
use crate::gpu::kernels::norm::rms_norm;
use crate::gpu::kernels::qmatmul::{
    fused_rope_fits, qkv_rope_scatter, qmatmul, QMatmulOptions, QkvRope,
};
use crate::gpu::kernels::rope::RopeLayout;
use crate::gpu::{Gpu, Recorder, Tensor, TexelTensor};
use crate::model::error::{ModelError, ModelResult};
use crate::model::loaders::gguf::{dequantize_ggml, GgmlType, GgufFile};
use crate::model::loaders::safetensors::SafetensorsFiles;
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

/// A step recorded up to some layer: its recorder (not yet submitted), the hidden states, and
/// where each sequence's new rows start.
struct RecordedLayers<'g> {
    rec: Recorder<'g>,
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

impl Llama {
    /// `path`: a `.gguf` file (llama architecture), or a Hugging Face folder with config.json,
    /// model.safetensors (or a sharded index) and optionally tokenizer.json.
    pub fn load(gpu: Arc<Gpu>, path: &Path, opts: &LoadOptions) -> ModelResult<Llama> {
        let (config, source, tokenizer) = if path.is_dir() {
            let config = LlamaConfig::from_hf_json(&path.join("config.json"))?;
            let st = SafetensorsFiles::open(path)?;
            let tj = path.join("tokenizer.json");
            let tok = if tj.exists() {
                Some(TextTokenizer::from_file(
                    &tj,
                    config.bos,
                    config.eos.clone(),
                    false,
                )?)
            } else {
                None
            };
            (config, Source::Hf(st), tok)
        } else {
            let f = GgufFile::open(path)?;
            let config = LlamaConfig::from_gguf(&f)?;
            let tok = TextTokenizer::from_gguf(&f)?;
            (config, Source::Gguf(f), Some(tok))
        };
        let c = &config;
        if opts.merge_lora && opts.adapters.len() != 1 {
            return Err(ModelError::Invalid(format!(
                "--merge-lora folds exactly one adapter into the weights; {} were given",
                opts.adapters.len()
            )));
        }
        let adapter_files: Vec<(String, LoraAdapterFile)> = opts
            .adapters
            .iter()
            .map(|(name, dir)| Ok((name.clone(), LoraAdapterFile::open(dir, c)?)))
            .collect::<ModelResult<_>>()?;
        let merge = if opts.merge_lora {
            adapter_files.first().map(|(_, a)| a)
        } else {
            None
        };

        let embed_raw = source.get(None, "embed_tokens", &[c.vocab, c.hidden])?;
        let lm_head = if c.tie_embeddings {
            embed_raw.upload(&gpu)?
        } else {
            source
                .get(None, "lm_head", &[c.vocab, c.hidden])?
                .upload(&gpu)?
        };
        let embed = match &embed_raw {
            Raw::F32 { data, .. } => HostEmbedding::F32(data.clone()),
            Raw::Ggml { ty, bytes, .. } => HostEmbedding::Ggml {
                ty: *ty,
                row_bytes: bytes.len() / c.vocab,
                bytes: bytes.to_vec(),
            },
        };
        let norm = |layer: Option<usize>, name: &str| -> ModelResult<Tensor> {
            let raw = source.get(layer, name, &[c.hidden])?;
            Ok(Tensor::from_f32(&gpu, &[c.hidden], &raw.to_f32())?.into_weight(&gpu))
        };
        let mut layers = Vec::with_capacity(c.n_layers);
        for l in 0..c.n_layers {
            let proj = |m: &str| -> ModelResult<Raw> {
                let raw = source.get(Some(l), m, &module_shape(c, m))?;
                match merge.and_then(|a| a.weights.get(&(l, m.to_string())).map(|w| (a, w))) {
                    Some((ad, (a, b))) => {
                        let [n_out, n_in] = module_shape(c, m);
                        let mut w = raw.to_f32();
                        merge_into(&mut w, a, b, ad.r, n_in, n_out, ad.alpha);
                        Ok(Raw::F32 {
                            shape: vec![n_out, n_in],
                            data: w,
                        })
                    }
                    None => Ok(raw),
                }
            };
            let gu = same_format(vec![proj("gate_proj")?, proj("up_proj")?]);
            let qkv = same_format(vec![proj("q_proj")?, proj("k_proj")?, proj("v_proj")?]);
            layers.push(Layer {
                attn_norm: norm(Some(l), "input_layernorm")?,
                w_qkv: concat_rows(&[&qkv[0], &qkv[1], &qkv[2]]).upload(&gpu)?,
                wo: proj("o_proj")?.upload(&gpu)?,
                ffn_norm: norm(Some(l), "post_attention_layernorm")?,
                w_gate_up: interleave(&gu[0], &gu[1]).upload(&gpu)?,
                w_down: proj("down_proj")?.upload(&gpu)?,
            });
        }
        let final_norm = norm(None, "norm")?;
        let mut adapters = BTreeMap::new();
        if !opts.merge_lora {
            for (name, ad) in &adapter_files {
                adapters.insert(name.clone(), upload_adapter(&gpu, c, ad)?);
            }
        }
        drop(source);
        Ok(Llama {
            config,
            gpu,
            tokenizer,
            embed,
            layers,
            final_norm,
            lm_head,
            adapters,
        })
    }

    /// Names of the unmerged adapters that can be chosen per request.
    pub fn adapter_names(&self) -> Vec<&str> {
        self.adapters.keys().map(|s| s.as_str()).collect()
    }

    /// The model's context length in tokens (`context_length` / `max_position_embeddings`).
    pub fn context_length(&self) -> usize {
        self.config.max_positions
    }

    /// Refuses `prompt` tokens plus `new_tokens` to come beyond the context, before any work.
    pub fn check_context(&self, prompt: usize, new_tokens: usize) -> ModelResult<()> {
        let ctx = self.context_length();
        if prompt > ctx {
            return Err(ModelError::Invalid(format!(
                "the prompt of {prompt} tokens is longer than the model's context of {ctx} tokens \
                 (context_length / max_position_embeddings); shorten the prompt"
            )));
        }
        if prompt.saturating_add(new_tokens) > ctx {
            return Err(ModelError::Invalid(format!(
                "a prompt of {prompt} tokens + {new_tokens} new tokens exceeds the model's context \
                 of {ctx} tokens (context_length / max_position_embeddings); ask for at most {} \
                 new tokens or shorten the prompt",
                ctx - prompt
            )));
        }
        Ok(())
    }

    /// A cache for `batch` sequences of up to `max_len` tokens each, in texel tensors where
    /// the adapter reads textures faster (CPU adapters, see gpu::texel_tensor), else buffers.
    /// `max_len` may not exceed the context: rows beyond it could never be used.
    pub fn new_cache(&self, batch: usize, max_len: usize) -> ModelResult<LlamaCache> {
        let textures = self.gpu.registry.texture_weights();
        self.new_cache_with_textures(batch, max_len, textures)
    }

    /// [`Llama::new_cache`] with the placement chosen: texel tensors when `textures` (and the
    /// adapter's texture limit holds them), else storage buffers.
    pub fn new_cache_with_textures(
        &self,
        batch: usize,
        max_len: usize,
        textures: bool,
    ) -> ModelResult<LlamaCache> {
        let c = &self.config;
        if max_len > c.max_positions {
            return Err(ModelError::Invalid(format!(
                "a KV cache of {max_len} tokens per sequence is longer than the model's context of \
                 {} tokens (context_length / max_position_embeddings); at most {} can be used",
                c.max_positions, c.max_positions
            )));
        }
        let shape = [batch, max_len, c.n_kv_heads, c.head_dim];
        let mut k = Vec::new();
        let mut v = Vec::new();
        for _ in 0..c.n_layers {
            k.push(KvStore::new(&self.gpu, shape, textures)?);
            v.push(KvStore::new(&self.gpu, shape, textures)?);
        }
        Ok(LlamaCache {
            k,
            v,
            lens: vec![0; batch],
            max_len,
        })
    }

    /// Bytes of weights a decode step reads (every projection and the LM head), for the
    /// bandwidth figure.
    pub fn weight_bytes_per_token(&self) -> u64 {
        let mut n = self.lm_head.buffer().size();
        for l in &self.layers {
            for t in [
                &l.attn_norm,
                &l.w_qkv,
                &l.wo,
                &l.ffn_norm,
                &l.w_gate_up,
                &l.w_down,
            ] {
                n += t.buffer().size();
            }
        }
        n + self.final_norm.buffer().size()
    }

    fn embed_row(&self, id: u32, out: &mut [f32]) -> ModelResult<()> {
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

    /// One step of every sequence of `cache` (`inputs[b]` are sequence b's new tokens, of any
    /// lengths, empty to skip): all dispatches in one Recorder, one submit, one readback of
    /// the logits. Returns per sequence the logits `rows` asks for.
    /// Everything of a step up to the output of layer `layers - 1`: the inputs embedded, the
    /// cache rows written, each layer recorded. None when no sequence has new tokens.
    fn record_layers(
        &self,
        cache: &mut LlamaCache,
        inputs: &[SeqInput],
        adapter: Option<&str>,
        layers: usize,
    ) -> ModelResult<Option<RecordedLayers<'_>>> {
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
        let mut rec = Recorder::new(gpu);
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
                    &mut rec,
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
                    &mut rec,
                    &x,
                    &layer.attn_norm,
                    c.rms_eps,
                    &layer.w_qkv,
                    qkv_lora,
                    false,
                )?;
                qkv_rope_scatter(
                    &mut rec,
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
                &mut rec,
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
                &mut rec,
                &att,
                &layer.wo,
                ll.and_then(|a| a.o.as_ref()),
                Some(&x),
            )?;
            let g = normed_linear(
                &mut rec,
                &x,
                &layer.ffn_norm,
                c.rms_eps,
                &layer.w_gate_up,
                ll.and_then(|a| a.gate_up.as_ref()),
                true,
            )?;
            x = linear(
                &mut rec,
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
        Ok(Some(RecordedLayers {
            rec,
            x,
            n_rows,
            starts,
        }))
    }

    /// Hidden states [T, hidden] of one sequence after its first `layers` layers (no adapter),
    /// through the fused inference path: what a trainer feeds the layers it trains.
    pub fn hidden_states(&self, input: SeqInput, layers: usize) -> ModelResult<Vec<f32>> {
        if layers > self.config.n_layers {
            return Err(ModelError::Invalid(format!(
                "hidden_states: {layers} layers of a {}-layer model",
                self.config.n_layers
            )));
        }
        let mut cache = self.new_cache(1, input.tokens.len().max(1))?;
        let Some(step) = self.record_layers(&mut cache, &[input], None, layers)? else {
            return Ok(Vec::new());
        };
        step.rec.submit();
        Ok(step.x.read_f32(&self.gpu)?)
    }

    pub fn forward(
        &self,
        cache: &mut LlamaCache,
        inputs: &[SeqInput],
        rows: LogitRows,
        adapter: Option<&str>,
    ) -> ModelResult<Vec<Vec<f32>>> {
        let c = &self.config;
        let gpu = &*self.gpu;
        let batch = cache.batch();
        let Some(RecordedLayers {
            mut rec,
            x,
            n_rows,
            starts,
        }) = self.record_layers(cache, inputs, adapter, c.n_layers)?
        else {
            return Ok(vec![Vec::new(); batch]);
        };
        let h = c.hidden;
        // Only the rows whose logits are wanted go through the final norm and LM head.
        let picked: Vec<(usize, usize)> = match rows {
            LogitRows::Last => (0..batch)
                .filter(|&b| n_rows[b] > 0)
                .map(|b| (b, starts[b] + n_rows[b] - 1))
                .collect(),
            LogitRows::All => Vec::new(),
        };
        let xl = match rows {
            LogitRows::All => x,
            LogitRows::Last => {
                let xl = Tensor::empty_activation(gpu, &[picked.len(), h])?;
                for (i, &(_, r)) in picked.iter().enumerate() {
                    rec.copy(
                        &x,
                        (r * h * 4) as u64,
                        &xl,
                        (i * h * 4) as u64,
                        (h * 4) as u64,
                    );
                }
                // Keep the texel copy in step (the LM head reads x from it) or drop it.
                match (x.texels(), xl.texels()) {
                    (Some(src), Some(dst)) if h.is_multiple_of(4) => {
                        for (i, &(_, r)) in picked.iter().enumerate() {
                            TexelTensor::record_copy(
                                &mut rec,
                                src,
                                r * h / 4,
                                dst,
                                i * h / 4,
                                h / 4,
                            )?;
                        }
                        xl
                    }
                    _ => xl.without_texels(),
                }
            }
        };
        let logits = qmatmul(
            &mut rec,
            &xl,
            &self.lm_head,
            QMatmulOptions {
                norm: Some((&self.final_norm, c.rms_eps)),
                ..Default::default()
            },
        )?;
        rec.submit();
        let all = logits.read_f32(gpu)?;
        let v = c.vocab;
        let mut out = vec![Vec::new(); batch];
        match rows {
            LogitRows::Last => {
                for (i, &(b, _)) in picked.iter().enumerate() {
                    out[b] = all[i * v..(i + 1) * v].to_vec();
                }
            }
            LogitRows::All => {
                for b in 0..batch {
                    out[b] = all[starts[b] * v..(starts[b] + n_rows[b]) * v].to_vec();
                }
            }
        }
        Ok(out)
    }

    /// Total log-probability of each candidate continuation after `prompt` (natural log,
    /// f64 log-softmax of the f32 logits). The prompt runs once; the candidates run together
    /// as one batch on copies of its cache.
    pub fn score_candidates(
        &self,
        prompt: &[u32],
        candidates: &[Vec<u32>],
        adapter: Option<&str>,
    ) -> ModelResult<Vec<f64>> {
        if prompt.is_empty() || candidates.iter().any(|c| c.is_empty()) {
            return Err(ModelError::Invalid(
                "score_candidates: the prompt and every candidate need at least one token".into(),
            ));
        }
        let longest = candidates.iter().map(|c| c.len()).max().unwrap_or(0);
        self.check_context(prompt.len(), longest)?;
        let max_len = prompt.len() + longest;
        let mut one = self.new_cache(1, prompt.len())?;
        let first = self.forward(
            &mut one,
            &[SeqInput::tokens(prompt)],
            LogitRows::Last,
            adapter,
        )?;
        let first = log_softmax(&first[0]);
        let mut many = self.new_cache(candidates.len(), max_len)?;
        let mut rec = Recorder::new(&self.gpu);
        for b in 0..candidates.len() {
            many.copy_sequence(&mut rec, &one, 0, b)?;
        }
        rec.submit();
        let inputs: Vec<SeqInput> = candidates.iter().map(|c| SeqInput::tokens(c)).collect();
        let logits = self.forward(&mut many, &inputs, LogitRows::All, adapter)?;
        let v = self.config.vocab;
        Ok(candidates
            .iter()
            .zip(&logits)
            .map(|(cand, lg)| {
                let mut total = first[cand[0] as usize];
                for j in 1..cand.len() {
                    total += log_softmax(&lg[(j - 1) * v..j * v])[cand[j] as usize];
                }
                total
            })
            .collect())
    }

    /// Generate after `prompt` (one sequence).
    pub fn generate(&self, prompt: &[u32], opts: &GenerateOptions) -> ModelResult<Generation> {
        Ok(self.generate_batch(&[prompt.to_vec()], opts)?.remove(0))
    }

    /// Generate after each prompt, all sequences stepping together (one forward per step).
    /// Timings are of the whole batch.
    pub fn generate_batch(
        &self,
        prompts: &[Vec<u32>],
        opts: &GenerateOptions,
    ) -> ModelResult<Vec<Generation>> {
        let batch = prompts.len();
        let longest = prompts.iter().map(|p| p.len()).max().unwrap_or(0);
        // Before any work: the cache is sized by prompt + max_tokens.
        self.check_context(longest, opts.max_tokens)?;
        let max_len = longest + opts.max_tokens;
        let mut cache = self.new_cache(batch, max_len.max(1))?;
        let stop: Vec<u32> = if opts.stop.is_empty() {
            self.config.eos.clone()
        } else {
            opts.stop.clone()
        };
        let mut samplers: Vec<Sampler> = (0..batch)
            .map(|b| {
                Sampler::new(Sampling {
                    seed: opts.sampling.seed.wrapping_add(b as u64),
                    ..opts.sampling
                })
            })
            .collect();
        let adapter = opts.adapter.as_deref();
        let mut outs: Vec<Vec<u32>> = vec![Vec::new(); batch];
        let mut done = vec![opts.max_tokens == 0; batch];
        let t0 = Instant::now();
        let inputs: Vec<SeqInput> = prompts.iter().map(|p| SeqInput::tokens(p)).collect();
        let mut logits = if opts.max_tokens > 0 {
            self.forward(&mut cache, &inputs, LogitRows::Last, adapter)?
        } else {
            vec![Vec::new(); batch]
        };
        let prefill_secs = t0.elapsed().as_secs_f64();
        let t1 = Instant::now();
        let mut steps = 0;
        loop {
            let mut next = vec![Vec::new(); batch];
            for b in 0..batch {
                if done[b] || logits[b].is_empty() {
                    done[b] = true;
                    continue;
                }
                let tok = samplers[b].sample(&logits[b]);
                outs[b].push(tok);
                if stop.contains(&tok) || outs[b].len() >= opts.max_tokens {
                    done[b] = true;
                } else {
                    next[b] = vec![tok];
                }
            }
            if done.iter().all(|&d| d) {
                break;
            }
            let inputs: Vec<SeqInput> = next.iter().map(|n| SeqInput::tokens(n)).collect();
            logits = self.forward(&mut cache, &inputs, LogitRows::Last, adapter)?;
            steps += 1;
        }
        let decode_secs = t1.elapsed().as_secs_f64();
        Ok(outs
            .into_iter()
            .zip(prompts)
            .map(|(tokens, p)| Generation {
                tokens,
                prompt_tokens: p.len(),
                prefill_secs,
                decode_secs,
                decode_steps: steps,
            })
            .collect())
    }
}

/// x·Wᵀ (+ residual), with an unmerged LoRA update (x·Aᵀ)·Bᵀ folded into the addend.
fn linear(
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
fn normed_linear(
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

fn swiglu_linear(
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

fn lora_delta(rec: &mut Recorder, x: &Tensor, l: &DeviceLora) -> ModelResult<Tensor> {
    let bt = MatmulOptions {
        transpose_b: true,
        ..Default::default()
    };
    let u = matmul(rec, x, &l.a, None, bt)?;
    Ok(matmul(rec, &u, &l.b, None, bt)?)
}

fn upload_adapter(gpu: &Gpu, c: &LlamaConfig, ad: &LoraAdapterFile) -> ModelResult<Vec<LayerLora>> {
    let s = ad.scale();
    let mut out = Vec::new();
    for l in 0..c.n_layers {
        let get = |m: &str| ad.weights.get(&(l, m.to_string()));
        let one = |m: &str| -> ModelResult<Option<DeviceLora>> {
            match get(m) {
                None => Ok(None),
                Some((a, b)) => {
                    let [n_out, n_in] = module_shape(c, m);
                    Ok(Some(DeviceLora::upload(gpu, a, b, ad.r, n_in, n_out, s)?))
                }
            }
        };
        let part = |m: &str| {
            (
                get(m).map(|(a, b)| (a.as_slice(), b.as_slice())),
                module_shape(c, m)[0],
            )
        };
        let stacked =
            |ms: &[&str], row: &dyn Fn(usize, usize) -> usize| -> ModelResult<Option<DeviceLora>> {
                if ms.iter().all(|m| get(m).is_none()) {
                    return Ok(None);
                }
                let parts: Vec<_> = ms.iter().map(|m| part(m)).collect();
                Ok(Some(DeviceLora::upload_stacked(
                    gpu, &parts, ad.r, c.hidden, row, s,
                )?))
            };
        let (qd, kvd) = (c.q_dim(), c.kv_dim());
        let qkv = stacked(&["q_proj", "k_proj", "v_proj"], &|p, i| {
            [0, qd, qd + kvd][p] + i
        })?;
        let gate_up = stacked(&["gate_proj", "up_proj"], &|p, i| 2 * i + p)?;
        out.push(LayerLora {
            qkv,
            o: one("o_proj")?,
            gate_up,
            down: one("down_proj")?,
        });
    }
    Ok(out)
}
