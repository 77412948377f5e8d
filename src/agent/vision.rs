//! The recognizer in the agent's [`Observer`] seat: for each request, the current panorama
//! (`<dir>/<panoid>.jpg`) is cut into left/front/right 60° views at the agent's heading
//! (with the panorama's yaw from the graph), the three views go through EfficientNet-Lite0 in
//! one forward, the episode's landmark phrases are scored per view with the zero-shot scorer
//! and verbalized above τ; the front view's region features (7x7 cells x 1280) go to the map
//! encoder.
//!
//! A missing or unreadable panorama is an error naming the panoid and the file; the caller
//! decides whether to skip the episode or run without vision.
use std::collections::HashMap;
use std::path::PathBuf;

use crate::gpu::kernels::softmax::{softmax, SoftmaxOptions};
use crate::gpu::Recorder;
use crate::model::bert::BertEncoder;
use crate::model::efficientnet::{EfficientNetLite0, NUM_CLASSES};
use crate::model::error::{ModelError, ModelResult};
use crate::model::panorama::{agent_views, encoder_view_options, Panorama, View};
use crate::model::recognizer::zero_shot::view_score;
use crate::model::recognizer::{verbalize_scores, PhraseWeights, ZeroShotScorer, TAU_DEFAULT};
use crate::nav::StepRequest;

use super::{Observation, Observer};

/// Per view of one panorama: class probabilities and (front only) region features.
pub struct ViewsOutput {
    /// [3][NUM_CLASSES], in [`View::ALL`] order.
    pub probs: Vec<Vec<f32>>,
    /// Front view's cells, [regions, 1280].
    pub front_regions: Vec<f32>,
}

/// What a panorama that cannot be loaded does to the run.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum MissingPanorama {
    /// Stop with an error naming the panorama and the file.
    #[default]
    Fail,
    /// Observe nothing at that step (counted in `blind_steps` and reported once per panorama).
    Blind,
}

pub struct VisionObserver<'m> {
    pub missing: MissingPanorama,
    /// Steps observed without vision because their panorama could not be loaded.
    pub blind_steps: usize,
    warned: std::collections::HashSet<String>,
    pub image: &'m EfficientNetLite0,
    pub text: &'m BertEncoder,
    pub scorer: &'m ZeroShotScorer,
    pub panorama_dir: PathBuf,
    pub tau: f32,
    /// Phrase weights by phrase (an episode's landmarks are scored at every step).
    weights: HashMap<String, PhraseWeights>,
}

impl<'m> VisionObserver<'m> {
    pub fn new(
        image: &'m EfficientNetLite0,
        text: &'m BertEncoder,
        scorer: &'m ZeroShotScorer,
        panorama_dir: PathBuf,
    ) -> Self {
        Self {
            image,
            text,
            scorer,
            panorama_dir,
            missing: MissingPanorama::Fail,
            blind_steps: 0,
            warned: Default::default(),
            tau: TAU_DEFAULT,
            weights: HashMap::new(),
        }
    }

    /// Cut the three views of `pano` at `heading_deg` and classify them in one forward.
    pub fn views(
        &self,
        pano: &Panorama,
        heading_deg: f64,
        pano_yaw_deg: f64,
    ) -> ModelResult<ViewsOutput> {
        let gpu = self.image.gpu();
        let pano_t = pano.upload(gpu)?;
        let mut rec = Recorder::new(gpu);
        let views = agent_views(
            &mut rec,
            &pano_t,
            heading_deg,
            pano_yaw_deg,
            encoder_view_options(),
        )?;
        let out = self.image.forward(&mut rec, &views)?;
        let probs = softmax(&mut rec, &out.logits, SoftmaxOptions::default())?;
        let regions = out.regions()?;
        rec.submit();
        let probs = probs.read_f32(gpu)?;
        let regions = regions.read_f32(gpu)?;
        let per_view = regions.len() / View::ALL.len();
        let front = View::ALL.iter().position(|&v| v == View::Front).unwrap();
        Ok(ViewsOutput {
            probs: probs.chunks(NUM_CLASSES).map(|c| c.to_vec()).collect(),
            front_regions: regions[front * per_view..][..per_view].to_vec(),
        })
    }

    /// Scores [landmark][view] of `landmarks` given the views' class probabilities.
    pub fn score(
        &mut self,
        landmarks: &[String],
        probs: &[Vec<f32>],
    ) -> ModelResult<Vec<Vec<f32>>> {
        let new: Vec<&str> = landmarks
            .iter()
            .filter(|l| !self.weights.contains_key(*l))
            .map(|l| l.as_str())
            .collect();
        if !new.is_empty() {
            // Its errors name the phrase (too long for the text encoder) or the device.
            let w = self.scorer.phrase_weights(self.text, &new)?;
            for (p, w) in new.iter().zip(w) {
                self.weights.insert(p.to_string(), w);
            }
        }
        Ok(landmarks
            .iter()
            .map(|l| {
                let w = &self.weights[l];
                probs
                    .iter()
                    .map(|p| view_score(std::slice::from_ref(p), w).0)
                    .collect()
            })
            .collect())
    }
}

impl Observer for VisionObserver<'_> {
    fn observe(
        &mut self,
        batch: &[StepRequest<'_>],
        landmarks: &[&[String]],
    ) -> ModelResult<Vec<Observation>> {
        let mut out = Vec::with_capacity(batch.len());
        for (r, marks) in batch.iter().zip(landmarks) {
            let state = r.state();
            let panoid = r.panoid();
            let yaw = r.graph().panorama(state.pano).pano_yaw_deg;
            let pano = match Panorama::load(&self.panorama_dir, panoid) {
                Ok(p) => p,
                Err(e) => {
                    let file = self.panorama_dir.join(format!("{panoid}.jpg"));
                    if self.missing == MissingPanorama::Fail {
                        return Err(ModelError::Invalid(format!(
                            "panorama {panoid} ({}): {e}; pass --missing-panorama blind to run such steps without vision",
                            file.display()
                        )));
                    }
                    if self.warned.insert(panoid.to_string()) {
                        eprintln!("warning: panorama {panoid} ({}) unusable, observing without vision: {e}", file.display());
                    }
                    self.blind_steps += 1;
                    out.push(Observation::default());
                    continue;
                }
            };
            let views = self.views(&pano, state.heading_deg, yaw)?;
            let scores = self.score(marks, &views.probs)?;
            let refs: Vec<&str> = marks.iter().map(|s| s.as_str()).collect();
            out.push(Observation {
                lines: verbalize_scores(&refs, &View::ALL, &scores, self.tau),
                regions: Some(views.front_regions),
            });
        }
        Ok(out)
    }

    fn report(&self) -> Option<String> {
        Some(format!(
            "steps observed without vision (unusable panoramas): {}",
            self.blind_steps
        ))
    }
}
