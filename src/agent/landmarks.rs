//! The paper's text extractor for landmarks (module 1): a frozen LLM, prompted with one of 10
//! few-shot prompt sets of 3 worked examples each, run once per instruction before
//! navigation; its output parsed into a list of phrases, filtered to phrases grounded in the
//! instruction, and cached on disk. Also the VELMA landmark file format
//! (`landmarks/map2seq/5shot_unfiltered.json`), read and written.
//!
//! Prompt format (chosen for SmolLM2-135M-Instruct by trying four on real Map2seq
//! instructions): a plain completion, no chat template. Each worked example is
//! `Instruction: <text>\nLandmarks: <a>; <b>; <c>\n\n` (`Landmarks: none` when there are none)
//! and the prompt ends with `Instruction: <query>\nLandmarks:`. One line with `;` separators
//! keeps generations short (a few tokens per landmark; the greedy decode stops at the first
//! newline). In ChatML turns the 135M model padded its answers with route fragments ("stop at
//! the following light"), with one chat message holding all examples it repeated the examples'
//! landmarks, and with VELMA's numbered lists it invented landmarks ("subway station",
//! "airport"); the plain one-line format gave the cleanest lists. The worked examples copy
//! landmark spans from the instruction word for word (no added articles), which is what the
//! grounding filter keeps. The few-shot part of the prompt is the same for every instruction
//! of a set, so its KV cache is computed once per set and copied into each batch slot (a
//! batch mixes sets freely).
//!
//! Grounding filter ([`grounded`]): a tiny model sometimes invents landmarks or echoes parts of
//! the examples, so a phrase is kept only when every content word of it (lowercase, articles,
//! stop words and punctuation removed, a plural `s` ignored) occurs as a word of the
//! instruction, and when it is not only navigation vocabulary ("the intersection", "next
//! light"). Phrases of more than [`MAX_PHRASE_WORDS`] words are dropped as sentences.
//!
//! Prompt set choice: the paper runs the extractor once per instruction; which of the 10 sets
//! an instruction gets is fixed by a hash of its text ([`PromptChoice::ByInstruction`]), so the
//! sets are all used and a rerun picks the same one; [`PromptChoice::Fixed`] pins one.
use std::collections::{BTreeMap, HashMap, HashSet};
use std::path::{Path, PathBuf};
use std::time::Instant;

use crate::gpu::Recorder;
use crate::model::error::{ModelError, ModelResult};
use crate::model::llama::sampling::argmax;
use crate::model::llama::{Llama, LlamaCache, LogitRows, SeqInput};

/// One worked example: an instruction and the landmarks a person extracted from it.
#[derive(Clone, Copy, Debug)]
pub struct FewShotExample {
    pub instruction: &'static str,
    pub landmarks: &'static [&'static str],
}

