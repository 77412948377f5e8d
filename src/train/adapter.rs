//! Trainable LoRA adapters: PEFT's initialisation (A uniform in ±1/√in, the bound of
//! kaiming_uniform with a = √5; B zero, so step 0 is the base model) and PEFT's folder format
//! (`adapter_config.json` + `adapter_model.safetensors`, A [r, in], B [out, r], keys
//! `base_model.model.model.layers.{i}.{self_attn|mlp}.{module}.lora_{A|B}.weight`).
//!
//! GGUF files store q_proj and k_proj rows permuted for the interleaved RoPE layout (llama.cpp's
//! converter). The engine trains in that order; the saved adapter is in the Hugging Face order
//! (B's rows of q and k un-permuted) so PEFT and `transformers` read it as it is.
use std::collections::{BTreeMap, HashMap};
use std::ops::Range;
use std::path::Path;

use crate::gpu::{Gpu, Tensor};
use crate::model::error::{write_err, ModelResult};
use crate::model::llama::training::{LoraPair, LoraSet, Projection};
use crate::model::llama::weights::{lora_rows_permuted, reorder_lora_rows};
use crate::model::llama::LlamaConfig;
use crate::model::named_weights;
use crate::rng::SplitMix64;

/// Which projections of which layers get an adapter, and its size.
#[derive(Clone, Debug, PartialEq)]
pub struct AdapterSpec {
    pub rank: usize,
    pub alpha: f32,
    /// PEFT's `lora_dropout`: each element of an adapter's input dropped with this
    /// probability in training (0 = off).
    pub dropout: f32,
    pub targets: Vec<Projection>,
    pub layers: Range<usize>,
}

impl AdapterSpec {
    /// Refuses a spec the model cannot take, before any work.
    pub fn check(&self, c: &LlamaConfig) -> Result<(), String> {
        if self.targets.is_empty() {
            return Err("no target modules: give --targets, e.g. q,v".into());
        }
        let smallest = self
            .targets
            .iter()
            .map(|p| {
                let (o, i) = p.shape(c);
                o.min(i)
            })
            .min()
            .unwrap_or(0);
        if self.rank == 0 || self.rank > smallest {
            return Err(format!(
                "rank {} is not in 1..={smallest} (the smallest dimension of the targeted projections)",
                self.rank
            ));
        }
        if self.layers.is_empty() || self.layers.end > c.n_layers {
            return Err(format!(
                "layers {:?} are not a non-empty range inside the model's {} layers",
                self.layers, c.n_layers
            ));
        }
        if !(self.alpha.is_finite() && self.alpha > 0.0) {
            return Err(format!("alpha {} must be a positive number", self.alpha));
        }
        if !(0.0..1.0).contains(&self.dropout) {
            return Err(format!(
                "LoRA dropout {} must be in [0, 1) (PEFT's usual values are 0.05 to 0.1)",
                self.dropout
            ));
        }
        Ok(())
    }
}

/// Parses `q,v` or `all` (every linear layer) into projections.
pub fn parse_targets(text: &str) -> Result<Vec<Projection>, String> {
    if text.trim() == "all" {
        return Ok(Projection::ALL.to_vec());
    }
    let mut out = Vec::new();
    for name in text.split(',').map(str::trim).filter(|s| !s.is_empty()) {
        let p = Projection::parse(name).ok_or_else(|| {
            format!("unknown target module {name:?}: use q, k, v, o, gate, up, down (or *_proj), or all")
        })?;
        if !out.contains(&p) {
            out.push(p);
        }
    }
    if out.is_empty() {
        return Err(format!("no target modules in {text:?}"));
    }
    Ok(out)
}

/// Fresh adapters: A ~ U(−1/√in, 1/√in) from `seed`, B = 0.
pub fn init_lora(
    gpu: &Gpu,
    c: &LlamaConfig,
    spec: &AdapterSpec,
    seed: u64,
) -> ModelResult<LoraSet> {
    let mut rng = SplitMix64::new(seed);
    let mut pairs = BTreeMap::new();
    for l in spec.layers.clone() {
        for &p in &spec.targets {
            let (out, inp) = p.shape(c);
            let bound = 1.0 / (inp as f64).sqrt();
            let a: Vec<f32> = (0..spec.rank * inp)
                .map(|_| rng.uniform(-bound, bound) as f32)
                .collect();
            pairs.insert(
                (l, p),
                LoraPair {
                    a: Tensor::from_f32(gpu, &[spec.rank, inp], &a)?,
                    b: Tensor::from_f32(gpu, &[out, spec.rank], &vec![0.0; out * spec.rank])?,
                },
            );
        }
    }
    Ok(LoraSet {
        rank: spec.rank,
        alpha: spec.alpha,
        dropout: spec.dropout,
        pairs,
    })
}

