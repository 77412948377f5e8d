//! What `navagent-gpu train` trains on, by `--task`: the navigation agent's teacher-forced
//! episodes of the leak-free instances (with synthetic ones), or the landmark extractor's
//! instruction → phrase-list pairs. Each returns the examples and the lines of OUT/data.txt.
use anyhow::Context;
use navagent_gpu::agent::landmarks::LandmarkFile;
use navagent_gpu::agent::prompt::action_tokens;
use navagent_gpu::agent::teacher_forcing::TeacherForcing;
use navagent_gpu::model::llama::Llama;
use navagent_gpu::model::tokenizer::TextTokenizer;
use navagent_gpu::model::topo_encoder::TopoEncoderConfig;
use navagent_gpu::train::{
    action_weights, gold_step_maps, landmark_training_set, leak_free_instances,
    unseen_instructions, ActionWeighting, Example, TrainOptions,
};

use super::train::TrainArgs;

/// What the LLM is trained for.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum TrainTask {
    /// NavAgent's decisions on teacher-forced gold episodes.
    Navigation,
    /// The landmark extractor: instruction → GPT-3's phrase list (`--landmark-file`), for
    /// `landmarks --lora` / the extractor's trained prompt.
    Landmarks,
}

pub fn tokenizer(llm: &Llama) -> anyhow::Result<&TextTokenizer> {
    llm.tokenizer
        .as_ref()
        .context("the model has no tokenizer (a Hugging Face folder needs tokenizer.json)")
}

/// The navigation examples (real, then synthetic), each action word weighted as asked.
pub fn navigation_examples(
    args: &TrainArgs,
    llm: &Llama,
    opts: &TrainOptions,
) -> anyhow::Result<(Vec<Example>, Vec<String>)> {
    let splits: Vec<String> = args
        .split
        .split(',')
        .map(|s| s.trim().to_string())
        .collect();
    let set = leak_free_instances(&args.data_dir, args.dataset, args.scenario, &splits)?;
    eprintln!("{}", set.summary());
    let tokenizer = tokenizer(llm)?;
    let teacher = TeacherForcing::new(tokenizer)?;
    let mut examples = Vec::new();
    let mut too_long = 0;
    let map_tokens = if args.train_map {
        TopoEncoderConfig::for_llm(llm.config.hidden).prefix_tokens
    } else {
        0
    };
    let synthetic = args.synthetic.load(&set.graph, set.name)?;
    let real = set.kept.iter().take(args.limit.unwrap_or(usize::MAX));
    let made = synthetic.iter().flat_map(|s| &s.instances);
    let mut real_examples = 0;
    for (inst, is_real) in real.map(|i| (i, true)).chain(made.map(|i| (i, false))) {
        let sequence = teacher.sequence(&set.graph, inst, set.name, map_tokens)?;
        if sequence.tokens.len() > args.max_context {
            too_long += 1;
            continue;
        }
        real_examples += usize::from(is_real);
        let maps = if args.train_map {
            gold_step_maps(&set.graph, inst, set.name)
        } else {
            Vec::new()
        };
        examples.push(Example {
            id: inst.id.clone(),
            sequence,
            maps,
            target_weights: Vec::new(),
        });
    }
    let tokens: usize = examples.iter().map(|e| e.sequence.tokens.len()).sum();
    let mut summary = vec![set.summary()];
    summary.extend(synthetic.as_ref().map(|s| s.summary()));
    summary.push(format!(
        "training on {} sequences: {real_examples} real, {} synthetic ({tokens} tokens, {} action tokens); {too_long} longer than --max-context {} left out",
        examples.len(),
        examples.len() - real_examples,
        examples.iter().map(|e| e.sequence.targets.len()).sum::<usize>(),
        args.max_context
    ));
    eprintln!("{}", summary[1..].join("\n"));
    let sequences: Vec<_> = examples.iter().map(|e| &e.sequence).collect();
    let weights = action_weights(
        &sequences,
        &action_tokens(tokenizer)?,
        opts.action_weighting,
    )
    .map_err(anyhow::Error::msg)?;
    for (e, w) in examples.iter_mut().zip(weights) {
        e.target_weights = w;
    }
    Ok((examples, summary))
}

/// The landmark extractor's examples: the leak-free pairs of the landmark file (the first
/// `--limit`), loss on the answer tokens.
pub fn landmark_examples(
    args: &TrainArgs,
    llm: &Llama,
) -> anyhow::Result<(Vec<Example>, Vec<String>)> {
    anyhow::ensure!(
        !args.train_map && args.val_limit == 0 && args.action_weighting == ActionWeighting::None,
        "--task landmarks trains the extractor's adapter only: --train-map, --val-limit and \
         --action-weighting belong to --task navigation (score an extractor with `landmarks \
         --lora DIR --reference FILE`)"
    );
    let path = args.landmark_file.clone().unwrap_or_else(|| {
        args.data_dir
            .join("landmarks")
            .join(args.dataset.to_string())
            .join("5shot_unfiltered.json")
    });
    let file = LandmarkFile::read(&path)
        .with_context(|| format!("reading the --landmark-file {}", path.display()))?;
    let (ids, texts) = unseen_instructions(&args.data_dir, args.dataset)?;
    let set = landmark_training_set(&file, &ids, &texts, tokenizer(llm)?)?;
    let mut examples = Vec::new();
    let mut too_long = 0;
    for (id, sequence) in set.sequences.iter().take(args.limit.unwrap_or(usize::MAX)) {
        if sequence.tokens.len() > args.max_context {
            too_long += 1;
            continue;
        }
        examples.push(Example {
            id: id.clone(),
            sequence: sequence.clone(),
            maps: Vec::new(),
            target_weights: Vec::new(),
        });
    }
    let summary = vec![
        set.summary(&path),
        format!(
            "training on {} instructions ({} tokens, {} answer tokens); {too_long} longer than --max-context {} left out",
            examples.len(),
            examples.iter().map(|e| e.sequence.tokens.len()).sum::<usize>(),
            examples.iter().map(|e| e.sequence.targets.len()).sum::<usize>(),
            args.max_context
        ),
    ];
    eprintln!("{}", summary.join("\n"));
    Ok((examples, summary))
}
