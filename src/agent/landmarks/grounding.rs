//! Parsing the extractor's output into phrases and keeping those grounded in the instruction
//! (see the module header of agent::landmarks).

use std::collections::HashSet;

/// Phrases longer than this are sentences copied from the instruction, not landmarks.
pub const MAX_PHRASE_WORDS: usize = 6;

const ARTICLES: &[&str] = &["a", "an", "the"];

/// Words that carry no landmark content (besides articles).
const STOP_WORDS: &[&str] = &[
    "a", "an", "the", "of", "on", "in", "at", "to", "by", "with", "and", "or", "your", "you",
    "its", "is", "are", "there", "that", "this", "some", "for", "from", "as",
];

/// Street structure and route words: a phrase made only of these is not a landmark.
#[rustfmt::skip]
const NAV_WORDS: &[&str] = &[
    "double", "triple", "3-way", "4-way", "merge", "bend", "lane", "crosswalk", "signal",
    "stoplight", "stoplights", "intersections", "blocks", "corners", "streets", "roads",
    "exit", "hand",
    "intersection",
    "t-intersection",
    "light",
    "lights",
    "traffic",
    "corner",
    "block",
    "street",
    "road",
    "avenue",
    "turn",
    "left",
    "right",
    "straight",
    "end",
    "side",
    "stop",
    "step",
    "steps",
    "way",
    "next",
    "first",
    "second",
    "third",
    "fourth",
    "fifth",
    "one",
    "two",
    "three",
    "four",
    "five",
    "set",
    "far",
    "near",
    "middle",
    "half",
    "few",
    "couple",
    "ahead",
    "front",
    "behind",
    "forward",
    "following",
    "another",
    "other",
    "same",
    "none",
    "landmarks",
    "landmark",
    "instruction",
    "go",
    "head",
    "walk",
    "pass",
    "continue",
];

/// Lowercase words of `text`: letters, digits, apostrophes (curly ones straightened), `&` and
/// inner hyphens; everything else separates.
pub fn words(text: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut cur = String::new();
    for ch in text.chars() {
        let c = match ch {
            '\u{2019}' | '\u{2018}' | '`' => '\'',
            c => c,
        };
        if c.is_alphanumeric() || c == '\'' || c == '&' || c == '-' {
            cur.extend(c.to_lowercase());
        } else if !cur.is_empty() {
            out.push(std::mem::take(&mut cur));
        }
    }
    if !cur.is_empty() {
        out.push(cur);
    }
    out.into_iter()
        .map(|w| w.trim_matches(|c| c == '\'' || c == '-').to_string())
        .filter(|w| !w.is_empty())
        .collect()
}

/// Words of `phrase` that must appear in the instruction: all but stop words.
pub fn content_words(phrase: &str) -> Vec<String> {
    words(phrase)
        .into_iter()
        .filter(|w| !STOP_WORDS.contains(&w.as_str()))
        .collect()
}

/// A word without a trailing possessive or plural `s`, so "bagels" matches "bagel".
fn stem(w: &str) -> &str {
    let w = w.strip_suffix("'s").unwrap_or(w);
    let w = w.strip_suffix('\'').unwrap_or(w);
    if w.len() > 3 {
        w.strip_suffix('s').unwrap_or(w)
    } else {
        w
    }
}

/// Whether `phrase` is a landmark grounded in `instruction`: it has a content word that is not
/// navigation vocabulary (nor a number or ordinal such as "2nd"), at most [`MAX_PHRASE_WORDS`] words, and every content word occurs
/// in the instruction (up to a plural or possessive `s`).
pub fn grounded(phrase: &str, instruction: &str) -> bool {
    let content = content_words(phrase);
    if content.is_empty() || words(phrase).len() > MAX_PHRASE_WORDS {
        return false;
    }
    let nav = |w: &str| {
        NAV_WORDS.contains(&w)
            || w.trim_end_matches(|c: char| c.is_ascii_alphabetic())
                .chars()
                .all(|c| c.is_ascii_digit())
                && w.chars().next().is_some_and(|c| c.is_ascii_digit())
    };
    if content.iter().all(|w| nav(w)) {
        return false;
    }
    let have: HashSet<String> = words(instruction)
        .iter()
        .map(|w| stem(w).to_string())
        .collect();
    content.iter().all(|w| have.contains(stem(w)))
}

/// Drop a leading article, wrapping quotes and surrounding punctuation.
fn clean_phrase(p: &str) -> String {
    let mut p = p.trim().trim_matches(|c: char| {
        c.is_whitespace() || matches!(c, '"' | '`' | '*' | '.' | ':' | '(' | ')' | '[' | ']')
    });
    // Single quotes only as a pair: "Dunkin'" keeps its apostrophe.
    while p.len() > 1 && p.starts_with('\'') && p.ends_with('\'') {
        p = p[1..p.len() - 1].trim();
    }
    let mut parts = p.splitn(2, char::is_whitespace);
    let first = parts.next().unwrap_or("");
    let rest = parts.next().unwrap_or("");
    let p = if ARTICLES.contains(&first.to_lowercase().as_str()) && !rest.is_empty() {
        rest.trim()
    } else {
        p
    };
    trim_context(&p.split_whitespace().collect::<Vec<_>>().join(" "))
}

