//! `navagent-gpu landmarks`: extract the landmark phrases of every instruction of a split with
//! the LLM and write them as a VELMA landmark file (what `run --landmarks FILE` reads).
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use anyhow::Context;
use navagent_gpu::agent::landmarks::{
    prompt_template, read_landmarks, Extracted, ExtractorConfig, LandmarkExtractor, LandmarkFile,
    LandmarkRecord, ListScores, PromptChoice, DEFAULT_MAX_TOKENS, TRAINED_PROMPT,
};
use navagent_gpu::gpu::Gpu;
use navagent_gpu::model::llama::{Llama, LoadOptions};
use navagent_gpu::nav::dataset::{dataset_dir, json_id};
use navagent_gpu::nav::shard::Shard;

use super::navagent::{landmark_adapter, shipped_adapter, SHIPPED_LANDMARK_LORA};

#[derive(clap::Args)]
pub struct LandmarksArgs {
    #[command(flatten)]
    pub source: super::eval::SplitArgs,
    /// Only the first N instances.
    #[arg(long)]
    pub limit: Option<usize>,
    /// Only shard K of N (0 <= K < N): the instances whose position in the split (after
    /// --limit) is K modulo N, the same partition as `run --shard`. Each shard writes its own
    /// --out file.
    #[arg(long, value_name = "K/N")]
    pub shard: Option<Shard>,
    /// The extractor LLM (.gguf or Hugging Face folder); default: the same as `run`.
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// A landmark adapter (PEFT folder, `train --task landmarks`): the extractor then prompts
    /// without worked examples. Default: the shipped weights/landmark-lora, for the default
    /// model.
    #[arg(long, conflicts_with = "few_shot")]
    pub lora: Option<PathBuf>,
    /// The base model with the few-shot prompts, even when a landmark adapter is shipped.
    #[arg(long)]
    pub few_shot: bool,
    /// The VELMA-format landmark file to write.
    #[arg(long)]
    pub out: PathBuf,
    /// Generation budget per instruction.
    #[arg(long, default_value_t = DEFAULT_MAX_TOKENS)]
    pub max_tokens: usize,
    /// Instructions generated together.
    #[arg(long, default_value_t = 8)]
    pub batch: usize,
    /// Use only this prompt set (0-9); default: one per instruction, chosen by its hash.
    #[arg(long)]
    pub prompt_set: Option<usize>,
    /// Keep phrases whose words are not in the instruction (the filter is on by default).
    #[arg(long)]
    pub no_filter: bool,
    /// Folder of the extraction cache (reruns cost nothing); the same one `run` uses.
    #[arg(long, default_value = "weights/cache/landmarks")]
    pub cache_dir: PathBuf,
    #[arg(long)]
    pub no_cache: bool,
    /// A VELMA landmark file to score the written phrases against (e.g. GPT-3's
    /// landmarks/map2seq/5shot_unfiltered.json of the data folder): prints micro-averaged
    /// precision, recall and F1 over the instructions it holds.
    #[arg(long, value_name = "FILE")]
    pub reference: Option<PathBuf>,
    #[arg(long)]
    pub quiet: bool,
    #[command(flatten)]
    pub adapter: super::info::AdapterArgs,
}

/// Map2seq `instructions_id` per `id`, from the split file when it can be read (the embedded
/// sample's copy in the repository otherwise); empty for Touchdown.
fn instructions_ids(split_file: &Path) -> HashMap<String, serde_json::Value> {
    let Ok(text) = std::fs::read_to_string(split_file) else {
        return HashMap::new();
    };
    text.lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter_map(|v| Some((json_id(v.get("id")?)?, v.get("instructions_id")?.clone())))
        .collect()
}

