//! Loading a LLaMA-family model (GGUF or a Hugging Face folder) and its LoRA adapters, and
//! what its caches and context allow.

use super::*;
use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;

use super::weights::{
    concat_rows, interleave, merge_into, module_shape, same_format, DeviceLora, LoraAdapterFile,
    Raw, Source,
};

use crate::gpu::kernels::attention::KvStore;
use crate::gpu::{Gpu, Tensor};
use crate::model::error::{ModelError, ModelResult};
use crate::model::loaders::gguf::GgufFile;
use crate::model::loaders::safetensors::SafetensorsFiles;
use crate::model::tokenizer::TextTokenizer;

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
}

pub(super) fn upload_adapter(
    gpu: &Gpu,
    c: &LlamaConfig,
    ad: &LoraAdapterFile,
) -> ModelResult<Vec<LayerLora>> {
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
