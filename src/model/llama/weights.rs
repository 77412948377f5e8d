//! Device weights of a LLaMA: read from GGUF (quantized tensors stay quantized) or from a
//! Hugging Face safetensors checkpoint (f32/f16/bf16, held as f32), with PEFT LoRA adapters.
use std::borrow::Cow;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use super::config::LlamaConfig;
use crate::gpu::kernels::qmatmul::interleave_rows;
use crate::gpu::kernels::rope::RopeLayout;
use crate::gpu::{Gpu, Tensor};
use crate::model::error::{io_err, ModelError, ModelResult};
use crate::model::loaders::gguf::{dequantize_ggml, GgmlType, GgufFile};
use crate::model::loaders::safetensors::SafetensorsFiles;

/// The seven projections of a block, by their Hugging Face / PEFT module names.
pub const MODULES: [&str; 7] = [
    "q_proj",
    "k_proj",
    "v_proj",
    "o_proj",
    "gate_proj",
    "up_proj",
    "down_proj",
];

/// One named weight as the file holds it, rows `[out, in]` row-major.
pub(crate) enum Raw<'a> {
    F32 {
        shape: Vec<usize>,
        data: Vec<f32>,
    },
    Ggml {
        shape: Vec<usize>,
        ty: GgmlType,
        bytes: Cow<'a, [u8]>,
    },
}

impl Raw<'_> {
    pub fn shape(&self) -> &[usize] {
        match self {
            Raw::F32 { shape, .. } | Raw::Ggml { shape, .. } => shape,
        }
    }
    pub fn to_f32(&self) -> Vec<f32> {
        match self {
            Raw::F32 { data, .. } => data.clone(),
            Raw::Ggml { ty, bytes, .. } => dequantize_ggml(*ty, bytes),
        }
    }
    fn row_bytes(&self) -> usize {
        let s = self.shape();
        let numel: usize = s.iter().product();
        match self {
            Raw::F32 { .. } => s[s.len() - 1] * 4,
            Raw::Ggml { bytes, .. } => bytes.len() / (numel / s[s.len() - 1]),
        }
    }
    fn bytes(&self) -> Vec<u8> {
        match self {
            Raw::F32 { data, .. } => bytemuck::cast_slice(data).to_vec(),
            Raw::Ggml { bytes, .. } => bytes.to_vec(),
        }
    }
    fn with_bytes(&self, shape: Vec<usize>, bytes: &[u8]) -> Raw<'static> {
        match self {
            Raw::F32 { .. } => Raw::F32 {
                shape,
                data: bytemuck::pod_collect_to_vec(bytes),
            },
            Raw::Ggml { ty, .. } => Raw::Ggml {
                shape,
                ty: *ty,
                bytes: Cow::Owned(bytes.to_vec()),
            },
        }
    }

    /// Upload a weight matrix: quantized blocks as they are, f16 as f16, everything else as
    /// f32 (read-only from then on, see `Tensor::into_weight`).
    pub fn upload(&self, gpu: &Gpu) -> ModelResult<Tensor> {
        let tensor = match self {
            Raw::F32 { shape, data } => Tensor::from_f32(gpu, shape, data)?,
            Raw::Ggml { shape, ty, bytes } => match ty.device_dtype() {
                Some(dt) => Tensor::from_ggml_blocks(gpu, shape, dt, bytes)?,
                None if *ty == GgmlType::F16 => {
                    let h: Vec<half::f16> = bytes
                        .chunks_exact(2)
                        .map(|c| half::f16::from_le_bytes([c[0], c[1]]))
                        .collect();
                    Tensor::from_f16(gpu, shape, &h)?
                }
                None => Tensor::from_f32(gpu, shape, &dequantize_ggml(*ty, bytes))?,
            },
        };
        Ok(tensor.into_weight(gpu))
    }
}

/// Rows of `gate` then `up` interleaved (gate_0, up_0, ..) for the fused SwiGLU matmul.
pub(crate) fn interleave(gate: &Raw, up: &Raw) -> Raw<'static> {
    let mut shape = gate.shape().to_vec();
    shape[0] *= 2;
    let bytes = interleave_rows(&gate.bytes(), &up.bytes(), gate.row_bytes());
    gate.with_bytes(shape, &bytes)
}

/// Rows of several weights of one format stacked (q, k, v into one QKV weight).
pub(crate) fn concat_rows(parts: &[&Raw]) -> Raw<'static> {
    let mut shape = parts[0].shape().to_vec();
    shape[0] = parts.iter().map(|p| p.shape()[0]).sum();
    let bytes: Vec<u8> = parts.iter().flat_map(|p| p.bytes()).collect();
    parts[0].with_bytes(shape, &bytes)
}