/// A set of the same keys and shapes filled with zeros (gradients, Adam moments).
pub fn zeros_like(gpu: &Gpu, set: &LoraSet) -> ModelResult<LoraSet> {
    let zero = |t: &Tensor| Tensor::from_f32(gpu, t.shape(), &vec![0.0; t.numel()]);
    let mut pairs = BTreeMap::new();
    for (k, p) in &set.pairs {
        pairs.insert(
            *k,
            LoraPair {
                a: zero(&p.a)?,
                b: zero(&p.b)?,
            },
        );
    }
    Ok(LoraSet {
        rank: set.rank,
        alpha: set.alpha,
        dropout: set.dropout,
        pairs,
    })
}

/// PEFT's key of A (`which` = "A") or B of one adapter.
pub fn peft_key(layer: usize, p: Projection, which: &str) -> String {
    format!(
        "base_model.model.model.layers.{layer}.{}.{}.lora_{which}.weight",
        p.peft_part(),
        p.peft_name()
    )
}

/// Write `set` as a PEFT adapter folder `dir` (replaced whole: written beside it, then renamed).
pub fn save_peft(
    gpu: &Gpu,
    c: &LlamaConfig,
    set: &LoraSet,
    dir: &Path,
    base_model: &str,
) -> ModelResult<()> {
    let tmp = dir.with_extension("partial");
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(write_err(&tmp))?;
    }
    std::fs::create_dir_all(&tmp).map_err(write_err(&tmp))?;
    let mut tensors = BTreeMap::new();
    let mut targets: Vec<&str> = Vec::new();
    for (&(l, p), pair) in &set.pairs {
        let b = if lora_rows_permuted(c, p.peft_name()) {
            let host = reorder_lora_rows(&pair.b.read_f32(gpu)?, set.rank, c.head_dim, true);
            Tensor::from_f32(gpu, pair.b.shape(), &host)?
        } else {
            pair.b.clone()
        };
        tensors.insert(peft_key(l, p, "A"), pair.a.clone());
        tensors.insert(peft_key(l, p, "B"), b);
        if !targets.contains(&p.peft_name()) {
            targets.push(p.peft_name());
        }
    }
    targets.sort();
    let layers: Vec<usize> = {
        let mut v: Vec<usize> = set.pairs.keys().map(|k| k.0).collect();
        v.dedup();
        v
    };
    let config = serde_json::json!({
        "peft_type": "LORA",
        "task_type": "CAUSAL_LM",
        "base_model_name_or_path": base_model,
        "r": set.rank,
        "lora_alpha": set.alpha,
        // Through its shortest decimal, so 0.05 is written as 0.05, not as the f32's f64.
        "lora_dropout": set.dropout.to_string().parse::<f64>().unwrap_or(0.0),
        "bias": "none",
        "fan_in_fan_out": false,
        "target_modules": targets,
        "layers_to_transform": layers,
        "inference_mode": true,
    });
    let cfg_path = tmp.join("adapter_config.json");
    std::fs::write(&cfg_path, serde_json::to_string_pretty(&config).unwrap())
        .map_err(write_err(&cfg_path))?;
    named_weights::save(
        gpu,
        &tensors,
        HashMap::from([("format".to_string(), "pt".to_string())]),
        &tmp.join("adapter_model.safetensors"),
    )?;
    if dir.exists() {
        std::fs::remove_dir_all(dir).map_err(write_err(dir))?;
    }
    std::fs::rename(&tmp, dir).map_err(write_err(dir))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn targets_parse_short_and_peft_names() {
        assert_eq!(
            parse_targets("q, v_proj").unwrap(),
            vec![Projection::Q, Projection::V]
        );
        assert_eq!(parse_targets("all").unwrap().len(), 7);
        assert!(parse_targets("q,attn").unwrap_err().contains("attn"));
    }
}
