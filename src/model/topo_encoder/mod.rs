//! NavAgent's topology-map encoder (paper, global scale): node features of the growing map →
//! layer 1, y_i = ReLU(W1 x_i + b1 + Σ_j A_ij W2 x_j) → layer 2, ReLU(D^-1/2 (A+I) D^-1/2 H W + b)
//! → mean pool P → cross-attention with the current view's image regions → MLP projector into
//! `prefix_tokens` LLM embeddings.
//!
//! One deviation, on purpose: M = P·Wq + softmax(P Wq (O Wk)ᵀ/√d) O Wv. The paper has no
//! P·Wq residual, but without panoramas O is a single learned token, the softmax is 1 and M
//! would not depend on the map at all; the residual keeps the map's information.
//!
//! Many episodes run at once: their graphs are stacked block-diagonally into one CSR matrix,
//! so a batch costs the same dispatches as one map.
use std::collections::BTreeMap;
use std::path::Path;

use crate::gpu::kernels::attention::{attention, seq_info, AttentionOptions};
use crate::gpu::kernels::elementwise::add;
use crate::gpu::kernels::gcn::{first_layer, gcn_layer, Adjacency, GcnOptions};
use crate::gpu::kernels::matmul::{matmul, MatmulOptions};
use crate::gpu::kernels::Activation;
use crate::gpu::{Gpu, Recorder, Tensor};
use crate::model::error::{ModelError, ModelResult};
use crate::model::named_weights;
use crate::rng::SplitMix64;

#[derive(Clone, Debug, PartialEq)]
pub struct TopoEncoderConfig {
    /// Per-node input features (nav::topology_map::FEATURE_DIM = 9).
    pub node_features: usize,
    /// Width of both GCN layers.
    pub hidden: usize,
    /// Width of one image region feature (EfficientNet-Lite0's last map: 1280).
    pub image_dim: usize,
    /// Width of the cross-attention (one head).
    pub attn_dim: usize,
    pub projector_hidden: usize,
    /// k: how many LLM prefix tokens the map becomes.
    pub prefix_tokens: usize,
    /// The LLM's embedding width (SmolLM2-135M: 576).
    pub llm_hidden: usize,
}

impl TopoEncoderConfig {
    pub fn for_llm(llm_hidden: usize) -> Self {
        Self {
            node_features: 9,
            hidden: 64,
            image_dim: 1280,
            attn_dim: 64,
            projector_hidden: 256,
            prefix_tokens: 2,
            llm_hidden,
        }
    }

    /// Every tensor name with its shape; the safetensors file holds exactly these.
    pub fn tensor_shapes(&self) -> Vec<(&'static str, Vec<usize>)> {
        let c = self;
        vec![
            ("gcn1.w_self", vec![c.node_features, c.hidden]),
            ("gcn1.w_neighbour", vec![c.node_features, c.hidden]),
            ("gcn1.bias", vec![c.hidden]),
            ("gcn2.weight", vec![c.hidden, c.hidden]),
            ("gcn2.bias", vec![c.hidden]),
            ("xattn.w_q", vec![c.hidden, c.attn_dim]),
            ("xattn.w_k", vec![c.image_dim, c.attn_dim]),
            ("xattn.w_v", vec![c.image_dim, c.attn_dim]),
            ("xattn.no_image_token", vec![c.image_dim]),
            ("proj.fc1.weight", vec![c.attn_dim, c.projector_hidden]),
            ("proj.fc1.bias", vec![c.projector_hidden]),
            (
                "proj.fc2.weight",
                vec![c.projector_hidden, c.prefix_tokens * c.llm_hidden],
            ),
            ("proj.fc2.bias", vec![c.prefix_tokens * c.llm_hidden]),
        ]
    }

