//! Predicted landmark lists scored against reference lists.

use std::collections::HashSet;

use super::grounding::normalize;

/// Micro-averaged precision and recall of predicted lists against reference lists, phrases
/// compared by [`normalize`] (articles, stop words, case and a plural `s` ignored).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ListScores {
    pub true_positive: usize,
    pub predicted: usize,
    pub reference: usize,
}

impl ListScores {
    pub fn add(&mut self, predicted: &[String], reference: &[String]) {
        let p: HashSet<String> = predicted.iter().map(|s| normalize(s)).collect();
        let r: HashSet<String> = reference.iter().map(|s| normalize(s)).collect();
        self.true_positive += p.intersection(&r).count();
        self.predicted += p.len();
        self.reference += r.len();
    }
    pub fn precision(&self) -> f64 {
        self.true_positive as f64 / self.predicted.max(1) as f64
    }
    pub fn recall(&self) -> f64 {
        self.true_positive as f64 / self.reference.max(1) as f64
    }
    pub fn f1(&self) -> f64 {
        let (p, r) = (self.precision(), self.recall());
        if p + r == 0.0 {
            0.0
        } else {
            2.0 * p * r / (p + r)
        }
    }
}
