//! GLIP-style deep fusion of image regions and phrase tokens (NavAgent paper, eqs. 4–10).
//!
//! For one (view, phrase) pair with region features O [N, region_dim] and the phrase's token
//! features B [T, text_dim] (BERT's last hidden state):
//! 1. both sides are projected to the common width `hidden`: O ← O·Wr + br, B ← B·Wt + bt;
//! 2. R rounds of deep fusion, each
//!    Õ = softmax(O Wq (B Wk)ᵀ/√d) B Wv   (regions attend to the phrase's tokens),
//!    B̃ = softmax(B Wq' (O Wk')ᵀ/√d) O Wv' (tokens attend to the regions; own weights),
//!    O ← layer_r(O + Õ), B ← layer_t(B + B̃);
//!    with H heads of width d = hidden / H (H = 1 is exactly the paper's equations).
//!    Each `layer` is a post-norm BERT layer (the paper's BERTLayer on the text side; the same
//!    layer with its own weights stands in for GLIP's DyHead on the image side, which is a
//!    detector head over feature pyramids that a 7x7 grid of cells does not have):
//!    x ← LN1(x + SelfAttn(x)·Wo + bo), x ← LN2(x + GELU(x·W1 + b1)·W2 + b2), LN eps 1e-12;
//! 3. p = mean of the phrase's fused token features, s_i = O_i·p/√hidden,
//!    score = sigmoid(scale · max_i s_i + bias) (the paper's max_i O_i·Bᵀ squashed to [0, 1]).
//!
//! Every (view, phrase) pair is one batch entry of the same dispatches: the whole
//! views × phrases grid costs one forward. Padded token rows are masked out of every key set
//! and out of the pooling, so they never change a real row.
//!
//! Weights: one safetensors file, f32, every matrix stored [in, out] (the product is x·W),
//! the config in the metadata; the names are [`FusionConfig::tensor_shapes`]:
//! `proj.region.{weight,bias}`, `proj.text.{weight,bias}`, then per round r (from 0)
//! `round{r}.region_from_text.{w_q,w_k,w_v}`, `round{r}.text_from_region.{w_q,w_k,w_v}` and
//! `round{r}.{region,text}_layer.` + `attn.{w_q,b_q,w_k,b_k,w_v,b_v,w_o,b_o}`,
//! `ln1.{weight,bias}`, `mlp.{fc1,fc2}.{weight,bias}`, `ln2.{weight,bias}`; last
//! `score.logit_scale` and `score.logit_bias` (one value each).
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use crate::gpu::kernels::attention::{attention, seq_info, AttentionOptions};
use crate::gpu::kernels::elementwise::add;
use crate::gpu::kernels::matmul::{matmul, MatmulOptions};
use crate::gpu::kernels::norm::layer_norm;
use crate::gpu::kernels::pool::{max_pool, mean_pool};
use crate::gpu::kernels::Activation;
use crate::gpu::{Gpu, Recorder, Tensor};
use crate::model::error::{ModelError, ModelResult};
use crate::model::named_weights;
use crate::rng::SplitMix64;

/// LayerNorm epsilon of the fusion layers (BERT's).
pub const LN_EPS: f32 = 1e-12;

#[derive(Clone, Debug, PartialEq)]
pub struct FusionConfig {
    /// Width of one region feature (EfficientNet-Lite0's last map: 1280).
    pub region_dim: usize,
    /// Width of one token feature (all-MiniLM-L6-v2: 384).
    pub text_dim: usize,
    /// Common width of both sides after projection.
    pub hidden: usize,
    /// Attention heads of every attention (1 = the paper's single-head equations).
    pub heads: usize,
    /// Inner width of each layer's MLP.
    pub mlp_hidden: usize,
    /// R: rounds of deep fusion.
    pub rounds: usize,
}

impl Default for FusionConfig {
    /// EfficientNet-Lite0 regions with MiniLM tokens, 256 wide, 4 heads, 2 rounds.
    fn default() -> Self {
        Self {
            region_dim: 1280,
            text_dim: 384,
            hidden: 256,
            heads: 4,
            mlp_hidden: 1024,
            rounds: 2,
        }
    }
}

const LAYER_TENSORS: [&str; 16] = [
    "attn.w_q",
    "attn.b_q",
    "attn.w_k",
    "attn.b_k",
    "attn.w_v",
    "attn.b_v",
    "attn.w_o",
    "attn.b_o",
    "ln1.weight",
    "ln1.bias",
    "mlp.fc1.weight",
    "mlp.fc1.bias",
    "mlp.fc2.weight",
    "mlp.fc2.bias",
    "ln2.weight",
    "ln2.bias",
];