    fn to_metadata(&self) -> std::collections::HashMap<String, String> {
        let c = self;
        [
            ("node_features", c.node_features),
            ("hidden", c.hidden),
            ("image_dim", c.image_dim),
            ("attn_dim", c.attn_dim),
            ("projector_hidden", c.projector_hidden),
            ("prefix_tokens", c.prefix_tokens),
            ("llm_hidden", c.llm_hidden),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v.to_string()))
        .collect()
    }
}

/// Host copies of the weights, row-major f32, named as in [`TopoEncoderConfig::tensor_shapes`].
pub use crate::model::named_weights::HostWeights;

/// One episode's map for a forward pass.
pub struct MapInput<'a> {
    /// [nodes, node_features], row-major.
    pub features: &'a [f32],
    /// Symmetric adjacency as CSR over the map's nodes (no self loops).
    pub row_ptr: &'a [u32],
    pub col: &'a [u32],
    /// Image regions of the current view, [regions, image_dim]; None without panoramas.
    pub regions: Option<&'a [f32]>,
}

pub struct TopoEncoder {
    pub config: TopoEncoderConfig,
    weights: BTreeMap<String, Tensor>,
}

impl TopoEncoder {
    /// Fresh weights (Xavier-uniform, biases zero). The projector's last layer is zero, so an
    /// untrained map adds nothing to the LLM's input.
    pub fn init_host(config: &TopoEncoderConfig, seed: u64) -> HostWeights {
        let mut rng = SplitMix64::new(seed);
        config
            .tensor_shapes()
            .into_iter()
            .map(|(name, shape)| {
                let n: usize = shape.iter().product();
                let zero = shape.len() == 1 || name.starts_with("proj.fc2");
                let values = if name == "xattn.no_image_token" {
                    (0..n).map(|_| rng.uniform(-1.0, 1.0) as f32).collect()
                } else if zero {
                    vec![0.0; n]
                } else {
                    let bound = (6.0 / (shape[0] + shape[1]) as f64).sqrt();
                    (0..n).map(|_| rng.uniform(-bound, bound) as f32).collect()
                };
                (name.to_string(), values)
            })
            .collect()
    }

    pub fn from_host(
        gpu: &Gpu,
        config: TopoEncoderConfig,
        host: &HostWeights,
    ) -> ModelResult<Self> {
        let source = Path::new("topology encoder weights");
        let weights = named_weights::upload(gpu, &config.tensor_shapes(), host, source)?;
        Ok(Self { config, weights })
    }

    pub fn init(gpu: &Gpu, config: TopoEncoderConfig, seed: u64) -> ModelResult<Self> {
        let host = Self::init_host(&config, seed);
        Self::from_host(gpu, config, &host)
    }

    /// Load a safetensors file; each tensor must match `config` (names and shapes).
    pub fn load(gpu: &Gpu, config: TopoEncoderConfig, path: &Path) -> ModelResult<Self> {
        let host = named_weights::read(path, &config.tensor_shapes())?;
        Self::from_host(gpu, config, &host)
    }

    /// Write the weights (read back from the device) with the config as metadata.
    pub fn save(&self, gpu: &Gpu, path: &Path) -> ModelResult<()> {
        named_weights::save(gpu, &self.weights, self.config.to_metadata(), path)
    }

    fn w(&self, name: &str) -> &Tensor {
        &self.weights[name]
    }

