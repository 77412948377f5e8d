//! The topology-map encoder + projector trained with the adapters (paper: jointly, loss
//! λ_T·Loss_T + λ_LM·Loss_LM with λ_T = λ_LM = 0.5). Per example: each step's map of the gold
//! episode (grown as the agent's scheduler grows it) through the encoder, its prefix
//! embeddings added to the map placeholder rows of the LLM's input (as the agent does), and after the LLM's
//! backward the gradient at those rows back through the encoder, with the map loss's.
use crate::gpu::kernels::embedding::embedding;
use crate::gpu::{Gpu, Recorder, Tensor};
use crate::model::error::{ModelError, ModelResult};
use crate::model::topo_encoder::training::{
    zero_grads, CompleteAdjacency, EncoderGrads, EncoderPass,
};
use crate::model::topo_encoder::{MapInput, TopoEncoder, TopoEncoderConfig};
use crate::nav::topology_map::{Adjacency, TopologyMap};
use crate::nav::{gold_action, DatasetName, Episode, Instance, StreetGraph};

/// The map the agent holds at one decision, on the host.
#[derive(Clone, Debug, PartialEq)]
pub struct StepMap {
    pub features: Vec<f32>,
    /// A_S (the links seen), the encoder's graph.
    pub row_ptr: Vec<u32>,
    pub col: Vec<u32>,
    /// A_C (the street graph's links among the map's nodes), the map loss's target.
    pub complete_row_ptr: Vec<u32>,
    pub complete_col: Vec<u32>,
}

impl StepMap {
    fn of(map: &TopologyMap, graph: &StreetGraph) -> Self {
        let built = map.adjacency_csr(Adjacency::Built);
        let complete = map.adjacency_csr(Adjacency::Complete);
        Self {
            features: map.features(graph),
            row_ptr: built.row_ptr,
            col: built.col,
            complete_row_ptr: complete.row_ptr,
            complete_col: complete.col,
        }
    }
}

/// One map per decision of the gold episode, in order: the start state(s) recorded before the
/// first decision and each new state after its action, as `nav::run_episodes` does.
pub fn gold_step_maps(
    graph: &StreetGraph,
    instance: &Instance,
    dataset: DatasetName,
) -> Vec<StepMap> {
    let mut ep = Episode::start(graph, instance, dataset);
    let mut map = TopologyMap::new();
    for s in ep.nav.states() {
        map.update(graph, *s);
    }
    let mut out = Vec::new();
    while ep.wants_action() {
        out.push(StepMap::of(&map, graph));
        ep.apply(gold_action(&ep.nav, &instance.route));
        map.update(graph, ep.nav.state());
    }
    out
}

/// Loss weights of the two terms (paper: 0.5 each).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MapOptions {
    pub map_loss_weight: f32,
    pub lm_loss_weight: f32,
    /// Seed of the encoder's initial weights.
    pub seed: u64,
}

impl Default for MapOptions {
    fn default() -> Self {
        Self {
            map_loss_weight: 0.5,
            lm_loss_weight: 0.5,
            seed: 0,
        }
    }
}

/// The encoder being trained, its gradients and Adam moments.
pub struct MapTraining {
    pub encoder: TopoEncoder,
    pub(super) grads: EncoderGrads,
    pub(super) adam_m: EncoderGrads,
    pub(super) adam_v: EncoderGrads,
    pub opts: MapOptions,
}

/// An example's encoder pass, kept for its backward.
pub(super) struct PendingMap {
    pass: EncoderPass,
    d_z: Tensor,
    /// The input rows that hold the prefix, in the prefix's row order.
    rows: Vec<u32>,
    /// This example's share of the map loss.
    pub loss: f64,
}

impl MapTraining {
    pub fn new(gpu: &Gpu, llm_hidden: usize, opts: MapOptions) -> ModelResult<Self> {
        let encoder = TopoEncoder::init(gpu, TopoEncoderConfig::for_llm(llm_hidden), opts.seed)?;
        Ok(Self {
            grads: encoder.zeros_like(gpu)?,
            adam_m: encoder.zeros_like(gpu)?,
            adam_v: encoder.zeros_like(gpu)?,
            encoder,
            opts,
        })
    }

