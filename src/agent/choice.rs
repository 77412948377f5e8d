//! How the LLM's next-token logits become an action, by one of two rules ([`DecisionRule`]).
//!
//! VELMA's rule (the default): the argmax over the whole vocabulary is decoded and read as a
//! word the way the reference reads it ([`velma_action`]); a word that is no action counts as
//! forward. The constrained rule never produces an invalid word: the five action words' token
//! sequences form a prefix tree; tokens every remaining candidate shares are fed without
//! asking, and at each branch the child with the highest logit wins. With SmolLM2's tokenizer
//! the five action words start with five different tokens, so one forward decides; a
//! byte-level tokenizer branches after the shared leading space.
use crate::nav::Action;

/// Which rule turns logits into an action.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum DecisionRule {
    /// The reference's: the most likely next token over the whole vocabulary, read as a word.
    #[default]
    Velma,
    /// The most likely of the five action words (a prefix tree over their tokens).
    Constrained,
}

/// The reference's reading of one generated token's text (VELMA `run_inference_*.py`
/// `query_func` then `Agent.extract_next_action` and `BaseNavigator.validate_action`, read for
/// behaviour only). A leading space is added when missing; exactly " turn" is turn_around
/// (the first token of " turn_around" in LLaMA's vocabulary); otherwise the first
/// whitespace-separated word, lower-cased, is an action word as it is or after dropping every
/// non-letter ("left." is left, "turnaround" is turn_around). Anything else, including an empty
/// or all-space token and "turn" spelled otherwise (" Turn", "turn."; the reference then looks
/// for a second word, finds none and falls back), is forward. The navigator validates after.
pub fn velma_action(token_text: &str) -> Action {
    velma_word(token_text).unwrap_or(Action::Forward)
}

/// The action [`velma_action`] reads from a token's text, or None for a word that is no
/// action (which the reference takes as forward).
pub fn velma_word(token_text: &str) -> Option<Action> {
    let spaced = if token_text.starts_with(' ') {
        token_text.to_string()
    } else {
        format!(" {token_text}")
    };
    if spaced == " turn" {
        return Some(Action::TurnAround);
    }
    let word = spaced.split_whitespace().next()?.to_lowercase();
    if let Some(a) = action_word(&word) {
        return Some(a);
    }
    let letters: String = word.chars().filter(|c| c.is_alphabetic()).collect();
    match letters.as_str() {
        "turnaround" => Some(Action::TurnAround),
        other => action_word(other),
    }
}

fn action_word(word: &str) -> Option<Action> {
    Action::ALL.into_iter().find(|a| a.as_str() == word)
}

/// The highest logit's token id (ties to the lowest id, like torch.argmax).
pub fn argmax(logits: &[f32]) -> Option<u32> {
    let mut best: Option<(usize, f32)> = None;
    for (i, &x) in logits.iter().enumerate() {
        if best.is_none_or(|(_, b)| x > b) {
            best = Some((i, x));
        }
    }
    best.map(|(i, _)| i as u32)
}

#[derive(Clone, Debug)]
pub struct ActionChoices {
    /// (action, its tokens as they follow the step number), e.g. " forward".
    candidates: Vec<(Action, Vec<u32>)>,
}

/// Where a decision stands for one episode.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Progress {
    /// Feed these tokens, then choose among `options` with the next logits.
    Branch { feed: Vec<u32>, options: Vec<u32> },
    /// One candidate is left; `rest` are its tokens not fed yet.
    Decided { action: Action, rest: Vec<u32> },
}

impl ActionChoices {
    pub fn new(candidates: Vec<(Action, Vec<u32>)>) -> Result<Self, String> {
        for (i, (a, t)) in candidates.iter().enumerate() {
            if t.is_empty() {
                return Err(format!("action {a:?} tokenizes to nothing"));
            }
            for (b, u) in &candidates[..i] {
                if u.starts_with(t) || t.starts_with(u) {
                    return Err(format!(
                        "actions {a:?} and {b:?} tokenize so one is a prefix of the other"
                    ));
                }
            }
        }
        Ok(Self { candidates })
    }

    /// The tokens of `action`'s word (empty if it is no candidate).
    pub fn tokens_of(&self, action: Action) -> &[u32] {
        self.candidates
            .iter()
            .find(|(a, _)| *a == action)
            .map_or(&[], |(_, t)| t.as_slice())
    }