/// The parts as they are when they share a format, else all as f32.
pub(crate) fn same_format<'a>(parts: Vec<Raw<'a>>) -> Vec<Raw<'a>> {
    let key = |r: &Raw| match r {
        Raw::F32 { .. } => None,
        Raw::Ggml { ty, .. } => Some(*ty),
    };
    if parts.iter().all(|p| key(p) == key(&parts[0])) {
        return parts;
    }
    parts
        .into_iter()
        .map(|p| Raw::F32 {
            shape: p.shape().to_vec(),
            data: p.to_f32(),
        })
        .collect()
}

/// Where the weights come from.
pub(crate) enum Source {
    Gguf(GgufFile),
    Hf(SafetensorsFiles),
}

impl Source {
    pub fn path(&self) -> PathBuf {
        match self {
            Source::Gguf(f) => f.path.clone(),
            Source::Hf(s) => s.source.clone(),
        }
    }

    /// The tensor of a block (`layer` Some) or of the model, by its HF module name, with
    /// its shape checked against `want` (`[out, in]`, or `[d]` for norms).
    pub fn get(&self, layer: Option<usize>, module: &str, want: &[usize]) -> ModelResult<Raw<'_>> {
        let raw = match self {
            Source::Gguf(f) => {
                let gg = match module {
                    "q_proj" => "attn_q",
                    "k_proj" => "attn_k",
                    "v_proj" => "attn_v",
                    "o_proj" => "attn_output",
                    "gate_proj" => "ffn_gate",
                    "up_proj" => "ffn_up",
                    "down_proj" => "ffn_down",
                    "input_layernorm" => "attn_norm",
                    "post_attention_layernorm" => "ffn_norm",
                    "embed_tokens" => "token_embd",
                    "norm" => "output_norm",
                    "lm_head" => "output",
                    other => other,
                };
                let name = match layer {
                    Some(i) => format!("blk.{i}.{gg}.weight"),
                    None => format!("{gg}.weight"),
                };
                let info = f.tensor_info(&name)?;
                Raw::Ggml {
                    shape: info.shape(),
                    ty: info.ggml_type,
                    bytes: Cow::Borrowed(f.tensor_bytes(info)),
                }
            }
            Source::Hf(s) => {
                let name = match (layer, module) {
                    (Some(i), "q_proj" | "k_proj" | "v_proj" | "o_proj") => {
                        format!("model.layers.{i}.self_attn.{module}.weight")
                    }
                    (Some(i), "gate_proj" | "up_proj" | "down_proj") => {
                        format!("model.layers.{i}.mlp.{module}.weight")
                    }
                    (Some(i), m) => format!("model.layers.{i}.{m}.weight"),
                    (None, "lm_head") => "lm_head.weight".to_string(),
                    (None, m) => format!("model.{m}.weight"),
                };
                let t = s.get(&name)?;
                Raw::F32 {
                    shape: t.shape.clone(),
                    data: t.data.clone(),
                }
            }
        };
        if raw.shape() != want {
            return Err(ModelError::ShapeMismatch {
                path: self.path(),
                tensor: format!(
                    "{module} of {}",
                    layer.map_or("the model".to_string(), |i| format!("layer {i}"))
                ),
                got: raw.shape().to_vec(),
                want: want.to_vec(),
            });
        }
        Ok(raw)
    }
}

/// Shape `[out, in]` of each module.
pub fn module_shape(c: &LlamaConfig, module: &str) -> [usize; 2] {
    match module {
        "q_proj" => [c.q_dim(), c.hidden],
        "k_proj" | "v_proj" => [c.kv_dim(), c.hidden],
        "o_proj" => [c.hidden, c.q_dim()],
        "gate_proj" | "up_proj" => [c.intermediate, c.hidden],
        "down_proj" => [c.hidden, c.intermediate],
        other => panic!("module_shape: unknown module {other}"),
    }
}

/// For a GGUF-ordered q/k projection: the Hugging Face row of each engine row.
pub fn hf_row(engine_row: usize, head_dim: usize) -> usize {
    let (h, r) = (engine_row / head_dim, engine_row % head_dim);
    h * head_dim + (r % 2) * (head_dim / 2) + r / 2
}

/// Whether B's rows of `module` are stored permuted on the engine (q and k of a GGUF model).
pub fn lora_rows_permuted(c: &LlamaConfig, module: &str) -> bool {
    c.rope_layout == RopeLayout::Interleaved && matches!(module, "q_proj" | "k_proj")
}