impl FusionConfig {
    fn check(&self) -> ModelResult<()> {
        let c = self;
        if c.hidden == 0 || c.heads == 0 || !c.hidden.is_multiple_of(c.heads) || c.rounds == 0 {
            return Err(ModelError::Invalid(format!(
                "fusion config: hidden {} must be a nonzero multiple of heads {}, rounds {} >= 1",
                c.hidden, c.heads, c.rounds
            )));
        }
        Ok(())
    }

    /// Every tensor name with its shape; the safetensors file holds exactly these.
    pub fn tensor_shapes(&self) -> Vec<(String, Vec<usize>)> {
        let (h, m) = (self.hidden, self.mlp_hidden);
        let mut v: Vec<(String, Vec<usize>)> = vec![
            ("proj.region.weight".into(), vec![self.region_dim, h]),
            ("proj.region.bias".into(), vec![h]),
            ("proj.text.weight".into(), vec![self.text_dim, h]),
            ("proj.text.bias".into(), vec![h]),
        ];
        for r in 0..self.rounds {
            for side in ["region_from_text", "text_from_region"] {
                for w in ["w_q", "w_k", "w_v"] {
                    v.push((format!("round{r}.{side}.{w}"), vec![h, h]));
                }
            }
            for side in ["region_layer", "text_layer"] {
                for t in LAYER_TENSORS {
                    let shape = match t {
                        "mlp.fc1.weight" => vec![h, m],
                        "mlp.fc1.bias" => vec![m],
                        "mlp.fc2.weight" => vec![m, h],
                        _ if t.starts_with("attn.w_") => vec![h, h],
                        _ => vec![h],
                    };
                    v.push((format!("round{r}.{side}.{t}"), shape));
                }
            }
        }
        v.push(("score.logit_scale".into(), vec![1]));
        v.push(("score.logit_bias".into(), vec![1]));
        v
    }

    fn to_metadata(&self) -> HashMap<String, String> {
        let c = self;
        [
            ("region_dim", c.region_dim),
            ("text_dim", c.text_dim),
            ("hidden", c.hidden),
            ("heads", c.heads),
            ("mlp_hidden", c.mlp_hidden),
            ("rounds", c.rounds),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v.to_string()))
        .collect()
    }
}

/// Host copies of the weights, row-major f32, named as in [`FusionConfig::tensor_shapes`].
pub type FusionHostWeights = crate::model::named_weights::HostWeights;

/// One forward's results for a views × phrases grid; pair (v, l) is batch entry v·L + l.
pub struct FusionOutput {
    pub views: usize,
    pub phrases: usize,
    /// Fused region features O^(R), f32 [views·phrases, regions, hidden].
    pub regions: Tensor,
    /// Fused token features B^(R), f32 [views·phrases, longest phrase, hidden] (padding rows
    /// hold values that nothing reads).
    pub tokens: Tensor,
    /// max_i O_i·p/√hidden per pair, [views][phrases].
    pub max_similarity: Vec<Vec<f32>>,
    /// sigmoid(scale · max_similarity + bias), [views][phrases].
    pub scores: Vec<Vec<f32>>,
}

pub struct GlipFusion {
    pub config: FusionConfig,
    weights: BTreeMap<String, Tensor>,
    logit_scale: f32,
    logit_bias: f32,
}

impl GlipFusion {
    /// Fresh weights: Xavier-uniform matrices, zero biases, LayerNorms the identity
    /// (weight 1), logit scale 1 and bias 0. Untrained: its scores mean nothing yet.
    pub fn init_host(config: &FusionConfig, seed: u64) -> FusionHostWeights {
        let mut rng = SplitMix64::new(seed);
        config
            .tensor_shapes()
            .into_iter()
            .map(|(name, shape)| {
                let n: usize = shape.iter().product();
                let values = if name.ends_with("ln1.weight")
                    || name.ends_with("ln2.weight")
                    || name == "score.logit_scale"
                {
                    vec![1.0; n]
                } else if shape.len() == 1 {
                    vec![0.0; n]
                } else {
                    let bound = (6.0 / (shape[0] + shape[1]) as f64).sqrt();
                    (0..n).map(|_| rng.uniform(-bound, bound) as f32).collect()
                };
                (name, values)
            })
            .collect()
    }

    pub fn init(gpu: &Gpu, config: FusionConfig, seed: u64) -> ModelResult<Self> {
        let host = Self::init_host(&config, seed);
        Self::from_host(gpu, config, &host, Path::new("initialised fusion weights"))
    }

    /// Upload host weights; every tensor must be present with its config shape (`source`
    /// names where they came from in errors).
    pub fn from_host(
        gpu: &Gpu,
        config: FusionConfig,
        host: &FusionHostWeights,
        source: &Path,
    ) -> ModelResult<Self> {
        config.check()?;
        let weights = named_weights::upload(gpu, &config.tensor_shapes(), host, source)?;
        Ok(Self {
            logit_scale: host["score.logit_scale"][0],
            logit_bias: host["score.logit_bias"][0],
            config,
            weights,
        })
    }

