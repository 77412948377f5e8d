//! Zero-shot landmark scorer: no weights beyond EfficientNet-Lite0's ImageNet classifier and
//! MiniLM, for use until fusion weights are trained.
//!
//! For a phrase l and one image region (a view, or a crop of it) with class probabilities
//! p(c) from the classifier:
//!   score(l, region) = Σ_c p(c) · w(cos(l, c)),  w(s) = clamp((s − lo) / (hi − lo), 0, 1),
//! where cos(l, c) is the MiniLM cosine similarity between the phrase (leading article
//! dropped) and the class name (the best of its aliases). Read p(c) as "the region shows c"
//! and w as "c is what the phrase names": the sum is the probability that the region shows
//! something the phrase names, in [0, 1] without further squashing. A view's score is the
//! maximum over its regions (the whole view and its crops), as the paper takes the max over
//! regions.
//!
//! Calibration ([`Calibration::DEFAULT`]): lo = 0.45, hi = 0.75, chosen on MiniLM similarities
//! of urban phrases against the class list: "bus" vs "minibus"/"trolleybus"/"school bus" sit
//! near or above 0.75 and count fully; unrelated vehicle classes ("police van", "streetcar")
//! fall below 0.45-0.6 and count little or nothing (see tests/recognizer_zero_shot.rs for
//! the measured values).
use crate::model::bert::BertEncoder;
use crate::model::efficientnet::{class_names, NUM_CLASSES};
use crate::model::error::ModelResult;

/// Extra names for ImageNet classes whose torchvision name is not what a route description
/// says (an instruction says "taxi", ImageNet says "cab"). A class's similarity to a phrase is
/// the best over its name and these aliases.
pub const CLASS_ALIASES: &[(&str, &[&str])] = &[
    ("cab", &["taxi", "taxicab", "yellow cab"]),
    ("trolleybus", &["bus", "city bus", "trolley bus"]),
    ("minibus", &["bus", "small bus"]),
    ("school bus", &["bus", "yellow bus"]),
    ("streetcar", &["tram", "trolley"]),
    (
        "traffic light",
        &["traffic signal", "stoplight", "stop light"],
    ),
    ("street sign", &["road sign", "street name sign"]),
    ("mailbox", &["letter box", "postbox", "mail box"]),
    ("pay-phone", &["payphone", "phone booth", "telephone booth"]),
    ("grocery store", &["supermarket", "grocery"]),
    ("restaurant", &["eatery", "diner"]),
    ("barbershop", &["barber shop", "barber"]),
    ("bookshop", &["bookstore", "book store"]),
    ("tobacco shop", &["tobacconist", "smoke shop"]),
    ("toyshop", &["toy store", "toy shop"]),
    ("shoe shop", &["shoe store"]),
    ("confectionery", &["candy store", "sweet shop"]),
    ("butcher shop", &["butcher"]),
    ("bakery", &["bakeshop"]),
    ("church", &["church building"]),
    ("park bench", &["bench"]),
    ("fire engine", &["fire truck"]),
    ("garbage truck", &["dump truck", "trash truck"]),
    ("moving van", &["removal van"]),
];

/// w(s) = clamp((s − sim_lo) / (sim_hi − sim_lo), 0, 1) of a cosine similarity s.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Calibration {
    pub sim_lo: f32,
    pub sim_hi: f32,
}

impl Calibration {
    pub const DEFAULT: Calibration = Calibration {
        sim_lo: 0.45,
        sim_hi: 0.75,
    };

    pub fn weight(&self, cos: f32) -> f32 {
        ((cos - self.sim_lo) / (self.sim_hi - self.sim_lo)).clamp(0.0, 1.0)
    }
}

impl Default for Calibration {
    fn default() -> Self {
        Self::DEFAULT
    }
}

/// The phrase as it is compared with class names: trimmed, lower case, a leading "a", "an"
/// or "the" dropped (class names carry no article).
pub fn normalise_phrase(phrase: &str) -> String {
    let p = phrase.trim().to_lowercase();
    for article in ["a ", "an ", "the "] {
        if let Some(rest) = p.strip_prefix(article) {
            return rest.trim_start().to_string();
        }
    }
    p
}