/// B [out, r] rows moved from engine order to Hugging Face order (`to_hf`) or back.
pub fn reorder_lora_rows(b: &[f32], r: usize, head_dim: usize, to_hf: bool) -> Vec<f32> {
    let mut out = vec![0.0; b.len()];
    for e in 0..b.len() / r {
        let h = hf_row(e, head_dim);
        let (src, dst) = if to_hf { (e, h) } else { (h, e) };
        out[dst * r..(dst + 1) * r].copy_from_slice(&b[src * r..(src + 1) * r]);
    }
    out
}

/// A PEFT LoRA adapter on the host: `A [r, in]`, `B [out, r]` per (layer, module).
pub struct LoraAdapterFile {
    pub r: usize,
    pub alpha: f32,
    pub target_modules: Vec<String>,
    pub weights: BTreeMap<(usize, String), (Vec<f32>, Vec<f32>)>,
}

impl LoraAdapterFile {
    /// `dir` holds adapter_config.json and adapter_model.safetensors (PEFT's layout).
    pub fn open(dir: &Path, c: &LlamaConfig) -> ModelResult<LoraAdapterFile> {
        let cfg_path = dir.join("adapter_config.json");
        let text = std::fs::read_to_string(&cfg_path).map_err(io_err(&cfg_path))?;
        let json: serde_json::Value =
            serde_json::from_str(&text).map_err(|e| ModelError::Format {
                path: cfg_path.clone(),
                format: "adapter_config.json",
                message: e.to_string(),
            })?;
        let meta = |key: &str| ModelError::Metadata {
            path: cfg_path.clone(),
            key: key.into(),
            message: "absent or of the wrong type".into(),
        };
        let r = json["r"].as_u64().ok_or_else(|| meta("r"))? as usize;
        // Rank 0 adapts nothing and its scale alpha / r divides by zero.
        if r == 0 {
            return Err(ModelError::Metadata {
                path: cfg_path.clone(),
                key: "r".into(),
                message: "the rank is 0; a LoRA adapter needs r at least 1 (PEFT's default is 8)"
                    .into(),
            });
        }
        let alpha = json["lora_alpha"]
            .as_f64()
            .ok_or_else(|| meta("lora_alpha"))? as f32;
        let target_modules: Vec<String> = json["target_modules"]
            .as_array()
            .ok_or_else(|| meta("target_modules"))?
            .iter()
            .filter_map(|v| v.as_str().map(str::to_string))
            .collect();
        if target_modules.is_empty() {
            return Err(ModelError::Metadata {
                path: cfg_path.clone(),
                key: "target_modules".into(),
                message: format!("the list names no module; use some of {MODULES:?}"),
            });
        }
        for m in &target_modules {
            if !MODULES.contains(&m.as_str()) {
                return Err(ModelError::Metadata {
                    path: cfg_path.clone(),
                    key: "target_modules".into(),
                    message: format!("module {m:?} is not one of {MODULES:?}"),
                });
            }
        }
        let st = SafetensorsFiles::open(dir.join("adapter_model.safetensors"))?;
        // PEFT's layers_to_transform (an index or a list) limits the adapted layers.
        let layers: Vec<usize> = match &json["layers_to_transform"] {
            serde_json::Value::Null => (0..c.n_layers).collect(),
            serde_json::Value::Number(n) => n.as_u64().map(|v| v as usize).into_iter().collect(),
            serde_json::Value::Array(a) => a
                .iter()
                .map(|v| v.as_u64().map(|v| v as usize))
                .collect::<Option<Vec<usize>>>()
                .ok_or_else(|| meta("layers_to_transform"))?,
            _ => return Err(meta("layers_to_transform")),
        };
        if let Some(&bad) = layers.iter().find(|&&l| l >= c.n_layers) {
            return Err(ModelError::Metadata {
                path: cfg_path.clone(),
                key: "layers_to_transform".into(),
                message: format!("layer {bad} is past the model's {} layers", c.n_layers),
            });
        }
        let mut weights = BTreeMap::new();
        for layer in layers {
            for m in &target_modules {
                let part = if matches!(m.as_str(), "gate_proj" | "up_proj" | "down_proj") {
                    "mlp"
                } else {
                    "self_attn"
                };
                let base = format!("base_model.model.model.layers.{layer}.{part}.{m}");
                let [out, inp] = module_shape(c, m);
                let a = st.get_shaped(&format!("{base}.lora_A.weight"), &[r, inp])?;
                let b = st.get_shaped(&format!("{base}.lora_B.weight"), &[out, r])?;
                // PEFT files are in the Hugging Face row order; a GGUF model's q/k are not.
                let b = if lora_rows_permuted(c, m) {
                    reorder_lora_rows(&b.data, r, c.head_dim, false)
                } else {
                    b.data.clone()
                };
                weights.insert((layer, m.clone()), (a.data.clone(), b));
            }
        }
        Ok(LoraAdapterFile {
            r,
            alpha,
            target_modules,
            weights,
        })
    }

