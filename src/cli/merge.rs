//! `navagent-gpu merge`: join the trajectories files of a sharded `run` into one, after
//! checking they are the shards of one run and cover every instance once, and print the
//! aggregate metrics exactly as `eval` computes them from the merged file.
use std::path::PathBuf;

use anyhow::Context;
use navagent_gpu::nav::merge::{merge_lines, read_parts};
use navagent_gpu::nav::metrics::AggregateMetrics;
use navagent_gpu::nav::{output, predictions, DatasetName, Scenario};

use super::eval::load_dataset;

#[derive(clap::Args)]
pub struct MergeArgs {
    /// The merged trajectories file (its record goes to FILE.meta.json).
    #[arg(long)]
    pub out: PathBuf,
    /// The shards' trajectories files (`run --shard K/N --out PART`), in any order.
    #[arg(required = true)]
    pub parts: Vec<PathBuf>,
    /// The datasets folder the shards ran on, when it is not where their record says (another
    /// machine's mount); the embedded sample for shards of the sample.
    #[arg(long, env = "NAVAGENT_DATA_DIR")]
    pub data_dir: Option<PathBuf>,
    /// Aggregate metrics as JSON.
    #[arg(long)]
    pub metrics_out: Option<PathBuf>,
}

pub fn merge(args: &MergeArgs) -> anyhow::Result<()> {
    let (parts, meta) = read_parts(&args.out, &args.parts)?;
    let data_dir = args
        .data_dir
        .clone()
        .or_else(|| meta.data_dir.as_ref().map(PathBuf::from));
    let name: DatasetName = meta.dataset.parse().map_err(anyhow::Error::msg)?;
    let scenario: Scenario = meta.scenario.parse().map_err(anyhow::Error::msg)?;
    let dataset = load_dataset(data_dir.as_deref(), name, scenario, &meta.split)
        .context("loading the split the shards ran on (--data-dir points at it)")?;
    let lines = merge_lines(&dataset, &parts)?;
    let mut text = String::new();
    for (_, l) in &lines {
        text.push_str(l);
        text.push('\n');
    }
    // Scored from the merged text with eval's own functions, before anything is written.
    let preds = predictions::parse_predictions(&dataset, &args.out.display().to_string(), &text)?;
    let scored = predictions::evaluate_predictions(&dataset, &preds)?;
    let aggregate = AggregateMetrics::from_instances(scored.iter().map(|s| &s.2));
    output::write_atomic(&args.out, text.as_bytes())?;
    let mut merged_meta = meta;
    merged_meta.data_dir = data_dir.map(|d| d.display().to_string());
    merged_meta.write(&args.out)?;
    println!(
        "merged {} shards of {} into {}",
        parts.len(),
        dataset.label(),
        args.out.display()
    );
    println!("{}: {} predictions", dataset.label(), scored.len());
    let missing = dataset.instances.len() - scored.len();
    if missing > 0 {
        println!("note: {missing} instances of the split have no prediction and are not scored");
    }
    println!("{}", aggregate.table());
    if let Some(out) = &args.metrics_out {
        let agent = merged_meta
            .config
            .get("agent")
            .and_then(|a| a.as_str())
            .unwrap_or("merged");
        output::write_json(out, &output::aggregate_json(&dataset, agent, &aggregate))?;
    }
    Ok(())
}
