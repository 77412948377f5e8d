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

mod stacked;
pub mod training;

use crate::gpu::kernels::attention::{attention, attention_with_lse, AttentionOptions};
use crate::gpu::kernels::elementwise::{activation, add};
use crate::gpu::kernels::gcn::{first_layer, gcn_layer, GcnOptions};
use crate::gpu::kernels::matmul::{matmul, MatmulOptions};
use crate::gpu::kernels::Activation;
use crate::gpu::{Gpu, Recorder, Tensor};
use crate::model::error::ModelResult;
use crate::model::named_weights;
use crate::rng::SplitMix64;
use stacked::Stacked;
use training::Activations;

/// The projector's hidden activation (fused into fc1 at inference).
const PROJECTOR_ACTIVATION: Activation = Activation::GeluErf;

fn gcn1_options() -> GcnOptions {
    GcnOptions {
        activation: Activation::Relu,
        ..Default::default()
    }
}

fn gcn2_options() -> GcnOptions {
    GcnOptions {
        add_self_loops: true,
        ..gcn1_options()
    }
}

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
        let stacked = Stacked::new(rec.gpu(), &self.config, maps)?;
        Ok(self.record(rec, &stacked, false)?.0)
    }

    /// The forward on stacked maps; with `keep` it also returns what the backward reads (and
    /// runs the projector's activation as its own dispatch, so its input is kept).
    fn record(
        &self,
        rec: &mut Recorder,
        s: &Stacked,
        keep: bool,
    ) -> ModelResult<(Tensor, Option<Activations>)> {
        let c = &self.config;
        let batch = s.batch;
        let adj = s.adjacency();
        let h1 = first_layer(
            rec,
            &adj,
            &s.x,
            self.w("gcn1.w_self"),
            self.w("gcn1.w_neighbour"),
            Some(self.w("gcn1.bias")),
            gcn1_options(),
        )?;
        let h2 = gcn_layer(
            rec,
            &adj,
            &h1,
            self.w("gcn2.weight"),
            Some(self.w("gcn2.bias")),
            gcn2_options(),
        )?;
        let plain = MatmulOptions::default();
        let pooled = matmul(rec, &s.seg, &h2, None, plain)?;
        let q = matmul(rec, &pooled, self.w("xattn.w_q"), None, plain)?;
        let k = matmul(rec, &s.regions, self.w("xattn.w_k"), None, plain)?;
        let v = matmul(rec, &s.regions, self.w("xattn.w_v"), None, plain)?;
        // Maps without images use the learned token's key/value in slot 0.
        let token_row = self.w("xattn.no_image_token").reshape(&[1, c.image_dim])?;
        let token_k = matmul(rec, &token_row, self.w("xattn.w_k"), None, plain)?;
        let token_v = matmul(rec, &token_row, self.w("xattn.w_v"), None, plain)?;
        let row_bytes = (c.attn_dim * 4) as u64;
        for &slot in &s.token_slots {
            let dst = slot as u64 * row_bytes;
            rec.copy(&token_k, 0, &k, dst, row_bytes);
            rec.copy(&token_v, 0, &v, dst, row_bytes);
        }
        let q4 = q.reshape(&[batch, 1, 1, c.attn_dim])?;
        let k4 = k.reshape(&[batch, s.max_regions, 1, c.attn_dim])?;
        let v4 = v.reshape(&[batch, s.max_regions, 1, c.attn_dim])?;
        let opts = AttentionOptions::default();
        let (attended, lse) = if keep {
            let (o, l) = attention_with_lse(rec, &q4, &k4, &v4, Some(&s.seq), opts)?;
            (o, Some(l))
        } else {
            (attention(rec, &q4, &k4, &v4, Some(&s.seq), opts)?, None)
        };
        let m = add(rec, &q, &attended.reshape(&[batch, c.attn_dim])?)?;
        let fc1 = (self.w("proj.fc1.weight"), Some(self.w("proj.fc1.bias")));
        let (pre1, hidden) = if keep {
            let pre = matmul(rec, &m, fc1.0, fc1.1, plain)?;
            let hidden = activation(rec, &pre, PROJECTOR_ACTIVATION)?;
            (Some(pre), hidden)
        } else {
            let fused = MatmulOptions {
                activation: PROJECTOR_ACTIVATION,
                ..plain
            };
            (None, matmul(rec, &m, fc1.0, fc1.1, fused)?)
        };
        let out = matmul(
            rec,
            &hidden,
            self.w("proj.fc2.weight"),
            Some(self.w("proj.fc2.bias")),
            plain,
        )?;
        let out = out.reshape(&[batch, c.prefix_tokens, c.llm_hidden])?;
        let acts = match (keep, lse, pre1) {
            (true, Some(lse), Some(pre1)) => Some(Activations {
                h1,
                h2,
                pooled,
                q4,
                k4,
                v4,
                attended,
                lse,
                m,
                pre1,
                hidden,
                token_row,
            }),
            _ => None,
        };
        Ok((out, acts))
    }
}
