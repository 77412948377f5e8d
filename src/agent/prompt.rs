//! The decision prompt, in the style of VELMA's text-only agent: a header with the action
//! space and the instruction, then one numbered line per step holding the observations at that
//! step and the action taken. Each step only appends text, so the KV cache is never rebuilt.
use crate::model::error::ModelResult;
use crate::model::tokenizer::TextTokenizer;
use crate::nav::{Action, DatasetName, StepRequest};

/// The start of every episode's prompt, up to the instruction: its KV rows are computed once
/// and copied into each new episode's cache.
pub const SHARED_HEADER: &str = concat!(
    "Navigate to the described target location!\nAction Space: forward, left, right, turn_around, stop\n",
    "Navigation Instructions: \""
);

/// The text before the first step's number.
pub fn episode_header(instruction: &str, dataset: DatasetName) -> String {
    let mut s = format!(
        "{SHARED_HEADER}{}\"\nAction Sequence:\n",
        instruction.trim()
    );
    if dataset == DatasetName::Map2seq {
        // Map2seq's automatic first forward (not asked of the agent).
        s.push_str("1. forward\n");
    }
    s
}

/// Each action word as it follows the step number (" forward", …), tokenized on its own.
pub fn action_tokens(tok: &TextTokenizer) -> ModelResult<Vec<(Action, Vec<u32>)>> {
    Action::ALL
        .iter()
        .map(|&a| Ok((a, tok.encode_piece(&format!(" {}", a.as_str()))?)))
        .collect()
}

/// The token whose rows the map embeddings replace (a space).
pub fn map_placeholder(tok: &TextTokenizer) -> ModelResult<u32> {
    Ok(tok.encode_piece(" ")?.first().copied().unwrap_or(0))
}

/// The number of the agent's `step`-th decision in the action sequence.
pub fn step_number(step: usize, dataset: DatasetName) -> usize {
    step + 1 + (dataset == DatasetName::Map2seq) as usize
}

/// What the graph says about the current panorama, the only observation without vision.
pub fn intersection_line(req: &StepRequest) -> Option<String> {
    let n = req.graph().out_degree(req.state().pano);
    (n > 2).then(|| format!("There is a {n}-way intersection."))
}

/// Observation lines, then the step number: the model continues with the action word.
/// `map_slot` puts a "Map:" line (whose placeholder tokens the map embeddings replace) first.
pub fn step_text(number: usize, observations: &[String], with_map_line: bool) -> (String, String) {
    let mut before_map = String::new();
    let mut after_map = String::new();
    if with_map_line {
        before_map.push_str("Map:");
        after_map.push('\n');
    }
    for o in observations {
        after_map.push_str(o);
        after_map.push('\n');
    }
    after_map.push_str(&format!("{number}."));
    (before_map, after_map)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn prompts_number_steps_like_the_reference() {
        let h = episode_header(" Go left. ", DatasetName::Map2seq);
        assert!(
            h.ends_with("Navigation Instructions: \"Go left.\"\nAction Sequence:\n1. forward\n"),
            "{h}"
        );
        assert!(h.starts_with(SHARED_HEADER), "{h}");
        assert_eq!(step_number(0, DatasetName::Map2seq), 2);
        assert_eq!(step_number(0, DatasetName::Touchdown), 1);
        let (a, b) = step_text(3, &["There is a 4-way intersection.".into()], false);
        assert_eq!(a + &b, "There is a 4-way intersection.\n3.");
        let (a, b) = step_text(4, &[], true);
        assert_eq!((a.as_str(), b.as_str()), ("Map:", "\n4."));
    }
}
