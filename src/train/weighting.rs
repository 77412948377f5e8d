//! Per-token loss weights by action. On Map2seq about 85 % of the gold decisions are
//! "forward", so a plain LM loss teaches mostly that word (the first trained adapter walked
//! forward 5,269 times in 5,278 decisions, BENCHMARKS.md). Weighting each action word by a
//! power of its inverse frequency in the training set lifts turns and stops; the weights are
//! normalised so their mean over all training targets is 1 (the loss keeps its scale).
use std::collections::HashMap;

use crate::agent::teacher_forcing::TeacherSequence;
use crate::nav::Action;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ActionWeighting {
    /// Every action token weighs the same (the paper's and VELMA's LM loss).
    None,
    /// Weight ∝ frequency^-1/2.
    Sqrt,
    /// Weight ∝ frequency^-1 (each action's tokens weigh the same in total).
    Inverse,
}

impl std::str::FromStr for ActionWeighting {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "none" => Ok(Self::None),
            "sqrt" => Ok(Self::Sqrt),
            "inverse" => Ok(Self::Inverse),
            other => Err(format!(
                "unknown action weighting {other:?}: use none, sqrt or inverse"
            )),
        }
    }
}

impl ActionWeighting {
    fn exponent(self) -> f64 {
        match self {
            ActionWeighting::None => 0.0,
            ActionWeighting::Sqrt => 0.5,
            ActionWeighting::Inverse => 1.0,
        }
    }
}

/// The action each target token belongs to, in order (the targets are the action words'
/// tokens, one word per action; `word_len` gives each action's token count).
fn target_actions(seq: &TeacherSequence, word_len: &dyn Fn(Action) -> usize) -> Vec<Action> {
    let mut out = Vec::with_capacity(seq.targets.len());
    for &a in &seq.actions {
        out.extend(std::iter::repeat_n(a, word_len(a)));
    }
    out
}

/// One weight per target token of each sequence (empty vectors for `None`). Errors when a
/// sequence's targets do not line up with its actions' words.
pub fn action_weights(
    sequences: &[&TeacherSequence],
    action_tokens: &[(Action, Vec<u32>)],
    how: ActionWeighting,
) -> Result<Vec<Vec<f32>>, String> {
    if how == ActionWeighting::None {
        return Ok(vec![Vec::new(); sequences.len()]);
    }
    let lens: HashMap<Action, usize> = action_tokens.iter().map(|(a, t)| (*a, t.len())).collect();
    let word_len = |a: Action| lens.get(&a).copied().unwrap_or(0);
    let per_seq: Vec<Vec<Action>> = sequences
        .iter()
        .map(|s| target_actions(s, &word_len))
        .collect();
    for (i, (s, acts)) in sequences.iter().zip(&per_seq).enumerate() {
        if acts.len() != s.targets.len() {
            return Err(format!(
                "sequence {i}: {} target tokens but its {} actions' words have {}",
                s.targets.len(),
                s.actions.len(),
                acts.len()
            ));
        }
    }
    let mut counts: HashMap<Action, usize> = HashMap::new();
    for a in per_seq.iter().flatten() {
        *counts.entry(*a).or_default() += 1;
    }
    let total: usize = counts.values().sum();
    let raw = |a: Action| (total as f64 / counts[&a] as f64).powf(how.exponent());
    let mean = per_seq.iter().flatten().map(|&a| raw(a)).sum::<f64>() / total.max(1) as f64;
    Ok(per_seq
        .iter()
        .map(|acts| acts.iter().map(|&a| (raw(a) / mean) as f32).collect())
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn seq(actions: &[Action]) -> TeacherSequence {
        TeacherSequence {
            tokens: Vec::new(),
            loss_rows: Vec::new(),
            targets: actions.iter().map(|_| 0).collect(),
            actions: actions.to_vec(),
            map_slots: Vec::new(),
        }
    }

    #[test]
    fn inverse_weights_give_each_action_the_same_total_and_keep_the_mean() {
        use Action::*;
        let a = seq(&[Forward, Forward, Forward, Left, Stop]);
        let b = seq(&[Forward, Forward, Forward, Stop]);
        let tokens: Vec<(Action, Vec<u32>)> = Action::ALL.iter().map(|&x| (x, vec![1])).collect();
        let w = action_weights(&[&a, &b], &tokens, ActionWeighting::Inverse).unwrap();
        // 9 targets: forward 6, left 1, stop 2. Raw 9/6, 9/1, 9/2; mean of raw over targets 3.
        let total = |act: Action| -> f32 {
            [(&a, &w[0]), (&b, &w[1])]
                .iter()
                .flat_map(|(s, w)| s.actions.iter().zip(w.iter()))
                .filter(|(x, _)| **x == act)
                .map(|(_, w)| *w)
                .sum()
        };
        assert!((total(Forward) - 3.0).abs() < 1e-6, "{w:?}");
        assert!((total(Left) - 3.0).abs() < 1e-6 && (total(Stop) - 3.0).abs() < 1e-6);
        let mean: f32 = w.iter().flatten().sum::<f32>() / 9.0;
        assert!((mean - 1.0).abs() < 1e-6);
        let sqrt = action_weights(&[&a, &b], &tokens, ActionWeighting::Sqrt).unwrap();
        assert!(sqrt[0][3] > sqrt[0][0] && sqrt[0][3] < w[0][3], "{sqrt:?}");
        let none = action_weights(&[&a], &tokens, ActionWeighting::None).unwrap();
        assert!(none[0].is_empty());
    }

    #[test]
    fn targets_that_do_not_match_the_words_are_refused() {
        let mut s = seq(&[Action::Left]);
        s.targets.push(7);
        let tokens: Vec<(Action, Vec<u32>)> = Action::ALL.iter().map(|&x| (x, vec![1])).collect();
        assert!(action_weights(&[&s], &tokens, ActionWeighting::Sqrt).is_err());
    }
}