/// Drop route context the model copies around a landmark: a trailing "on your left" / "to the
/// right" and a leading "light with" / "corner with".
fn trim_context(p: &str) -> String {
    let mut w: Vec<&str> = p.split(' ').collect();
    let lower = |s: &str| s.to_lowercase();
    loop {
        let n = w.len();
        if n >= 3 && matches!(lower(w[n - 1]).as_str(), "left" | "right" | "side") {
            let mut k = n - 1;
            if lower(w[k]) == "side" && k >= 3 {
                k -= 1;
            }
            if k >= 2
                && matches!(lower(w[k - 1]).as_str(), "the" | "your")
                && matches!(lower(w[k - 2]).as_str(), "on" | "to" | "at")
                && k - 2 >= 1
            {
                w.truncate(k - 2);
                continue;
            }
        }
        break;
    }
    if w.len() >= 3
        && matches!(
            lower(w[0]).as_str(),
            "light" | "lights" | "corner" | "intersection"
        )
        && lower(w[1]) == "with"
    {
        w.drain(..2);
        if w.len() >= 2 && ARTICLES.contains(&lower(w[0]).as_str()) {
            w.remove(0);
        }
    }
    w.join(" ")
}

/// Drop phrases whose words run inside a longer phrase of the list ("Simply" beside "Simply
/// Bakery"): the model often names a landmark twice, the second time shortened.
fn drop_subphrases(phrases: Vec<String>) -> Vec<String> {
    let norm: Vec<Vec<String>> = phrases.iter().map(|p| words(p)).collect();
    let inside =
        |a: &[String], b: &[String]| a.len() < b.len() && b.windows(a.len()).any(|win| win == a);
    phrases
        .iter()
        .enumerate()
        .filter(|(i, _)| {
            !norm
                .iter()
                .any(|o| !norm[*i].is_empty() && inside(&norm[*i], o))
        })
        .map(|(_, p)| p.clone())
        .collect()
}

/// Strip a list marker: "1.", "2)", "(3)", "-", "*", "•".
fn strip_marker(line: &str) -> &str {
    let t = line.trim_start();
    let t = t.trim_start_matches(['-', '*', '•', '+']).trim_start();
    let digits = t.chars().take_while(|c| c.is_ascii_digit()).count();
    if digits > 0 {
        let rest = &t[digits..];
        if let Some(r) = rest.strip_prefix('.').or_else(|| rest.strip_prefix(')')) {
            return r.trim_start();
        }
    }
    if let Some(r) = t.strip_prefix('(') {
        let d = r.chars().take_while(|c| c.is_ascii_digit()).count();
        if d > 0 {
            if let Some(r2) = r[d..].strip_prefix(')') {
                return r2.trim_start();
            }
        }
    }
    t
}

/// Case-insensitive label prefix such as "Landmarks:".
fn strip_label<'a>(line: &'a str, label: &str) -> Option<&'a str> {
    let t = line.trim_start();
    if t.len() >= label.len() && t[..label.len()].eq_ignore_ascii_case(label) {
        Some(t[label.len()..].trim_start_matches(':').trim_start())
    } else {
        None
    }
}

/// The landmark phrases of a model output, deduplicated (case-insensitively, first spelling
/// kept) in order, a phrase inside a longer one of the list dropped. Reads `Landmarks: a; b`, comma lists, numbered or bulleted lines; stops at a
/// blank line after the list or at a line that starts a new example (`Instruction:`); drops
/// "none", list markers, leading articles and wrapping quotes. No grounding filter here.
pub fn parse_landmarks(output: &str) -> Vec<String> {
    let mut out: Vec<String> = Vec::new();
    let mut seen = HashSet::new();
    let mut started = false;
    for raw_line in output.lines() {
        let line = raw_line.trim();
        if line.is_empty() {
            if started {
                break;
            }
            continue;
        }
        if strip_label(line, "instruction").is_some() || line.starts_with("<|") {
            break;
        }
        let line = strip_label(line, "landmarks").unwrap_or(line);
        let line = strip_marker(line);
        started = true;
        for piece in line.split([';', ',', '|']) {
            let p = clean_phrase(strip_marker(piece));
            let key = p.to_lowercase();
            if p.is_empty() || matches!(key.as_str(), "none" | "n/a" | "no landmarks") {
                continue;
            }
            if seen.insert(key) {
                out.push(p);
            }
        }
    }
    drop_subphrases(out)
}

/// The parsed phrases of `output` split into those grounded in `instruction` and the dropped.
pub fn filter_grounded(phrases: Vec<String>, instruction: &str) -> (Vec<String>, Vec<String>) {
    phrases.into_iter().partition(|p| grounded(p, instruction))
}

/// Phrase normalisation for comparing lists: lowercase content words without a plural or
/// possessive `s`, joined by spaces (so "a Florist" equals "florist", "bike rentals" equals
/// "the bike rental").
pub fn normalize(phrase: &str) -> String {
    content_words(phrase)
        .iter()
        .map(|w| stem(w).to_string())
        .collect::<Vec<_>>()
        .join(" ")
}
