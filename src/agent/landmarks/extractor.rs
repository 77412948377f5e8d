//! The extractor itself: batched greedy decoding over the prompt sets' shared KV caches, and
//! the on-disk cache of raw outputs.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::time::Instant;

use super::grounding::{filter_grounded, parse_landmarks};
use super::prompt::{
    fnv1a64, prompt_prefix, prompt_query, PromptChoice, DEFAULT_MAX_TOKENS, PROMPT_FORMAT_VERSION,
    PROMPT_SETS, TRAINED_PROMPT,
};
use crate::gpu::Recorder;
use crate::model::error::{ModelError, ModelResult};
use crate::model::llama::sampling::argmax;
use crate::model::llama::{Llama, LlamaCache, LogitRows, SeqInput};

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
    /// A landmark adapter loaded into the LLM: the extractor then prompts without worked
    /// examples ([`TRAINED_PROMPT`]) and runs the forward with that adapter. None: the base
    /// model with the few-shot prompts of `prompt`.
    pub adapter: Option<TrainedAdapter>,
}

/// A trained landmark adapter by its name in the LLM (`LoadOptions::adapters`) and a digest of
/// its weights, which keys the cache (another adapter's outputs are never reused).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct TrainedAdapter {
    pub name: String,
    pub digest: u64,
}

impl Default for ExtractorConfig {
    fn default() -> Self {
        Self {
            max_tokens: DEFAULT_MAX_TOKENS,
            batch: 8,
            prompt: PromptChoice::ByInstruction,
            cache_dir: None,
            filter: true,
            adapter: None,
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
        let io = |e| ModelError::Write {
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
        let adapter = self.adapter_name();
        let inputs: Vec<SeqInput> = queries.iter().map(|q| SeqInput::tokens(q)).collect();
        let mut logits = llm.forward(&mut cache, &inputs, LogitRows::Last, adapter)?;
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
            logits = llm.forward(&mut cache, &inputs, LogitRows::Last, adapter)?;
        }
    }

    fn adapter_name(&self) -> Option<&str> {
        self.config.adapter.as_ref().map(|a| a.name.as_str())
    }

    /// The prompt set of `instruction`: the trained prompt with an adapter, else the choice's.
    fn set_for(&self, instruction: &str) -> usize {
        match self.config.adapter {
            Some(_) => TRAINED_PROMPT,
            None => self.config.prompt.set_for(instruction),
        }
    }

    fn cache_key(&self, set: usize, instruction: &str) -> String {
        let mut spec = format!(
            "v{PROMPT_FORMAT_VERSION}|max_tokens={}",
            self.config.max_tokens
        );
        match &self.config.adapter {
            Some(a) => spec.push_str(&format!(
                "|{}|adapter={:016x}",
                prompt_prefix(set),
                a.digest
            )),
            None => {
                for e in &PROMPT_SETS[set] {
                    spec.push_str(&format!("|{}=>{}", e.instruction, e.landmarks.join(";")));
                }
            }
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
            let set = self.set_for(text);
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
                    let input = [SeqInput::tokens(&ids)];
                    self.llm
                        .forward(&mut c, &input, LogitRows::Last, self.adapter_name())?;
                    prefixes.insert(*set, c);
                }
            }
            let queries = batch
                .iter()
                // The query continues the prefix: no BOS, as the training layout feeds it.
                .map(|(i, _, _)| tok.encode_piece(&prompt_query(&items[*i].1)))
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
