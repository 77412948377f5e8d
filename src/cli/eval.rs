//! `navagent-gpu eval`: score predicted trajectories on a dataset split.
use std::path::PathBuf;

use anyhow::Context;
use navagent_gpu::nav::metrics::AggregateMetrics;
use navagent_gpu::nav::{output, predictions, sample, Dataset, DatasetName, Scenario};

/// Which split of which dataset: every command that reads one takes these.
#[derive(clap::Args, Clone, Debug)]
pub struct SplitArgs {
    /// VELMA-layout datasets folder (`<dataset>_<scenario>/graph`, `/data`); the embedded
    /// sample (Map2seq/Touchdown unseen dev) when left out.
    #[arg(long, env = "NAVAGENT_DATA_DIR")]
    pub data_dir: Option<PathBuf>,
    /// touchdown or map2seq.
    #[arg(long, default_value = "map2seq")]
    pub dataset: DatasetName,
    /// seen or unseen.
    #[arg(long, default_value = "unseen")]
    pub scenario: Scenario,
    #[arg(long, default_value = "dev")]
    pub split: String,
}

impl SplitArgs {
    /// The split, from `--data-dir` or the embedded sample.
    pub fn load(&self) -> anyhow::Result<Dataset> {
        load_dataset(
            self.data_dir.as_deref(),
            self.dataset,
            self.scenario,
            &self.split,
        )
    }
}

#[derive(clap::Args)]
pub struct EvalArgs {
    #[command(flatten)]
    pub source: SplitArgs,
    /// JSON Lines of {"id", "actions": [...]} (replayed from the start; Map2seq without the
    /// automatic first forward) or {"id", "path": [panoid, ...]}.
    #[arg(long)]
    pub predictions: PathBuf,
    /// Read an action word that is no action as forward (as VELMA's agent does) instead of
    /// refusing the predictions; the output says how many were read so.
    #[arg(long)]
    pub lenient: bool,
    /// Per-instance scores, JSON Lines of {"id", "path", "tc", "spd", "kpa"}.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Aggregate metrics as JSON.
    #[arg(long)]
    pub metrics_out: Option<PathBuf>,
}

pub fn load_dataset(
    data_dir: Option<&std::path::Path>,
    name: DatasetName,
    scenario: Scenario,
    split: &str,
) -> anyhow::Result<Dataset> {
    Ok(match data_dir {
        Some(dir) => Dataset::load(dir, name, scenario, split)
            .with_context(|| format!("loading {name}_{scenario}/{split} from {}", dir.display()))?,
        None => {
            sample::sample_dataset(name, scenario, split).context("loading the embedded sample")?
        }
    })
}

pub fn eval(args: &EvalArgs) -> anyhow::Result<()> {
    let dataset = args.source.load()?;
    let options = predictions::ParseOptions {
        lenient: args.lenient,
    };
    let preds = predictions::read_predictions_with(&dataset, &args.predictions, options)
        .with_context(|| format!("reading predictions {}", args.predictions.display()))?;
    let scored = predictions::evaluate_predictions(&dataset, &preds)?;
    let aggregate = AggregateMetrics::from_instances(scored.iter().map(|s| &s.2));
    let missing = dataset.instances.len() - scored.len();
    println!("{}: {} predictions", dataset.label(), scored.len());
    if missing > 0 {
        println!("note: {missing} instances of the split have no prediction and are not scored");
    }
    if args.lenient {
        let words: usize = preds.iter().map(|p| p.unknown_actions).sum();
        let lines = preds.iter().filter(|p| p.unknown_actions > 0).count();
        println!(
            "--lenient: {words} unknown action word{} in {lines} prediction{} read as forward \
             (as VELMA's agent does)",
            if words == 1 { "" } else { "s" },
            if lines == 1 { "" } else { "s" }
        );
    }
    println!("{}", aggregate.table());
    if let Some(out) = &args.out {
        output::write_json_lines(
            out,
            scored
                .iter()
                .map(|(e, p, m)| output::score_line(&dataset, *e, p, m)),
        )?;
    }
    if let Some(out) = &args.metrics_out {
        output::write_json(
            out,
            &output::aggregate_json(&dataset, "predictions", &aggregate),
        )?;
    }
    Ok(())
}
