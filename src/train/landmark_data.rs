//! Training data for the landmark extractor's adapter: the instruction → phrase-list pairs of
//! a VELMA landmark file (GPT-3's lists for Map2seq), each laid out exactly as the extractor
//! prompts an LLM that carries a trained adapter (the trained prompt's header, the query, then
//! the answer and the newline that ends it), loss on the answer's tokens. No instruction of an
//! unseen split is trained on: ids in the data dir's unseen splits are dropped, and so is any
//! instruction whose text equals one of theirs.
use std::collections::HashSet;
use std::path::Path;

use crate::agent::landmarks::{
    answer_text, prompt_prefix, prompt_query, LandmarkFile, TRAINED_PROMPT,
};
use crate::agent::teacher_forcing::TeacherSequence;
use crate::model::error::ModelResult;
use crate::model::tokenizer::TextTokenizer;
use crate::nav::{DatasetName, NavResult};

use super::data::unseen_instances;

/// The kept pairs as sequences, and what was dropped, counted before any limit.
pub struct LandmarkTrainingSet {
    /// (instance id, sequence), in the file's order of ids.
    pub sequences: Vec<(String, TeacherSequence)>,
    pub read: usize,
    pub dropped_unseen_id: usize,
    pub dropped_unseen_text: usize,
}

impl LandmarkTrainingSet {
    pub fn summary(&self, file: &Path) -> String {
        format!(
            "{} instructions read from {}: kept {}, dropped {} whose id is in an unseen split and {} whose text is an unseen split's",
            self.read,
            file.display(),
            self.sequences.len(),
            self.dropped_unseen_id,
            self.dropped_unseen_text
        )
    }
}

/// Instruction text compared without case and spacing differences.
fn text_key(text: &str) -> String {
    text.split_whitespace()
        .collect::<Vec<_>>()
        .join(" ")
        .to_lowercase()
}

/// The ids and instruction texts of every unseen split of `dataset` in `data_dir`.
pub fn unseen_instructions(
    data_dir: &Path,
    dataset: DatasetName,
) -> NavResult<(HashSet<String>, HashSet<String>)> {
    let instances = unseen_instances(data_dir, dataset)?;
    let texts = instances
        .iter()
        .map(|i| text_key(&i.navigation_text))
        .collect();
    Ok((instances.into_iter().map(|i| i.id).collect(), texts))
}

/// One pair's sequence: the tokens the extractor feeds (header with BOS, query without) and
/// the answer's tokens, each predicted by the row before it.
pub fn landmark_sequence(
    tok: &TextTokenizer,
    instruction: &str,
    landmarks: &[String],
) -> ModelResult<TeacherSequence> {
    let mut tokens = tok.encode(&prompt_prefix(TRAINED_PROMPT))?;
    tokens.extend(tok.encode_piece(&prompt_query(instruction))?);
    let mut answer = tok.encode_piece(&answer_text(landmarks))?;
    answer.extend(tok.encode_piece("\n")?);
    let mut seq = TeacherSequence {
        tokens,
        loss_rows: Vec::new(),
        targets: Vec::new(),
        actions: Vec::new(),
        map_slots: Vec::new(),
    };
    for t in answer {
        seq.loss_rows.push(seq.tokens.len() as u32 - 1);
        seq.targets.push(t);
        seq.tokens.push(t);
    }
    Ok(seq)
}

/// The leak-free pairs of `file` as sequences, against the unseen splits' ids and texts.
pub fn landmark_training_set(
    file: &LandmarkFile,
    unseen_ids: &HashSet<String>,
    unseen_texts: &HashSet<String>,
    tok: &TextTokenizer,
) -> ModelResult<LandmarkTrainingSet> {
    let mut set = LandmarkTrainingSet {
        sequences: Vec::new(),
        read: 0,
        dropped_unseen_id: 0,
        dropped_unseen_text: 0,
    };
    for (id, record) in &file.instances {
        set.read += 1;
        if unseen_ids.contains(id) {
            set.dropped_unseen_id += 1;
        } else if unseen_texts.contains(&text_key(&record.instructions)) {
            set.dropped_unseen_text += 1;
        } else {
            let seq = landmark_sequence(tok, &record.instructions, &record.unfiltered)?;
            set.sequences.push((id.clone(), seq));
        }
    }
    Ok(set)
}
