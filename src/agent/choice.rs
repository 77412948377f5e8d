//! Picking an action word with the LLM without ever producing an invalid action: the
//! candidates' token sequences form a prefix tree; tokens every remaining candidate shares are
//! fed without asking, and at each branch the child with the highest logit wins. With SmolLM2's
//! tokenizer the five action words start with five different tokens, so one forward decides;
//! a byte-level tokenizer branches after the shared leading space.
use crate::nav::Action;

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