const fn ex(instruction: &'static str, landmarks: &'static [&'static str]) -> FewShotExample {
    FewShotExample {
        instruction,
        landmarks,
    }
}

/// The 10 prompt sets of 3 worked examples, written for this project (Manhattan-style routes;
/// businesses, buildings and street furniture count as landmarks, street structure such as
/// lights, intersections and blocks does not).
pub const PROMPT_SETS: [[FewShotExample; 3]; 10] = [
    [
        ex("Go straight to the light and turn left. Pass a Duane Reade on your right and continue through two more lights. Turn right at the intersection with Luigi's Pizza on the corner. Stop next to the mailbox in front of the post office.",
            &["Duane Reade", "Luigi's Pizza", "mailbox", "post office"]),
        ex("Turn around and head to the end of the block. Make a left and walk past the playground on your left. Stop when you reach the bus shelter just before the next light.",
            &["playground", "bus shelter"]),
        ex("Walk forward through three intersections and make a right at the fourth. Stop halfway down the block.",
            &[]),
    ],
    [
        ex("Head toward the scaffolding and turn right at the first light. Continue past Chase Bank and the Citi Bike dock on the left. At the next intersection turn left, and stop in front of the Thai restaurant.",
            &["scaffolding", "Chase Bank", "Citi Bike dock", "Thai restaurant"]),
        ex("Go straight until you see a parking garage on your right, then turn left at the light. Stop just past the hydrant.",
            &["parking garage", "hydrant"]),
        ex("Turn right at the first intersection. Go through the next light, passing Best Buy on the corner, and stop at the entrance of the subway station.",
            &["Best Buy", "subway station"]),
    ],
    [
        ex("With the church behind you, walk to the light and turn left. Continue two blocks and turn right where Dunkin' is on the corner. Stop across from the dry cleaner.",
            &["church", "Dunkin'", "dry cleaner"]),
        ex("Move forward to the T-intersection and turn right. Go straight through four lights and stop at the end of the block.",
            &[]),
        ex("Follow the road under the bridge and turn left at the next light. Walk past the gas station and stop by the yellow fire hydrant on your right.",
            &["bridge", "gas station", "yellow fire hydrant"]),
    ],
    [
        ex("Go to the intersection with Whole Foods on the far right corner and make a left. Pass the newsstand on your left, then turn right at the light. Stop in front of the Bank of America ATM.",
            &["Whole Foods", "newsstand", "Bank of America ATM"]),
        ex("Walk ahead until the street ends and turn left. At the second light, with Le Pain Quotidien on the left, turn right. Stop next to the bench.",
            &["Le Pain Quotidien", "bench"]),
        ex("Turn left at the light in front of you. Go straight past the school on the right and the basketball court on the left. Stop when the hotel is on your right.",
            &["school", "basketball court", "hotel"]),
    ],
    [
        ex("Head down the block and turn right at the first light. Keep going past the construction site and turn left when you see the CVS. Stop in front of the laundromat.",
            &["construction site", "CVS", "laundromat"]),
        ex("Go straight through the next light. At the following intersection, turn left and walk half a block. Stop there.",
            &[]),
        ex("Proceed to the light with Shake Shack on your left and turn right. Walk under the green awning and stop at the flower shop.",
            &["Shake Shack", "green awning", "flower shop"]),
    ],
    [
        ex("Start with the museum on your left and go straight. Turn left at the second light. Pass the food truck and stop at the corner with the pharmacy.",
            &["museum", "food truck", "pharmacy"]),
        ex("Walk to the end of the street and make a right. At the light with TD Bank, make a left. Stop just after the bus stop.",
            &["TD Bank", "bus stop"]),
        ex("Turn right and go through two intersections. Turn left at the third and stop in the middle of the block with the large glass building on your right.",
            &["large glass building"]),
    ],
    [
        ex("Go forward and turn left at the light where the Gap store is. Pass the fountain in the plaza and turn right at the next intersection. Stop at the taxi stand.",
            &["Gap store", "fountain", "plaza", "taxi stand"]),
        ex("Head straight for three blocks, then turn right. Walk about ten steps and stop.",
            &[]),
        ex("Turn around and go to the light. Make a right at the corner with the deli and continue past the police station. Stop at the intersection with Sephora ahead.",
            &["deli", "police station", "Sephora"]),
    ],
    [
        ex("Continue straight past the hospital entrance and turn right at the light. Go past Pret A Manger and turn left at the next corner. Stop next to the red phone booth.",
            &["hospital entrance", "Pret A Manger", "red phone booth"]),
        ex("Walk forward with the river on your right until the light, then turn left. Stop in front of the parking lot.",
            &["river", "parking lot"]),
        ex("Make a left at the intersection ahead. Go through the light, passing a small garden on your right, and stop before the Verizon store.",
            &["small garden", "Verizon store"]),
    ],
    [
        ex("Go straight and take the second right. You will pass Trader Joe's on your left. At the light with the scaffolding, turn left and stop by the trash cans outside the bakery.",
            &["Trader Joe's", "scaffolding", "trash cans", "bakery"]),
        ex("Turn left at the first light, then right at the next one. Stop a few steps after the intersection.",
            &[]),
        ex("Head to the light and turn right onto the avenue. Pass the movie theater and stop across from the Apple Store.",
            &["movie theater", "Apple Store"]),
    ],
    [
        ex("Walk toward the clock tower and make a left at the light. Go past the Chinese restaurant and the hardware store. Turn right at the end of the block and stop at the bus stop.",
            &["clock tower", "Chinese restaurant", "hardware store", "bus stop"]),
        ex("Go ahead until you pass under the elevated train tracks, then turn right at the light. Stop in front of the Rite Aid.",
            &["elevated train tracks", "Rite Aid"]),
        ex("Turn right at the intersection. Continue straight past two lights and stop in the middle of the next block.",
            &[]),
    ],
];

/// Bump when the prompt text or format changes: it is part of every cache key.
pub const PROMPT_FORMAT_VERSION: u32 = 1;

/// Phrases longer than this are sentences copied from the instruction, not landmarks.
pub const MAX_PHRASE_WORDS: usize = 6;

/// Default generation budget: enough for about eight landmarks on one line.
pub const DEFAULT_MAX_TOKENS: usize = 40;

fn format_answer(landmarks: &[&str]) -> String {
    if landmarks.is_empty() {
        "Landmarks: none".to_string()
    } else {
        format!("Landmarks: {}", landmarks.join("; "))
    }
}

/// The few-shot part of prompt set `set`: its three worked examples.
pub fn prompt_prefix(set: usize) -> String {
    let mut p = String::new();
    for e in &PROMPT_SETS[set % PROMPT_SETS.len()] {
        p.push_str(&format!(
            "Instruction: {}\n{}\n\n",
            e.instruction,
            format_answer(e.landmarks)
        ));
    }
    p
}

/// The query part: the instruction to extract from, the answer label last.
pub fn prompt_query(instruction: &str) -> String {
    let one_line = instruction.split_whitespace().collect::<Vec<_>>().join(" ");
    format!("Instruction: {one_line}\nLandmarks:")
}

/// The whole prompt text of `set` for `instruction`.
pub fn prompt_text(set: usize, instruction: &str) -> String {
    prompt_prefix(set) + &prompt_query(instruction)
}

/// The prompt of `set` with `{}` where the instruction goes (the `prompt_template` field of
/// the VELMA file).
pub fn prompt_template(set: usize) -> String {
    prompt_text(set, "{}")
}

/// 64-bit FNV-1a: a stable hash (std's hasher may change between Rust releases), for cache
/// keys and the prompt-set choice.
pub fn fnv1a64(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in bytes {
        h ^= b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

/// Which prompt set an instruction gets.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PromptChoice {
    /// One of the 10, fixed by a hash of the instruction text.
    ByInstruction,
    /// Always this one (0..10).
    Fixed(usize),
}

impl PromptChoice {
    pub fn set_for(self, instruction: &str) -> usize {
        match self {
            PromptChoice::ByInstruction => {
                (fnv1a64(instruction.trim().as_bytes()) % PROMPT_SETS.len() as u64) as usize
            }
            PromptChoice::Fixed(k) => k % PROMPT_SETS.len(),
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Parsing and filtering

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

// ---------------------------------------------------------------------------------------------
// Extraction

#[derive(Clone, Debug)]
pub struct ExtractorConfig {
    pub max_tokens: usize,
    /// Instructions generated together (one forward per step for the batch).
    pub batch: usize,
    pub prompt: PromptChoice,
    /// Folder of the on-disk cache; None = no cache.
    pub cache_dir: Option<PathBuf>,
    /// Apply the grounding filter (on by default).
    pub filter: bool,
}

impl Default for ExtractorConfig {
    fn default() -> Self {
        Self {
            max_tokens: DEFAULT_MAX_TOKENS,
            batch: 8,
            prompt: PromptChoice::ByInstruction,
            cache_dir: None,
            filter: true,
        }
    }
}

/// One instruction's extraction.
#[derive(Clone, Debug)]
pub struct Extracted {
    pub id: String,
    pub instruction: String,
    pub prompt_set: usize,
    /// The model's text (from the cache when `cached`).
    pub raw: String,
    /// The phrases kept.
    pub landmarks: Vec<String>,
    /// Parsed phrases the grounding filter dropped.
    pub dropped: Vec<String>,
    pub cached: bool,
}

#[derive(Clone, Debug, Default)]
pub struct ExtractionStats {
    pub instructions: usize,
    pub cached: usize,
    pub generated_tokens: usize,
    pub prompt_tokens: usize,
    pub secs: f64,
}

/// The extractor: a frozen LLM with a tokenizer, its file name (for the cache) and a config.
pub struct LandmarkExtractor<'m> {
    llm: &'m Llama,
    model_name: String,
    config: ExtractorConfig,
    stop: Vec<u32>,
}

/// On-disk cache: `<dir>/<model file name>.json` = `{"model", "entries": {key: raw output}}`;
/// the key is `set<k>-<hash of prompt format, set and max_tokens>-<hash of instruction>`. The raw
/// text is stored, so parser or filter changes apply to cached entries too.
struct DiskCache {
    path: PathBuf,
    model: String,
    entries: BTreeMap<String, String>,
    dirty: bool,
}

impl DiskCache {
    fn open(dir: &Path, model: &str) -> ModelResult<DiskCache> {
        let safe: String = model
            .chars()
            .map(|c| {
                if c.is_alphanumeric() || "-_.".contains(c) {
                    c
                } else {
                    '_'
                }
            })
            .collect();
        let path = dir.join(format!("{safe}.json"));
        let mut entries = BTreeMap::new();
        if path.exists() {
            let text = std::fs::read_to_string(&path).map_err(|e| ModelError::Io {
                path: path.clone(),
                source: e,
            })?;
            // A cache that does not parse is rebuilt rather than failing the run.
            if let Ok(v) = serde_json::from_str::<serde_json::Value>(&text) {
                if let Some(obj) = v.get("entries").and_then(|e| e.as_object()) {
                    for (k, v) in obj {
                        if let Some(s) = v.as_str() {
                            entries.insert(k.clone(), s.to_string());
                        }
                    }
                }
            }
        }
        Ok(DiskCache {
            path,
            model: model.to_string(),
            entries,
            dirty: false,
        })
    }

    fn save(&mut self) -> ModelResult<()> {
        if !self.dirty {
            return Ok(());
        }
        let io = |e| ModelError::Io {
            path: self.path.clone(),
            source: e,
        };
        if let Some(dir) = self.path.parent() {
            std::fs::create_dir_all(dir).map_err(io)?;
        }
        let v = serde_json::json!({ "model": self.model, "entries": self.entries });
        let tmp = self.path.with_extension("json.tmp");
        std::fs::write(&tmp, serde_json::to_string_pretty(&v).expect("json")).map_err(io)?;
        std::fs::rename(&tmp, &self.path).map_err(io)?;
        self.dirty = false;
        Ok(())
    }
}

impl<'m> LandmarkExtractor<'m> {
    /// `model_path`: the file or folder the LLM was loaded from (its file name keys the cache).
    pub fn new(llm: &'m Llama, model_path: &Path, config: ExtractorConfig) -> ModelResult<Self> {
        let tok = llm.tokenizer.as_ref().ok_or_else(|| {
            ModelError::Invalid("the landmark extractor needs a model with a tokenizer".into())
        })?;
        let mut stop: Vec<u32> = llm.config.eos.clone();
        stop.extend(tok.eos.iter().copied());
        // Any token holding a newline (byte-level `Ċ`) ends the one-line answer.
        stop.extend(
            tok.inner
                .get_vocab(true)
                .iter()
                .filter(|(t, _)| t.contains('\u{010A}') || t.contains('\n') || t == &"<|im_end|>")
                .map(|(_, &id)| id),
        );
        stop.sort_unstable();
        stop.dedup();
        let model_name = model_path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|| model_path.display().to_string());
        Ok(Self {
            llm,
            model_name,
            config,
            stop,
        })
    }

    pub fn config(&self) -> &ExtractorConfig {
        &self.config
    }

    /// Token ids of `text` without bos (a continuation of the prefix).
    fn encode_plain(&self, text: &str) -> ModelResult<Vec<u32>> {
        let tok = self.llm.tokenizer.as_ref().expect("checked in new");
        Ok(tok
            .inner
            .encode(text, false)
            .map_err(|e| ModelError::Tokenizer(e.to_string()))?
            .get_ids()
            .to_vec())
    }

    /// Greedy continuations of `prefixes[s]` (one-sequence caches) + `queries[s]`, all
    /// slots stepping together: each prefix's rows are copied into its slot, then one forward
    /// per step for the batch, until a stop token or `max_tokens`.
    fn generate_after(
        &self,
        prefixes: &[&LlamaCache],
        queries: &[Vec<u32>],
    ) -> ModelResult<Vec<Vec<u32>>> {
        let llm = self.llm;
        let b = queries.len();
        let max_len = prefixes
            .iter()
            .zip(queries)
            .map(|(p, q)| p.lens()[0] + q.len())
            .max()
            .unwrap_or(0)
            + self.config.max_tokens;
        let mut cache = llm.new_cache(b, max_len)?;
        let mut rec = Recorder::new(&llm.gpu);
        for (slot, p) in prefixes.iter().enumerate() {
            cache.copy_sequence(&mut rec, p, 0, slot)?;
        }
        rec.submit();
        let inputs: Vec<SeqInput> = queries.iter().map(|q| SeqInput::tokens(q)).collect();
        let mut logits = llm.forward(&mut cache, &inputs, LogitRows::Last, None)?;
        let mut outs: Vec<Vec<u32>> = vec![Vec::new(); b];
        let mut done = vec![self.config.max_tokens == 0; b];
        loop {
            let mut next: Vec<Vec<u32>> = vec![Vec::new(); b];
            for s in 0..b {
                if done[s] || logits[s].is_empty() {
                    done[s] = true;
                    continue;
                }
                let t = argmax(&logits[s]);
                outs[s].push(t);
                if self.stop.contains(&t) || outs[s].len() >= self.config.max_tokens {
                    done[s] = true;
                } else {
                    next[s] = vec![t];
                }
            }
            if done.iter().all(|&d| d) {
                return Ok(outs);
            }
            let inputs: Vec<SeqInput> = next.iter().map(|n| SeqInput::tokens(n)).collect();
            logits = llm.forward(&mut cache, &inputs, LogitRows::Last, None)?;
        }
    }

    fn cache_key(&self, set: usize, instruction: &str) -> String {
        let mut spec = format!(
            "v{PROMPT_FORMAT_VERSION}|max_tokens={}",
            self.config.max_tokens
        );
        for e in &PROMPT_SETS[set] {
            spec.push_str(&format!("|{}=>{}", e.instruction, e.landmarks.join(";")));
        }
        format!(
            "set{set}-{:016x}-{:016x}",
            fnv1a64(spec.as_bytes()),
            fnv1a64(instruction.trim().as_bytes())
        )
    }

    fn finish(
        &self,
        id: &str,
        instruction: &str,
        set: usize,
        raw: String,
        cached: bool,
    ) -> Extracted {
        let phrases = parse_landmarks(&raw);
        let (landmarks, dropped) = if self.config.filter {
            filter_grounded(phrases, instruction)
        } else {
            (phrases, Vec::new())
        };
        Extracted {
            id: id.to_string(),
            instruction: instruction.to_string(),
            prompt_set: set,
            raw,
            landmarks,
            dropped,
            cached,
        }
    }

    /// Extract the landmarks of each `(id, instruction)`, in order: cached ones from the disk,
    /// the rest generated greedily in batches of `config.batch`. `progress` is called with the
    /// number of instructions done after each batch.
    pub fn extract(
        &self,
        items: &[(String, String)],
        mut progress: impl FnMut(usize, usize),
    ) -> ModelResult<(Vec<Extracted>, ExtractionStats)> {
        let t0 = Instant::now();
        let tok = self.llm.tokenizer.as_ref().expect("checked in new");
        let mut cache = match &self.config.cache_dir {
            Some(dir) => Some(DiskCache::open(dir, &self.model_name)?),
            None => None,
        };
        let mut stats = ExtractionStats {
            instructions: items.len(),
            ..Default::default()
        };
        let mut out: Vec<Option<Extracted>> = vec![None; items.len()];
        let mut todo = Vec::new();
        for (i, (id, text)) in items.iter().enumerate() {
            let set = self.config.prompt.set_for(text);
            let key = self.cache_key(set, text);
            match cache.as_ref().and_then(|c| c.entries.get(&key)) {
                Some(raw) => {
                    out[i] = Some(self.finish(id, text, set, raw.clone(), true));
                    stats.cached += 1;
                }
                None => todo.push((i, set, key)),
            }
        }
        let mut done = stats.cached;
        progress(done, items.len());
        // Each set's few-shot prefix is prefilled once (on first use) and its KV rows copied
        // into the slot of every instruction using it; a batch may mix sets.
        let mut prefixes: HashMap<usize, LlamaCache> = HashMap::new();
        for batch in todo.chunks(self.config.batch.max(1)) {
            for (_, set, _) in batch {
                if !prefixes.contains_key(set) {
                    let ids = tok.encode(&prompt_prefix(*set))?;
                    let mut c = self.llm.new_cache(1, ids.len())?;
                    self.llm
                        .forward(&mut c, &[SeqInput::tokens(&ids)], LogitRows::Last, None)?;
                    prefixes.insert(*set, c);
                }
            }
            let queries = batch
                .iter()
                .map(|(i, _, _)| self.encode_plain(&prompt_query(&items[*i].1)))
                .collect::<ModelResult<Vec<_>>>()?;
            let slots: Vec<&LlamaCache> = batch.iter().map(|(_, set, _)| &prefixes[set]).collect();
            let gens = self.generate_after(&slots, &queries)?;
            for ((((i, set, key), g), q), p) in batch.iter().zip(gens).zip(&queries).zip(&slots) {
                stats.generated_tokens += g.len();
                stats.prompt_tokens += p.lens()[0] + q.len();
                let toks: Vec<u32> = g.into_iter().filter(|t| !self.stop.contains(t)).collect();
                let raw = tok.decode(&toks)?;
                if let Some(c) = cache.as_mut() {
                    c.entries.insert(key.clone(), raw.clone());
                    c.dirty = true;
                }
                let (id, text) = &items[*i];
                out[*i] = Some(self.finish(id, text, *set, raw, false));
            }
            if let Some(c) = cache.as_mut() {
                c.save()?;
            }
            done += batch.len();
            progress(done, items.len());
        }
        stats.secs = t0.elapsed().as_secs_f64();
        Ok((out.into_iter().map(|e| e.expect("filled")).collect(), stats))
    }
}

// ---------------------------------------------------------------------------------------------
// The VELMA landmark file

#[derive(Debug, thiserror::Error)]
pub enum LandmarkFileError {
    #[error("reading landmark file {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("landmark file {path} is not valid JSON: {source}")]
    Json {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },
    #[error("landmark file {path} has no `instances` object (VELMA format: {{model, prompt_template, max_tokens, instances: {{id: {{id, instructions_id, instructions, unfiltered: [...]}}}}}})")]
    MissingInstances { path: PathBuf },
    #[error("landmark file {path}: instance {key:?}: {message}")]
    BadInstance {
        path: PathBuf,
        key: String,
        message: String,
    },
}

/// One instance of a VELMA landmark file.
#[derive(Clone, Debug, PartialEq)]
pub struct LandmarkRecord {
    /// The instance id (Map2seq `id`, the key of `instances`).
    pub id: String,
    /// Map2seq's `instructions_id` when known.
    pub instructions_id: Option<serde_json::Value>,
    pub instructions: String,
    /// The extracted phrases (VELMA's `unfiltered`).
    pub unfiltered: Vec<String>,
}

/// A VELMA landmark file: `{model, prompt_template, max_tokens, instances: {id: record}}`.
/// The `instances` keys are the dataset's instance ids (for Map2seq its `id` field, not
/// `instructions_id`: checked against the real file, every map2seq_unseen dev id is a key and
/// its `instructions` equal the instance's `navigation_text`).
#[derive(Clone, Debug, PartialEq)]
pub struct LandmarkFile {
    pub model: serde_json::Value,
    pub prompt_template: String,
    pub max_tokens: usize,
    pub instances: BTreeMap<String, LandmarkRecord>,
}

impl LandmarkFile {
    /// Phrases per instance id, what [`super::NavAgent::with_landmarks`] takes.
    pub fn phrases(&self) -> HashMap<String, Vec<String>> {
        self.instances
            .iter()
            .map(|(k, r)| (k.clone(), r.unfiltered.clone()))
            .collect()
    }

    pub fn read(path: &Path) -> Result<LandmarkFile, LandmarkFileError> {
        let text = std::fs::read_to_string(path).map_err(|e| LandmarkFileError::Io {
            path: path.into(),
            source: e,
        })?;
        Self::parse(path, &text)
    }

    /// Parse `text`; `path` is for error messages.
    pub fn parse(path: &Path, text: &str) -> Result<LandmarkFile, LandmarkFileError> {
        let v: serde_json::Value =
            serde_json::from_str(text).map_err(|e| LandmarkFileError::Json {
                path: path.into(),
                source: e,
            })?;
        let obj = v
            .get("instances")
            .and_then(|i| i.as_object())
            .ok_or_else(|| LandmarkFileError::MissingInstances { path: path.into() })?;
        let bad = |key: &str, message: String| LandmarkFileError::BadInstance {
            path: path.into(),
            key: key.to_string(),
            message,
        };
        let mut instances = BTreeMap::new();
        for (key, rec) in obj {
            let list = rec
                .get("unfiltered")
                .and_then(|u| u.as_array())
                .ok_or_else(|| bad(key, "no `unfiltered` list".into()))?;
            let unfiltered = list
                .iter()
                .map(|p| {
                    p.as_str()
                        .map(str::to_string)
                        .ok_or_else(|| bad(key, format!("landmark {p} is not a string")))
                })
                .collect::<Result<Vec<_>, _>>()?;
            if let Some(inner) = rec.get("id").and_then(crate::nav::dataset::json_id) {
                if inner != *key {
                    return Err(bad(key, format!("its `id` is {inner}, not the key")));
                }
            }
            instances.insert(
                key.clone(),
                LandmarkRecord {
                    id: key.clone(),
                    instructions_id: rec.get("instructions_id").cloned(),
                    instructions: rec
                        .get("instructions")
                        .and_then(|s| s.as_str())
                        .unwrap_or("")
                        .to_string(),
                    unfiltered,
                },
            );
        }
        Ok(LandmarkFile {
            model: v.get("model").cloned().unwrap_or(serde_json::Value::Null),
            prompt_template: v
                .get("prompt_template")
                .and_then(|s| s.as_str())
                .unwrap_or("")
                .to_string(),
            max_tokens: v.get("max_tokens").and_then(|m| m.as_u64()).unwrap_or(0) as usize,
            instances,
        })
    }

    /// The JSON value (ids that are integers written as numbers, like VELMA's file).
    pub fn to_json(&self) -> serde_json::Value {
        let num_or_str = |s: &str| match s.parse::<u64>() {
            Ok(n) => serde_json::Value::from(n),
            Err(_) => serde_json::Value::from(s),
        };
        let instances: serde_json::Map<String, serde_json::Value> = self
            .instances
            .iter()
            .map(|(k, r)| {
                (
                    k.clone(),
                    serde_json::json!({
                        "id": num_or_str(&r.id),
                        "instructions_id": r.instructions_id.clone().unwrap_or(serde_json::Value::Null),
                        "instructions": r.instructions,
                        "unfiltered": r.unfiltered,
                    }),
                )
            })
            .collect();
        serde_json::json!({
            "model": self.model,
            "prompt_template": self.prompt_template,
            "max_tokens": self.max_tokens,
            "instances": instances,
        })
    }

    pub fn write(&self, path: &Path) -> Result<(), LandmarkFileError> {
        let text = serde_json::to_string_pretty(&self.to_json()).expect("json");
        std::fs::write(path, text + "\n").map_err(|e| LandmarkFileError::Io {
            path: path.into(),
            source: e,
        })
    }
}

/// Read a VELMA landmark file into phrases per instance id.
pub fn read_landmarks(path: &Path) -> Result<HashMap<String, Vec<String>>, LandmarkFileError> {
    Ok(LandmarkFile::read(path)?.phrases())
}

// ---------------------------------------------------------------------------------------------
// Scoring against reference lists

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