    pub fn scale(&self) -> f32 {
        self.alpha / self.r as f32
    }
}

/// One projection of a fused weight: its adapter `(A [r, in], B [out, r])` if it has one, and
/// its output size.
pub type StackedPart<'a> = (Option<(&'a [f32], &'a [f32])>, usize);

/// An unmerged adapter of one projection on the device: delta = (x·Aᵀ)·Bᵀ with the scale
/// alpha/r folded into B. For the fused gate/up weight, A stacks both adapters' A and B is
/// block-diagonal with rows interleaved like the weight's.
pub struct DeviceLora {
    pub a: Tensor,
    pub b: Tensor,
}

impl DeviceLora {
    pub fn upload(
        gpu: &Gpu,
        a: &[f32],
        b: &[f32],
        r: usize,
        n_in: usize,
        n_out: usize,
        scale: f32,
    ) -> ModelResult<DeviceLora> {
        let bs: Vec<f32> = b.iter().map(|v| v * scale).collect();
        Ok(DeviceLora {
            a: Tensor::from_f32(gpu, &[r, n_in], a)?,
            b: Tensor::from_f32(gpu, &[n_out, r], &bs)?,
        })
    }

    /// Several adapters of projections that share one fused weight, as one: A stacks the
    /// parts' A (zeros for a part without adapter) and B is block-diagonal, part `p`'s output
    /// `i` landing on the fused row `row(p, i)` (concatenated for QKV, interleaved for gate/up).
    pub fn upload_stacked(
        gpu: &Gpu,
        parts: &[StackedPart],
        r: usize,
        n_in: usize,
        row: impl Fn(usize, usize) -> usize,
        scale: f32,
    ) -> ModelResult<DeviceLora> {
        let np = parts.len();
        let n_out: usize = parts.iter().map(|(_, o)| o).sum();
        let mut a = vec![0.0f32; np * r * n_in];
        let mut b = vec![0.0f32; n_out * np * r];
        for (p, (ad, out)) in parts.iter().enumerate() {
            if let Some((pa, pb)) = ad {
                a[p * r * n_in..(p + 1) * r * n_in].copy_from_slice(pa);
                for i in 0..*out {
                    let fr = row(p, i);
                    for t in 0..r {
                        b[fr * np * r + p * r + t] = pb[i * r + t] * scale;
                    }
                }
            }
        }
        Ok(DeviceLora {
            a: Tensor::from_f32(gpu, &[np * r, n_in], &a)?,
            b: Tensor::from_f32(gpu, &[n_out, np * r], &b)?,
        })
    }
}

/// Fold `delta = (alpha / r) · Bᵀ·Aᵀ` into a host weight `[out, in]`.
pub(crate) fn merge_into(
    w: &mut [f32],
    a: &[f32],
    b: &[f32],
    r: usize,
    n_in: usize,
    n_out: usize,
    alpha: f32,
) {
    crate::gpu::kernels::lora::merge_lora_host(
        w,
        a,
        b,
        n_in,
        n_out,
        r,
        crate::gpu::kernels::lora::LoraLayout::Peft,
        alpha,
        true,
    );
}

#[cfg(test)]
mod lora_row_order_tests {
    use super::*;

    #[test]
    fn gguf_row_order_round_trips_and_matches_llama_cpp_permute() {
        // llama.cpp's converter: w.reshape(n_head, 2, hd/2, ..).swapaxes(1, 2), so engine row
        // (h, 2i + j) holds HF row (h, j·hd/2 + i).
        let hd = 8;
        assert_eq!(hf_row(0, hd), 0);
        assert_eq!(hf_row(1, hd), 4);
        assert_eq!(hf_row(2, hd), 1);
        assert_eq!(hf_row(9, hd), 12);
        let b: Vec<f32> = (0..16 * 2).map(|v| v as f32).collect();
        let there = reorder_lora_rows(&b, 2, hd, true);
        assert_ne!(there, b);
        assert_eq!(reorder_lora_rows(&there, 2, hd, false), b);
    }
}