/// One phrase's per-class weights w(cos(phrase, class)), [NUM_CLASSES].
#[derive(Clone, Debug)]
pub struct PhraseWeights {
    pub phrase: String,
    pub cosine: Vec<f32>,
    pub weight: Vec<f32>,
}

/// How much each class added to a score, best first: (class index, p(c), w, p·w).
pub type Contribution = (usize, f32, f32, f32);

pub struct ZeroShotScorer {
    pub calibration: Calibration,
    /// Which class each embedding row names (a class has its name plus its aliases).
    text_class: Vec<usize>,
    /// L2-normalised MiniLM embeddings of the class names and aliases.
    text_embeddings: Vec<Vec<f32>>,
}

impl ZeroShotScorer {
    /// Embed the 1000 class names and the aliases with `text` (one batched encode).
    pub fn new(text: &BertEncoder, calibration: Calibration) -> ModelResult<Self> {
        let names = class_names();
        let mut texts: Vec<String> = names.iter().map(|n| n.to_lowercase()).collect();
        let mut text_class: Vec<usize> = (0..names.len()).collect();
        for (class, aliases) in CLASS_ALIASES {
            let c = names
                .iter()
                .position(|n| n == class)
                .unwrap_or_else(|| panic!("alias table names unknown class {class:?}"));
            for a in *aliases {
                texts.push(a.to_string());
                text_class.push(c);
            }
        }
        let refs: Vec<&str> = texts.iter().map(|s| s.as_str()).collect();
        let text_embeddings = text.embed(&refs)?;
        Ok(Self {
            calibration,
            text_class,
            text_embeddings,
        })
    }

    /// Per-class cosine similarity and weight of each phrase (one batched encode).
    pub fn phrase_weights(
        &self,
        text: &BertEncoder,
        phrases: &[&str],
    ) -> ModelResult<Vec<PhraseWeights>> {
        // The raw phrase is checked against the encoder's context first, so the error names it.
        for p in phrases {
            text.tokenize(p)?;
        }
        let normalised: Vec<String> = phrases.iter().map(|p| normalise_phrase(p)).collect();
        let refs: Vec<&str> = normalised.iter().map(|s| s.as_str()).collect();
        let embeddings = text.embed(&refs)?;
        Ok(phrases
            .iter()
            .zip(embeddings)
            .map(|(p, e)| {
                let mut cosine = vec![f32::NEG_INFINITY; NUM_CLASSES];
                for (row, &c) in self.text_embeddings.iter().zip(&self.text_class) {
                    let s: f32 = row.iter().zip(&e).map(|(a, b)| a * b).sum();
                    cosine[c] = cosine[c].max(s);
                }
                let weight = cosine.iter().map(|&s| self.calibration.weight(s)).collect();
                PhraseWeights {
                    phrase: p.to_string(),
                    cosine,
                    weight,
                }
            })
            .collect())
    }
}

/// Σ_c p(c) · w(c) for one region's class probabilities.
pub fn region_score(probs: &[f32], weights: &PhraseWeights) -> f32 {
    probs
        .iter()
        .zip(&weights.weight)
        .map(|(p, w)| p * w)
        .sum::<f32>()
        .min(1.0)
}

/// The max over regions of [`region_score`], with the index of the best region.
pub fn view_score(regions: &[Vec<f32>], weights: &PhraseWeights) -> (f32, usize) {
    regions
        .iter()
        .enumerate()
        .map(|(i, p)| (region_score(p, weights), i))
        .fold((0.0, 0), |best, x| if x.0 > best.0 { x } else { best })
}

/// The classes that add most to a region's score, best first (at most `k`, only nonzero).
pub fn contributions(probs: &[f32], weights: &PhraseWeights, k: usize) -> Vec<Contribution> {
    let mut v: Vec<Contribution> = probs
        .iter()
        .zip(&weights.weight)
        .enumerate()
        .filter(|(_, (_, &w))| w > 0.0)
        .map(|(c, (&p, &w))| (c, p, w, p * w))
        .collect();
    v.sort_by(|a, b| b.3.total_cmp(&a.3));
    v.truncate(k);
    v
}