    /// Load a safetensors file written by [`GlipFusion::save`] (or by a trainer using the
    /// documented names); each tensor must match `config` in name and shape.
    pub fn load(gpu: &Gpu, config: FusionConfig, path: &Path) -> ModelResult<Self> {
        let host = named_weights::read(path, &config.tensor_shapes())?;
        Self::from_host(gpu, config, &host, path)
    }

    /// Write the weights (read back from the device) with the config as metadata.
    pub fn save(&self, gpu: &Gpu, path: &Path) -> ModelResult<()> {
        named_weights::save(gpu, &self.weights, self.config.to_metadata(), path)
    }

    fn w(&self, name: &str) -> &Tensor {
        &self.weights[name]
    }

    /// x·W (+ bias) for x [.., in].
    fn linear(
        &self,
        rec: &mut Recorder,
        x: &Tensor,
        w: &str,
        b: Option<&str>,
        activation: Activation,
    ) -> ModelResult<Tensor> {
        let opts = MatmulOptions {
            activation,
            ..Default::default()
        };
        Ok(matmul(rec, x, self.w(w), b.map(|b| self.w(b)), opts)?)
    }

    /// softmax(q kᵀ/√d) v per head, q [batch, lq, hidden], k/v [batch, lk, hidden].
    fn attend(
        &self,
        rec: &mut Recorder,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        seq: Option<&Tensor>,
    ) -> ModelResult<Tensor> {
        let (h, d) = (self.config.heads, self.config.hidden / self.config.heads);
        let split = |t: &Tensor| t.reshape(&[t.dim(0), t.dim(1), h, d]);
        let out = attention(
            rec,
            &split(q)?,
            &split(k)?,
            &split(v)?,
            seq,
            AttentionOptions::default(),
        )?;
        Ok(out.reshape(&[q.dim(0), q.dim(1), self.config.hidden])?)
    }

    /// Post-norm BERT layer on x [batch, len, hidden]; `seq` masks padded keys.
    fn layer(
        &self,
        rec: &mut Recorder,
        x: &Tensor,
        p: &str,
        seq: Option<&Tensor>,
    ) -> ModelResult<Tensor> {
        let n = |t: &str| format!("{p}.{t}");
        let none = Activation::None;
        let q = self.linear(rec, x, &n("attn.w_q"), Some(&n("attn.b_q")), none)?;
        let k = self.linear(rec, x, &n("attn.w_k"), Some(&n("attn.b_k")), none)?;
        let v = self.linear(rec, x, &n("attn.w_v"), Some(&n("attn.b_v")), none)?;
        let a = self.attend(rec, &q, &k, &v, seq)?;
        let a = self.linear(rec, &a, &n("attn.w_o"), Some(&n("attn.b_o")), none)?;
        let sum = add(rec, x, &a)?;
        let x1 = layer_norm(
            rec,
            &sum,
            self.w(&n("ln1.weight")),
            self.w(&n("ln1.bias")),
            LN_EPS,
        )?;
        let f = self.linear(
            rec,
            &x1,
            &n("mlp.fc1.weight"),
            Some(&n("mlp.fc1.bias")),
            Activation::GeluErf,
        )?;
        let f = self.linear(
            rec,
            &f,
            &n("mlp.fc2.weight"),
            Some(&n("mlp.fc2.bias")),
            none,
        )?;
        let sum = add(rec, &x1, &f)?;
        Ok(layer_norm(
            rec,
            &sum,
            self.w(&n("ln2.weight")),
            self.w(&n("ln2.bias")),
            LN_EPS,
        )?)
    }