    pub fn longest(&self) -> usize {
        self.candidates
            .iter()
            .map(|(_, t)| t.len())
            .max()
            .unwrap_or(0)
    }

    /// After `chosen` tokens (a prefix of some candidate), what comes next.
    pub fn progress(&self, chosen: &[u32]) -> Progress {
        let alive: Vec<&(Action, Vec<u32>)> = self
            .candidates
            .iter()
            .filter(|(_, t)| t.starts_with(chosen))
            .collect();
        assert!(
            !alive.is_empty(),
            "chosen tokens {chosen:?} are no candidate's prefix"
        );
        if alive.len() == 1 {
            return Progress::Decided {
                action: alive[0].0,
                rest: alive[0].1[chosen.len()..].to_vec(),
            };
        }
        // Extend by the tokens every live candidate shares (no candidate is another's prefix,
        // so each has a token at the first depth where they differ).
        let mut depth = chosen.len();
        while alive.iter().all(|(_, t)| t[depth] == alive[0].1[depth]) {
            depth += 1;
        }
        let mut options: Vec<u32> = alive.iter().map(|(_, t)| t[depth]).collect();
        options.sort();
        options.dedup();
        Progress::Branch {
            feed: alive[0].1[chosen.len()..depth].to_vec(),
            options,
        }
    }

    /// The option with the highest logit (ties to the lowest token id).
    pub fn pick(options: &[u32], logits: &[f32]) -> u32 {
        *options
            .iter()
            .max_by(|a, b| {
                logits[**a as usize]
                    .total_cmp(&logits[**b as usize])
                    .then(b.cmp(a))
            })
            .expect("a branch has options")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn velma_reads_generated_words_like_the_reference() {
        let cases = [
            (" forward", Action::Forward),
            ("forward", Action::Forward),
            (" left", Action::Left),
            (" Left", Action::Left),
            ("right", Action::Right),
            (" stop", Action::Stop),
            (" STOP", Action::Stop),
            (" turn_around", Action::TurnAround),
            (" turn", Action::TurnAround),
            ("turn", Action::TurnAround),
            (" turnaround", Action::TurnAround),
            (" left.", Action::Left),
            (" right,", Action::Right),
            // "turn" spelled otherwise: the reference looks for a second word and falls back.
            (" Turn", Action::Forward),
            (" turn.", Action::Forward),
            // No action word.
            (" the", Action::Forward),
            (" lefty", Action::Forward),
            (" turn_left", Action::Forward),
            ("3", Action::Forward),
            ("\n", Action::Forward),
            (" ", Action::Forward),
            ("", Action::Forward),
        ];
        for (text, want) in cases {
            assert_eq!(velma_action(text), want, "{text:?}");
        }
        assert_eq!(velma_word(" forward"), Some(Action::Forward));
        assert_eq!(velma_word(" the"), None);
        assert_eq!(velma_word(" Turn"), None);
        assert_eq!(argmax(&[0.5, 2.0, -1.0, 2.0]), Some(1));
        assert_eq!(argmax(&[f32::NEG_INFINITY, -3.0]), Some(1));
        assert_eq!(argmax(&[]), None);
    }

    #[test]
    fn shared_prefixes_are_fed_and_branches_decide() {
        // A byte-level tokenizer: " f..." " l..." share the space (token 32).
        let c = ActionChoices::new(vec![
            (Action::Forward, vec![32, 102, 111]),
            (Action::Left, vec![32, 108]),
            (Action::TurnAround, vec![32, 116, 97]),
            (Action::Stop, vec![32, 116, 111]),
        ])
        .unwrap();
        assert_eq!(
            c.progress(&[]),
            Progress::Branch {
                feed: vec![32],
                options: vec![102, 108, 116]
            }
        );
        assert_eq!(
            c.progress(&[32, 102]),
            Progress::Decided {
                action: Action::Forward,
                rest: vec![111]
            }
        );
        assert_eq!(
            c.progress(&[32, 116]),
            Progress::Branch {
                feed: vec![],
                options: vec![97, 111]
            }
        );
        let mut logits = vec![0.0; 200];
        logits[108] = 2.0;
        logits[116] = 1.0;
        assert_eq!(ActionChoices::pick(&[102, 108, 116], &logits), 108);
        assert!(
            ActionChoices::new(vec![(Action::Left, vec![1]), (Action::Right, vec![1, 2])]).is_err()
        );
    }
}
