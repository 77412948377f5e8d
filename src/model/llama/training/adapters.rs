//! What training through the LLaMA takes: the adapters (one per layer and projection, PEFT's
//! layout and scale), the next-token targets, and the checks that run before any work.
use std::collections::BTreeMap;

use super::super::{Llama, LlamaConfig};
use crate::gpu::kernels::dropout::DropoutMask;
use crate::gpu::Tensor;
use crate::model::error::{ModelError, ModelResult};
use crate::rng::SplitMix64;

/// A projection an adapter can sit on, named as PEFT's `target_modules` name them.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Projection {
    Q,
    K,
    V,
    O,
    Gate,
    Up,
    Down,
}

impl Projection {
    pub const ALL: [Projection; 7] = [
        Projection::Q,
        Projection::K,
        Projection::V,
        Projection::O,
        Projection::Gate,
        Projection::Up,
        Projection::Down,
    ];

    pub fn peft_name(self) -> &'static str {
        match self {
            Projection::Q => "q_proj",
            Projection::K => "k_proj",
            Projection::V => "v_proj",
            Projection::O => "o_proj",
            Projection::Gate => "gate_proj",
            Projection::Up => "up_proj",
            Projection::Down => "down_proj",
        }
    }

    /// `q`, `q_proj`, … (as `--targets` and adapter_config.json spell them).
    pub fn parse(name: &str) -> Option<Projection> {
        let short = name.strip_suffix("_proj").unwrap_or(name);
        Projection::ALL
            .into_iter()
            .find(|p| p.peft_name().strip_suffix("_proj") == Some(short))
    }

    /// PEFT's module path under `layers.{i}.`.
    pub fn peft_part(self) -> &'static str {
        match self {
            Projection::Gate | Projection::Up | Projection::Down => "mlp",
            _ => "self_attn",
        }
    }

    /// (out, in) of the projection's Linear weight.
    pub fn shape(self, c: &LlamaConfig) -> (usize, usize) {
        match self {
            Projection::Q => (c.q_dim(), c.hidden),
            Projection::K | Projection::V => (c.kv_dim(), c.hidden),
            Projection::O => (c.hidden, c.q_dim()),
            Projection::Gate | Projection::Up => (c.intermediate, c.hidden),
            Projection::Down => (c.hidden, c.intermediate),
        }
    }
}

/// One adapter: A f32 [r, in], B f32 [out, r] (PEFT's layout); delta = scale·(x·Aᵀ)·Bᵀ.
pub struct LoraPair {
    pub a: Tensor,
    pub b: Tensor,
}

/// Adapters by (layer, projection), with PEFT's scale alpha / r and `lora_dropout` (the
/// probability of dropping each element of an adapter's input in training; 0 = none). The same
/// type holds their gradients (accumulated in place by [`Llama::lora_loss_and_grads`]).
pub struct LoraSet {
    pub rank: usize,
    pub alpha: f32,
    pub dropout: f32,
    pub pairs: BTreeMap<(usize, Projection), LoraPair>,
}

impl LoraSet {
    pub fn scale(&self) -> f32 {
        self.alpha / self.rank as f32
    }
    /// The dropout mask of adapter (layer, p) in the pass drawn from `seed`: each adapter its
    /// own, as each PEFT LoRA module has its own dropout. None when dropout is off.
    pub(super) fn dropout_mask(
        &self,
        seed: u64,
        layer: usize,
        p: Projection,
    ) -> Option<DropoutMask> {
        (self.dropout > 0.0).then(|| {
            let stream = seed ^ ((layer as u64) << 32 | p as u64);
            DropoutMask::new(self.dropout, SplitMix64::new(stream).next_u64())
        })
    }
    pub(super) fn get(&self, layer: usize, p: Projection) -> Option<&LoraPair> {
        self.pairs.get(&(layer, p))
    }
}

/// Next-token targets: row `rows[i]` of the sequence predicts `tokens[i]` with weight
/// `weights[i]` in the summed loss.
#[derive(Clone, Copy, Debug)]
pub struct LossTargets<'a> {
    pub rows: &'a [u32],
    pub tokens: &'a [u32],
    pub weights: &'a [f32],
}

/// Refuses a sequence, targets or adapter set the model cannot take, naming what is wrong.
pub(super) fn check_targets(
    m: &Llama,
    t: usize,
    first_layer: usize,
    lora: &LoraSet,
    grads: &LoraSet,
    targets: &LossTargets,
) -> ModelResult<()> {
    let c = &m.config;
    let bad = |msg: String| Err(ModelError::Invalid(format!("lora_loss_and_grads: {msg}")));
    if t == 0 || t > c.max_positions {
        return bad(format!(
            "a sequence of {t} rows (the model's context is {} positions)",
            c.max_positions
        ));
    }
    if first_layer >= c.n_layers {
        return bad(format!(
            "first trained layer {first_layer} of a {}-layer model",
            c.n_layers
        ));
    }
    let n = targets.rows.len();
    if n == 0 || targets.tokens.len() != n || targets.weights.len() != n {
        return bad(format!(
            "{n} loss rows with {} tokens and {} weights (want the same, at least one)",
            targets.tokens.len(),
            targets.weights.len()
        ));
    }
    if let Some(&r) = targets.rows.iter().find(|&&r| r as usize >= t) {
        return bad(format!("loss row {r} is past the sequence's {t} rows"));
    }
    let mut sorted = targets.rows.to_vec();
    sorted.sort_unstable();
    sorted.dedup();
    if sorted.len() != n {
        return bad("a loss row appears twice".into());
    }
    if let Some(&tok) = targets.tokens.iter().find(|&&v| v as usize >= c.vocab) {
        return bad(format!(
            "target token {tok} is outside the vocabulary of {}",
            c.vocab
        ));
    }
    for (&(l, p), pair) in &lora.pairs {
        let (out, inp) = p.shape(c);
        let g = grads.pairs.get(&(l, p));
        let ok = l < c.n_layers
            && pair.a.shape() == [lora.rank, inp]
            && pair.b.shape() == [out, lora.rank]
            && g.is_some_and(|g| g.a.shape() == pair.a.shape() && g.b.shape() == pair.b.shape());
        if !ok {
            return bad(format!(
                "adapter ({l}, {}) is not A [{}, {inp}], B [{out}, {}] with matching gradients",
                p.peft_name(),
                lora.rank,
                lora.rank
            ));
        }
        if l < first_layer {
            return bad(format!(
                "adapter on layer {l} lies below the first trained layer {first_layer}"
            ));
        }
    }
    Ok(())
}