    /// Fuse every view with every phrase in one forward and score each pair.
    /// `views`: region features, [regions, region_dim] row-major each, every view with the same
    /// number of regions; `phrases`: token features, [tokens, text_dim] each (e.g.
    /// [`crate::model::bert::BertOutput::token_features`]).
    pub fn forward(
        &self,
        gpu: &Gpu,
        views: &[&[f32]],
        phrases: &[&[f32]],
    ) -> ModelResult<FusionOutput> {
        let c = &self.config;
        let invalid = |m: String| Err(ModelError::Invalid(format!("recognizer fusion: {m}")));
        if views.is_empty() || phrases.is_empty() {
            return invalid(format!(
                "needs at least one view and one phrase, got {} and {}",
                views.len(),
                phrases.len()
            ));
        }
        let n = views[0].len() / c.region_dim;
        for (i, v) in views.iter().enumerate() {
            if n == 0 || v.len() != n * c.region_dim {
                return invalid(format!(
                    "view {i} has {} values; every view needs the same number of regions of \
                     region_dim {} (view 0 has {n})",
                    v.len(),
                    c.region_dim
                ));
            }
        }
        let mut lens = Vec::with_capacity(phrases.len());
        for (i, p) in phrases.iter().enumerate() {
            if p.is_empty() || p.len() % c.text_dim != 0 {
                return invalid(format!(
                    "phrase {i} has {} token values, not a nonzero multiple of text_dim {}",
                    p.len(),
                    c.text_dim
                ));
            }
            lens.push(p.len() / c.text_dim);
        }
        let t_max = *lens.iter().max().expect("phrases is not empty");
        let (nv, nl) = (views.len(), phrases.len());
        let batch = nv * nl;

        // Every (view, phrase) pair as one batch entry; tokens zero-padded to the longest.
        let mut regions_in = Vec::with_capacity(batch * n * c.region_dim);
        let mut tokens_in = vec![0f32; batch * t_max * c.text_dim];
        let mut mask = vec![0u32; batch * t_max];
        let mut kv_lens = Vec::with_capacity(batch);
        for v in views {
            for (l, p) in phrases.iter().enumerate() {
                let b = kv_lens.len();
                regions_in.extend_from_slice(v);
                tokens_in[b * t_max * c.text_dim..][..p.len()].copy_from_slice(p);
                mask[b * t_max..][..lens[l]].fill(1);
                kv_lens.push(lens[l]);
            }
        }
        let regions_t = Tensor::from_f32(gpu, &[batch, n, c.region_dim], &regions_in)?;
        let tokens_t = Tensor::from_f32(gpu, &[batch, t_max, c.text_dim], &tokens_in)?;
        let mask_t = Tensor::from_u32(gpu, &[batch, t_max], &mask)?;
        let text_seq = seq_info(gpu, &kv_lens, &vec![0; batch])?;

        let mut recorder = Recorder::new(gpu);
        let (regions, tokens, sims) = {
            let rec = &mut recorder;
            let run = |rec: &mut Recorder| -> ModelResult<(Tensor, Tensor, Tensor)> {
                let none = Activation::None;
                let mut o = self.linear(
                    rec,
                    &regions_t,
                    "proj.region.weight",
                    Some("proj.region.bias"),
                    none,
                )?;
                let mut t = self.linear(
                    rec,
                    &tokens_t,
                    "proj.text.weight",
                    Some("proj.text.bias"),
                    none,
                )?;
                for r in 0..c.rounds {
                    let w = |side: &str, m: &str| format!("round{r}.{side}.{m}");
                    let rft = "region_from_text";
                    let q = self.linear(rec, &o, &w(rft, "w_q"), None, none)?;
                    let k = self.linear(rec, &t, &w(rft, "w_k"), None, none)?;
                    let v = self.linear(rec, &t, &w(rft, "w_v"), None, none)?;
                    let o_tilde = self.attend(rec, &q, &k, &v, Some(&text_seq))?;
                    let tfr = "text_from_region";
                    let q = self.linear(rec, &t, &w(tfr, "w_q"), None, none)?;
                    let k = self.linear(rec, &o, &w(tfr, "w_k"), None, none)?;
                    let v = self.linear(rec, &o, &w(tfr, "w_v"), None, none)?;
                    let t_tilde = self.attend(rec, &q, &k, &v, None)?;
                    let o_sum = add(rec, &o, &o_tilde)?;
                    let t_sum = add(rec, &t, &t_tilde)?;
                    o = self.layer(rec, &o_sum, &format!("round{r}.region_layer"), None)?;
                    t = self.layer(
                        rec,
                        &t_sum,
                        &format!("round{r}.text_layer"),
                        Some(&text_seq),
                    )?;
                }
                // p = mean of the real tokens; s_i = O_i·p/√hidden; max over regions.
                let pooled = mean_pool(rec, &t, Some(&mask_t))?;
                let pooled = pooled.reshape(&[batch, 1, c.hidden])?;
                let sims = matmul(
                    rec,
                    &o,
                    &pooled,
                    None,
                    MatmulOptions {
                        transpose_b: true,
                        ..Default::default()
                    },
                )?;
                let best = max_pool(rec, &sims, None)?;
                Ok((o, t, best))
            };
            run(rec)?
        };
        recorder.submit();
        let best = sims.read_f32(gpu)?;
        let inv_sqrt = 1.0 / (c.hidden as f32).sqrt();
        let max_similarity: Vec<Vec<f32>> = best
            .chunks(nl)
            .map(|row| row.iter().map(|&s| s * inv_sqrt).collect())
            .collect();
        let scores = max_similarity
            .iter()
            .map(|row| {
                row.iter()
                    .map(|&s| sigmoid(self.logit_scale * s + self.logit_bias))
                    .collect()
            })
            .collect();
        Ok(FusionOutput {
            views: nv,
            phrases: nl,
            regions,
            tokens,
            max_similarity,
            scores,
        })
    }
}

fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}