    pub fn prefix_tokens(&self) -> usize {
        self.encoder.config.prefix_tokens
    }

    pub(super) fn zero_grads(&self, rec: &mut Recorder) -> ModelResult<()> {
        zero_grads(rec, &self.grads)
    }

    /// Encodes an example's maps and adds the prefix embeddings to `input` [T, hidden] (the
    /// placeholder tokens' embeddings) at `map_slots`; `share` scales this example's map loss (λ_T / sequences in the batch).
    pub(super) fn forward(
        &self,
        gpu: &Gpu,
        maps: &[StepMap],
        map_slots: &[usize],
        input: &mut [f32],
        share: f32,
    ) -> ModelResult<PendingMap> {
        let k = self.prefix_tokens();
        let h = self.encoder.config.llm_hidden;
        if maps.len() != map_slots.len() || maps.is_empty() {
            return Err(ModelError::Invalid(format!(
                "map training: {} maps for {} map slots in the sequence (made with map tokens?)",
                maps.len(),
                map_slots.len()
            )));
        }
        let rows: Vec<u32> = map_slots
            .iter()
            .flat_map(|&s| (s..s + k).map(|r| r as u32))
            .collect();
        if rows.iter().any(|&r| (r as usize + 1) * h > input.len()) {
            return Err(ModelError::Invalid(
                "map training: a map slot lies past the sequence".into(),
            ));
        }
        let inputs: Vec<MapInput> = maps
            .iter()
            .map(|m| MapInput {
                features: &m.features,
                row_ptr: &m.row_ptr,
                col: &m.col,
                regions: None,
            })
            .collect();
        let complete: Vec<CompleteAdjacency> = maps
            .iter()
            .map(|m| CompleteAdjacency {
                row_ptr: &m.complete_row_ptr,
                col: &m.complete_col,
            })
            .collect();
        let mut rec = Recorder::new(gpu);
        let pass = self.encoder.forward_for_training(&mut rec, &inputs)?;
        let (row_loss, d_z) = self.encoder.map_loss(&mut rec, &pass, &complete, share)?;
        rec.submit();
        let prefix = pass.prefix.read_f32(gpu)?;
        // Added to the placeholder rows' embeddings, as the agent does at inference.
        for (i, &r) in rows.iter().enumerate() {
            let r = r as usize;
            for (x, p) in input[r * h..(r + 1) * h].iter_mut().zip(&prefix[i * h..]) {
                *x += p;
            }
        }
        let loss = row_loss.read_f32(gpu)?.iter().map(|&v| v as f64).sum();
        Ok(PendingMap {
            pass,
            d_z,
            rows,
            loss,
        })
    }

    /// The encoder's backward from the LLM's input gradient `d_input` [T, hidden].
    pub(super) fn backward(
        &self,
        gpu: &Gpu,
        pending: PendingMap,
        d_input: &Tensor,
    ) -> ModelResult<()> {
        let mut rec = Recorder::new(gpu);
        let d_rows = embedding(&mut rec, d_input, &pending.rows)?;
        let d_prefix = d_rows.reshape(pending.pass.prefix.shape())?;
        self.encoder.backward(
            &mut rec,
            &pending.pass,
            Some(&d_prefix),
            Some(&pending.d_z),
            &self.grads,
        )?;
        rec.submit();
        Ok(())
    }

    /// (parameter, gradient, first moment, second moment) per weight, in name order.
    pub(super) fn optimizer_slots(&self) -> Vec<[&Tensor; 4]> {
        self.encoder
            .parameters()
            .into_iter()
            .map(|(name, p)| [p, &self.grads[name], &self.adam_m[name], &self.adam_v[name]])
            .collect()
    }

    /// Every tensor a checkpoint holds, named.
    pub(super) fn checkpoint_tensors(&self) -> Vec<(String, &Tensor)> {
        let mut out = Vec::new();
        for (name, p) in self.encoder.parameters() {
            out.push((format!("map_param/{name}"), p));
            out.push((format!("map_adam_m/{name}"), &self.adam_m[name]));
            out.push((format!("map_adam_v/{name}"), &self.adam_v[name]));
        }
        out
    }
}
