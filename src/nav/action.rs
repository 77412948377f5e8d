//! The five navigation actions and the spellings agents use for them.
use serde::{Deserialize, Serialize};

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Action {
    Forward,
    Left,
    Right,
    Stop,
    TurnAround,
}

impl Action {
    pub const ALL: [Action; 5] = [
        Action::Forward,
        Action::Left,
        Action::Right,
        Action::Stop,
        Action::TurnAround,
    ];

    /// Maps an agent's word to an action like the reference: `turn left`/`turn_left` -> left,
    /// `turn around`/`turnaround` -> turn_around, …; any unknown word becomes forward.
    pub fn parse(word: &str) -> Action {
        let w = word.trim().to_ascii_lowercase();
        match w.as_str() {
            "forward" => Action::Forward,
            "left" | "turn_left" | "turn left" => Action::Left,
            "right" | "turn_right" | "turn right" => Action::Right,
            "stop" => Action::Stop,
            "turn_around" | "turnaround" | "turn around" => Action::TurnAround,
            _ => Action::Forward,
        }
    }

    pub fn as_str(self) -> &'static str {
        match self {
            Action::Forward => "forward",
            Action::Left => "left",
            Action::Right => "right",
            Action::Stop => "stop",
            Action::TurnAround => "turn_around",
        }
    }
}

impl std::fmt::Display for Action {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}