pub fn landmarks(args: &LandmarksArgs) -> anyhow::Result<()> {
    if args.prompt_set.is_some_and(|k| k >= 10) {
        anyhow::bail!("--prompt-set is 0 to 9");
    }
    let mut dataset = args.source.load()?;
    if let Some(n) = args.limit {
        dataset.truncate(n);
    }
    let split_file = match &args.source.data_dir {
        Some(d) => dataset_dir(d, args.source.dataset, args.source.scenario)
            .join("data")
            .join(format!("{}.json", args.source.split)),
        None => Path::new(env!("CARGO_MANIFEST_DIR")).join(&dataset.data_file),
    };
    let ids = instructions_ids(&split_file);
    // Read before the model loads, so a bad reference file costs nothing.
    let reference = match &args.reference {
        Some(path) => Some((
            path,
            read_landmarks(path)
                .with_context(|| format!("reading the --reference file {}", path.display()))?,
        )),
        None => None,
    };

    let model = match &args.model {
        Some(p) => p.clone(),
        None => super::navagent::default_model()?,
    };
    // The shipped adapter fits only the default model it was trained on.
    let lora = match (&args.lora, args.few_shot || args.model.is_some()) {
        (Some(dir), _) => Some(dir.clone()),
        (None, false) => shipped_adapter(SHIPPED_LANDMARK_LORA),
        (None, true) => None,
    };
    let adapter = lora.as_deref().map(landmark_adapter).transpose()?;
    let load = LoadOptions {
        adapters: adapter
            .iter()
            .zip(&lora)
            .map(|(a, dir)| (a.name.clone(), dir.clone()))
            .collect(),
        ..Default::default()
    };
    let gpu = Gpu::new(&args.adapter.config())?;
    let llm = Llama::load(gpu, &model, &load).with_context(|| match &lora {
        Some(d) => format!(
            "loading {} with the landmark adapter {}",
            model.display(),
            d.display()
        ),
        None => format!("loading {}", model.display()),
    })?;
    let config = ExtractorConfig {
        max_tokens: args.max_tokens,
        batch: args.batch.max(1),
        prompt: args
            .prompt_set
            .map_or(PromptChoice::ByInstruction, PromptChoice::Fixed),
        cache_dir: (!args.no_cache).then(|| args.cache_dir.clone()),
        filter: !args.no_filter,
        adapter,
    };
    let extractor = LandmarkExtractor::new(&llm, &model, config)?;
    let items: Vec<(String, String)> = dataset
        .instances
        .iter()
        .enumerate()
        .filter(|(position, _)| args.shard.is_none_or(|s| s.holds(*position)))
        .map(|(_, i)| (i.id.clone(), i.navigation_text.clone()))
        .collect();
    let bar = (!args.quiet).then(|| {
        let b = indicatif::ProgressBar::new(items.len() as u64);
        b.set_style(
            indicatif::ProgressStyle::with_template(
                "landmarks {bar:30} {pos}/{len} [{elapsed_precise} < {eta_precise}]",
            )
            .expect("template"),
        );
        b
    });
    let (out, stats) = extractor.extract(&items, |done, _| {
        if let Some(b) = &bar {
            b.set_position(done as u64);
        }
    })?;
    if let Some(b) = bar {
        b.finish_and_clear();
    }

    let model_name = model.file_name().map_or_else(
        || model.display().to_string(),
        |n| n.to_string_lossy().into_owned(),
    );
    let mut instances = BTreeMap::new();
    for e in &out {
        instances.insert(
            e.id.clone(),
            LandmarkRecord {
                id: e.id.clone(),
                instructions_id: ids.get(&e.id).cloned(),
                instructions: e.instruction.clone(),
                unfiltered: e.landmarks.clone(),
            },
        );
    }
    // VELMA's file holds one template; with a set per instruction this is set 0's.
    let file = LandmarkFile {
        model: serde_json::json!(["navagent-gpu", model_name]),
        prompt_template: match lora {
            Some(_) => prompt_template(TRAINED_PROMPT),
            None => prompt_template(args.prompt_set.unwrap_or(0)),
        },
        max_tokens: args.max_tokens,
        instances,
    };
    file.write(&args.out)?;
    let phrases: usize = out.iter().map(|e| e.landmarks.len()).sum();
    let dropped: usize = out.iter().map(|e| e.dropped.len()).sum();
    println!(
        "{}: {} instructions ({} from the cache), {} landmarks ({:.2} each; {} dropped by the \
         grounding filter) in {:.1} s; wrote {}",
        dataset.label(),
        out.len(),
        stats.cached,
        phrases,
        phrases as f64 / out.len().max(1) as f64,
        dropped,
        stats.secs,
        args.out.display()
    );
    match reference {
        Some((path, phrases)) => print_scores(&out, path, &phrases),
        None => Ok(()),
    }
}

/// The scores of the extracted lists against a reference file's, over the instructions both
/// hold. None in common is an error (a reference of another dataset, most likely), raised
/// after the output file is written.
fn print_scores(
    out: &[Extracted],
    path: &Path,
    reference: &HashMap<String, Vec<String>>,
) -> anyhow::Result<()> {
    let mut scores = ListScores::default();
    let mut scored = 0;
    for e in out {
        if let Some(r) = reference.get(&e.id) {
            scores.add(&e.landmarks, r);
            scored += 1;
        }
    }
    if scored == 0 && !out.is_empty() {
        anyhow::bail!(
            "none of the {} instructions is in the --reference file {}: is it the landmark \
             file of this dataset?",
            out.len(),
            path.display()
        );
    }
    println!(
        "against {}: P {:.3} R {:.3} F1 {:.3} over {scored} instructions ({} true positives, {} \
         predicted, {} reference phrases; {} instructions not in the reference)",
        path.display(),
        scores.precision(),
        scores.recall(),
        scores.f1(),
        scores.true_positive,
        scores.predicted,
        scores.reference,
        out.len() - scored
    );
    Ok(())
}
