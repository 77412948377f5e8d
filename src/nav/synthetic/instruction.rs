//! Instructions written from a route's legs, in the manner of Map2seq's: one or two sentences
//! per leg saying which intersection to turn at and which way, then where to stop ("stop at
//! the second intersection", "stop 4 steps after it"). Intersections are counted as the agent's
//! observation lines announce them (arrival at a panorama with more than two out-edges) and
//! steps as panoramas moved, so every count is one the agent can check. No landmarks: there
//! are no panoramas to read them from, and a made-up shop name would teach the model to trust
//! names that are not there.
use crate::nav::Action;
use crate::rng::SplitMix64;

use super::facts::Leg;

const ORDINALS: [&str; 10] = [
    "first", "second", "third", "fourth", "fifth", "sixth", "seventh", "eighth", "ninth", "tenth",
];
const NUMBERS: [&str; 10] = [
    "one", "two", "three", "four", "five", "six", "seven", "eight", "nine", "ten",
];

fn pick<'a>(rng: &mut SplitMix64, options: &[&'a str]) -> &'a str {
    options[rng.below(options.len())]
}

/// "first", "second", … ("11th" beyond ten).
pub fn ordinal(n: usize) -> String {
    match n {
        1..=10 => ORDINALS[n - 1].to_string(),
        _ => format!("{n}th"),
    }
}

/// A count in words or digits (as Map2seq's writers mix them); digits beyond ten.
fn count(rng: &mut SplitMix64, n: usize) -> String {
    if (1..=10).contains(&n) && rng.below(2) == 0 {
        NUMBERS[n - 1].to_string()
    } else {
        n.to_string()
    }
}

fn plural(n: usize, word: &str) -> String {
    if n == 1 {
        word.to_string()
    } else {
        format!("{word}s")
    }
}

fn direction(a: Action) -> &'static str {
    match a {
        Action::Left => "left",
        _ => "right",
    }
}

fn capitalized(s: String) -> String {
    let mut c = s.chars();
    match c.next() {
        Some(f) => f.to_uppercase().collect::<String>() + c.as_str(),
        None => s,
    }
}

/// The instruction for `legs` (as [`super::facts::RouteFacts::legs`] gives them).
pub fn describe(legs: &[Leg], rng: &mut SplitMix64) -> String {
    let mut sentences = Vec::new();
    let mut previous_turn: Option<Action> = None;
    for leg in legs {
        match leg.turn {
            Some(turn) => {
                sentences.push(turn_sentence(
                    leg.intersections,
                    turn.direction,
                    previous_turn,
                    rng,
                ));
                previous_turn = Some(turn.direction);
            }
            None => sentences.push(stop_sentence(leg, previous_turn.is_some(), rng)),
        }
    }
    sentences
        .into_iter()
        .map(capitalized)
        .collect::<Vec<_>>()
        .join(" ")
}

/// Turn `dir` at the `nth` intersection of the leg.
fn turn_sentence(
    nth: usize,
    dir: Action,
    previous: Option<Action>,
    rng: &mut SplitMix64,
) -> String {
    let d = direction(dir);
    let first_leg = previous.is_none();
    let turn = match rng.below(3) {
        0 => format!("turn {d}"),
        1 => format!("make a {d}"),
        _ => format!("take a {d}"),
    };
    if nth == 1 {
        let at = if first_leg {
            pick(
                rng,
                &[
                    "the first intersection",
                    "the intersection",
                    "the first intersection you reach",
                ],
            )
        } else {
            pick(
                rng,
                &["the next intersection", "the following intersection"],
            )
        };
        let again = if previous == Some(dir) && rng.below(2) == 0 {
            " again"
        } else {
            ""
        };
        return match rng.below(3) {
            0 => format!(
                "{} to {at} and {turn}{again}.",
                pick(rng, &["go", "walk", "head straight"])
            ),
            1 => format!("at {at}, {turn}{again}."),
            _ => format!("{turn}{again} at {at}."),
        };
    }
    let through = nth - 1;
    match rng.below(3) {
        0 => format!(
            "go straight through {} {} and {turn} at the {} one.",
            count(rng, through),
            plural(through, "intersection"),
            ordinal(nth)
        ),
        1 => format!(
            "pass {} {}. At the {} intersection, {turn}.",
            count(rng, through),
            plural(through, "intersection"),
            ordinal(nth)
        ),
        _ => format!("{turn} at the {} intersection.", ordinal(nth)),
    }
}

/// Where the last leg stops.
fn stop_sentence(leg: &Leg, after_turn: bool, rng: &mut SplitMix64) -> String {
    let m = leg.intersections;
    let s = leg.steps_after_last_intersection;
    if m > 0 && s == 0 {
        let at = if m == 1 {
            if after_turn {
                "next".to_string()
            } else {
                "first".to_string()
            }
        } else {
            ordinal(m)
        };
        return match rng.below(3) {
            0 => format!("stop at the {at} intersection."),
            1 => format!("go on to the {at} intersection and stop there."),
            _ => format!("stop when you reach the {at} intersection."),
        };
    }
    if m > 0 {
        let steps = format!("{} {}", count(rng, s), plural(s, "step"));
        let nth = if m == 1 && after_turn {
            "next".to_string()
        } else {
            ordinal(m)
        };
        return match rng.below(3) {
            0 => format!(
                "go through {} {} and stop {steps} after {}.",
                count(rng, m),
                plural(m, "intersection"),
                if m == 1 { "it" } else { "the last one" }
            ),
            1 => format!("pass the {nth} intersection and stop {steps} later."),
            _ => format!(
                "continue through {} {}, then go {steps} more and stop.",
                count(rng, m),
                plural(m, "intersection"),
            ),
        };
    }
    let steps = format!("{} {}", count(rng, s), plural(s, "step"));
    match rng.below(3) {
        0 if after_turn => format!("stop {steps} after turning."),
        0 | 1 => format!("go forward {steps} and stop."),
        _ => format!("walk {steps} and stop."),
    }
}
