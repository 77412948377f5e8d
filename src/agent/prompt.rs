//! The decision prompt, in the style of VELMA's text-only agent: a header with the action
//! space and the instruction, then one numbered line per step holding the observations at that
//! step and the action taken. Each step only appends text, so the KV cache is never rebuilt.
use crate::model::error::ModelResult;
use crate::model::tokenizer::TextTokenizer;
use crate::nav::{Action, DatasetName, Navigator, StepRequest};

/// The start of every episode's prompt, up to the instruction: its KV rows are computed once
/// and copied into each new episode's cache.
pub const SHARED_HEADER: &str = concat!(
    "Navigate to the described target location!\nAction Space: forward, left, right, turn_around, stop\n",
    "Navigation Instructions: \""
);

/// The text before the first step's number. For Map2seq it holds the automatic first forward,
/// preceded (as in the reference) by the start state's observation line, when there is one.
pub fn episode_header(
    instruction: &str,
    dataset: DatasetName,
    start_observation: Option<&str>,
) -> String {
    let mut s = format!(
        "{SHARED_HEADER}{}\"\nAction Sequence:\n",
        instruction.trim()
    );
    if dataset == DatasetName::Map2seq {
        // Map2seq's automatic first forward (not asked of the agent).
        if let Some(line) = start_observation {
            s.push_str(line);
            s.push('\n');
        }
        s.push_str("1. forward\n");
    }
    s
}

/// The start state's observation line when it belongs in the header (Map2seq), else None.
pub fn header_observation(nav: &Navigator, dataset: DatasetName) -> Option<String> {
    if dataset == DatasetName::Map2seq {
        observation_line(nav, 0, &[])
    } else {
        None
    }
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

/// What the graph says about state `index` of the walk (VELMA `ClipEnv.get_observations`):
/// an intersection is announced on arrival at a panorama with more than two out-edges, and at
/// the start state, but not again after turning in place.
pub fn intersection_line(nav: &Navigator, index: usize) -> Option<String> {
    let states = nav.states();
    let here = states.get(index)?.pano;
    let arrived = index == 0 || states[index - 1].pano != here;
    let n = nav.graph().out_degree(here);
    (arrived && n > 2).then(|| format!("There is a {n}-way intersection."))
}

/// All observations of state `index` on one line, joined by spaces as the reference joins
/// them: the intersection first, then `extra` (e.g. verbalized landmarks). None when empty.
pub fn observation_line(nav: &Navigator, index: usize, extra: &[String]) -> Option<String> {
    let parts: Vec<String> = intersection_line(nav, index)
        .into_iter()
        .chain(extra.iter().map(|e| e.trim().to_string()))
        .filter(|p| !p.is_empty())
        .collect();
    (!parts.is_empty()).then(|| parts.join(" "))
}

/// The observation line of the state a request asks about (the navigator's current one).
pub fn current_observation(req: &StepRequest, extra: &[String]) -> Option<String> {
    observation_line(req.navigator, req.navigator.states().len() - 1, extra)
}

/// The observation line, then the step number: the model continues with the action word.
/// `with_map_line` puts a "Map:" line (whose placeholder tokens the map embeddings replace)
/// first.
pub fn step_text(
    number: usize,
    observation: Option<&str>,
    with_map_line: bool,
) -> (String, String) {
    let mut before_map = String::new();
    let mut after_map = String::new();
    if with_map_line {
        before_map.push_str("Map:");
        after_map.push('\n');
    }
    if let Some(o) = observation {
        after_map.push_str(o);
        after_map.push('\n');
    }
    after_map.push_str(&format!("{number}."));
    (before_map, after_map)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nav::StreetGraph;

    #[test]
    fn prompts_number_steps_like_the_reference() {
        let h = episode_header(" Go left. ", DatasetName::Map2seq, None);
        assert!(
            h.ends_with("Navigation Instructions: \"Go left.\"\nAction Sequence:\n1. forward\n"),
            "{h}"
        );
        assert!(h.starts_with(SHARED_HEADER), "{h}");
        let h = episode_header(
            "Go.",
            DatasetName::Map2seq,
            Some("There is a 3-way intersection."),
        );
        assert!(
            h.ends_with("Action Sequence:\nThere is a 3-way intersection.\n1. forward\n"),
            "{h}"
        );
        let h = episode_header("Go.", DatasetName::Touchdown, Some("ignored"));
        assert!(h.ends_with("\"Go.\"\nAction Sequence:\n"), "{h}");
        assert_eq!(step_number(0, DatasetName::Map2seq), 2);
        assert_eq!(step_number(0, DatasetName::Touchdown), 1);
        let (a, b) = step_text(3, Some("There is a 4-way intersection."), false);
        assert_eq!(a + &b, "There is a 4-way intersection.\n3.");
        let (a, b) = step_text(4, None, true);
        assert_eq!((a.as_str(), b.as_str()), ("Map:", "\n4."));
    }

    #[test]
    fn observations_share_one_line_and_intersections_show_on_arrival() {
        // S -> C, where C is a 3-way intersection (S, N, E).
        let nodes = "S,0,0,0,seen\nC,0,1,0,seen\nN,0,2,0,seen\nE,0,1,1,seen\n";
        let links = "S,0,C\nC,180,S\nC,0,N\nN,180,C\nC,90,E\nE,270,C\n";
        let g = StreetGraph::parse("nodes", nodes, "links", links).unwrap();
        let mut nav = Navigator::new(&g, g.index_of("S").unwrap(), 0.0);
        assert_eq!(observation_line(&nav, 0, &[]), None);
        nav.step(Action::Forward);
        let seen = ["There is a bus on your left.".to_string()];
        assert_eq!(
            observation_line(&nav, 1, &seen).as_deref(),
            Some("There is a 3-way intersection. There is a bus on your left.")
        );
        nav.step(Action::Right); // turns in place at C: no second intersection line
        assert_eq!(nav.state().pano, g.index_of("C").unwrap());
        assert_eq!(observation_line(&nav, 2, &[]), None);
        assert_eq!(
            observation_line(&nav, 2, &seen).as_deref(),
            Some("There is a bus on your left.")
        );
        // A start at the intersection announces it (no previous state).
        let start = Navigator::new(&g, g.index_of("C").unwrap(), 0.0);
        assert_eq!(
            header_observation(&start, DatasetName::Map2seq).as_deref(),
            Some("There is a 3-way intersection.")
        );
        assert_eq!(header_observation(&start, DatasetName::Touchdown), None);
    }
}
