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
mod extractor;
mod grounding;
mod prompt;
mod scoring;
mod velma_file;

pub use extractor::*;
pub use grounding::*;
pub use prompt::*;
pub use scoring::*;
pub use velma_file::*;