    /// Prefix embeddings for a batch of maps: f32 [batch, prefix_tokens, llm_hidden].
    pub fn forward(&self, rec: &mut Recorder, maps: &[MapInput]) -> ModelResult<Tensor> {
        let c = &self.config;
        let gpu = rec.gpu();
        if maps.is_empty() {
            return Err(ModelError::Invalid("topology encoder: empty batch".into()));
        }
        // Stack the graphs block-diagonally.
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
        let x = Tensor::from_f32(gpu, &[total, c.node_features], &features)?;
        let row_ptr_t = Tensor::from_u32(gpu, &[total + 1], &row_ptr)?;
        let col_t = Tensor::from_u32(
            gpu,
            &[col.len().max(1)],
            if col.is_empty() { &[u32::MAX] } else { &col },
        )?;
        let adj = Adjacency::Csr {
            row_ptr: &row_ptr_t,
            col_idx: &col_t,
            values: None,
        };

        let relu = GcnOptions {
            activation: Activation::Relu,
            ..Default::default()
        };
        let h1 = first_layer(
            rec,
            &adj,
            &x,
            self.w("gcn1.w_self"),
            self.w("gcn1.w_neighbour"),
            Some(self.w("gcn1.bias")),
            relu,
        )?;
        let h2 = gcn_layer(
            rec,
            &adj,
            &h1,
            self.w("gcn2.weight"),
            Some(self.w("gcn2.bias")),
            GcnOptions {
                add_self_loops: true,
                ..relu
            },
        )?;

        // Mean pool per map as one product with the segment-averaging matrix S [batch, total].
        let batch = maps.len();
        let mut seg = vec![0f32; batch * total];
        for b in 0..batch {
            let (lo, hi) = (offsets[b], offsets[b + 1]);
            for i in lo..hi {
                seg[b * total + i] = 1.0 / (hi - lo) as f32;
            }
        }
        let seg = Tensor::from_f32(gpu, &[batch, total], &seg)?;
        let plain = MatmulOptions::default();
        let pooled = matmul(rec, &seg, &h2, None, plain)?;
        let q = matmul(rec, &pooled, self.w("xattn.w_q"), None, plain)?;

        // Image regions, padded to the longest; a map without images attends to the learned token.
        let max_regions = maps
            .iter()
            .map(|m| m.regions.map_or(1, |r| r.len() / c.image_dim))
            .max()
            .unwrap_or(1)
            .max(1);
        let token = self.w("xattn.no_image_token");
        let mut kv_lens = Vec::with_capacity(batch);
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
                _ => kv_lens.push(0),
            }
        }
        let regions_t = Tensor::from_f32(gpu, &[batch * max_regions, c.image_dim], &regions)?;
        let k = matmul(rec, &regions_t, self.w("xattn.w_k"), None, plain)?;
        let v = matmul(rec, &regions_t, self.w("xattn.w_v"), None, plain)?;
        // Maps without images use the learned token's key/value in slot 0.
        let token_row = token.reshape(&[1, c.image_dim])?;
        let token_k = matmul(rec, &token_row, self.w("xattn.w_k"), None, plain)?;
        let token_v = matmul(rec, &token_row, self.w("xattn.w_v"), None, plain)?;
        let row_bytes = (c.attn_dim * 4) as u64;
        for (b, len) in kv_lens.iter_mut().enumerate() {
            if *len == 0 {
                let dst = (b * max_regions) as u64 * row_bytes;
                rec.copy(&token_k, 0, &k, dst, row_bytes);
                rec.copy(&token_v, 0, &v, dst, row_bytes);
                *len = 1;
            }
        }
        let seq = seq_info(gpu, &kv_lens, &vec![0; batch])?;
        let q4 = q.reshape(&[batch, 1, 1, c.attn_dim])?;
        let k4 = k.reshape(&[batch, max_regions, 1, c.attn_dim])?;
        let v4 = v.reshape(&[batch, max_regions, 1, c.attn_dim])?;
        let attended = attention(rec, &q4, &k4, &v4, Some(&seq), AttentionOptions::default())?;
        let m = add(rec, &q, &attended.reshape(&[batch, c.attn_dim])?)?;

        let hidden = matmul(
            rec,
            &m,
            self.w("proj.fc1.weight"),
            Some(self.w("proj.fc1.bias")),
            MatmulOptions {
                activation: Activation::GeluErf,
                ..plain
            },
        )?;
        let out = matmul(
            rec,
            &hidden,
            self.w("proj.fc2.weight"),
            Some(self.w("proj.fc2.bias")),
            plain,
        )?;
        Ok(out.reshape(&[batch, c.prefix_tokens, c.llm_hidden])?)
    }
}
