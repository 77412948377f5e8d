//! `navagent-gpu run`: run an agent over the episodes of a split with the batched scheduler.
use std::path::PathBuf;

use anyhow::Context;
use navagent_gpu::nav::{
    output, plot, predictions, run_episodes, Agent, AggregateMetrics, DatasetName, GoldAgent,
    RandomAgent, Scenario, SchedulerConfig,
};

use super::eval::load_dataset;

#[derive(Clone, Copy, Debug, clap::ValueEnum, PartialEq, Eq)]
pub enum AgentKind {
    /// The NavAgent pipeline: LLM decisions (+ topology map with --map-weights).
    Navagent,
    /// The gold-action teacher (follows the dataset route).
    Gold,
    /// Uniform random actions from a seed.
    Random,
}

#[derive(clap::Args)]
pub struct RunArgs {
    /// VELMA-layout datasets folder; the embedded sample (Map2seq/Touchdown unseen dev) when
    /// left out.
    #[arg(long, env = "NAVAGENT_DATA_DIR")]
    pub data_dir: Option<PathBuf>,
    #[arg(long, default_value = "map2seq")]
    pub dataset: DatasetName,
    #[arg(long, default_value = "unseen")]
    pub scenario: Scenario,
    #[arg(long, default_value = "dev")]
    pub split: String,
    #[arg(long, value_enum, default_value = "navagent")]
    pub agent: AgentKind,
    #[command(flatten)]
    pub navagent: super::navagent::NavAgentArgs,
    /// Seed of the random agent.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Episodes live at once (the agent's batch); default 8 for navagent, 64 otherwise.
    #[arg(long, alias = "batch")]
    pub batch_size: Option<usize>,
    /// Run only the first N instances (the embedded NavAgent default: 8).
    #[arg(long)]
    pub limit: Option<usize>,
    /// Trajectories as JSON Lines ({"id", "actions", "path", "stopped", "tc", "spd", "kpa",
    /// "ndtw", "sed"}).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Aggregate metrics as JSON.
    #[arg(long)]
    pub metrics_out: Option<PathBuf>,
    /// Draw the gold and agent paths of one episode over the street graph (PNG).
    #[arg(long)]
    pub plot: Option<PathBuf>,
    /// Episode to plot (instance id); the first one when left out.
    #[arg(long)]
    pub plot_id: Option<String>,
    /// No progress bar.
    #[arg(long)]
    pub quiet: bool,
    /// Keep the episodes already in the --out trajectories file and run only the others
    /// (an interrupted run picks up where it stopped).
    #[arg(long)]
    pub resume: bool,
}

/// Episodes of the embedded sample that `run` with no arguments runs.
const EMBEDDED_DEFAULT_EPISODES: usize = 8;

/// Where the embedded default writes when no --out/--plot is given.
const DEFAULT_OUT_DIR: &str = "navagent-run";

pub fn run(args: &RunArgs) -> anyhow::Result<()> {
    let mut dataset = load_dataset(
        args.data_dir.as_deref(),
        args.dataset,
        args.scenario,
        &args.split,
    )?;
    let embedded_default = args.data_dir.is_none() && args.agent == AgentKind::Navagent;
    // The embedded default is a newcomer's first run: one batch of episodes, a few minutes on
    // a 2-core machine through lavapipe (`--limit 30` runs the whole sample).
    let limit = args
        .limit
        .or(embedded_default.then_some(EMBEDDED_DEFAULT_EPISODES));
    if let Some(n) = limit {
        dataset.truncate(n);
    }
    let (out_path, plot_path) = if embedded_default {
        std::fs::create_dir_all(DEFAULT_OUT_DIR)?;
        (
            args.out
                .clone()
                .or_else(|| Some(PathBuf::from(DEFAULT_OUT_DIR).join("trajectories.jsonl"))),
            args.plot
                .clone()
                .or_else(|| Some(PathBuf::from(DEFAULT_OUT_DIR).join("episode.png"))),
        )
    } else {
        (args.out.clone(), args.plot.clone())
    };
    // Resuming: score what the file holds, run the rest.
    let mut kept_lines: Vec<String> = Vec::new();
    let mut kept_metrics = Vec::new();
    if args.resume {
        let out = out_path
            .as_ref()
            .context("--resume needs --out FILE (the trajectories to resume)")?;
        if out.exists() {
            let preds = predictions::read_predictions(&dataset, out)
                .with_context(|| format!("reading {} to resume", out.display()))?;
            let scored = predictions::evaluate_predictions(&dataset, &preds)?;
            let done: std::collections::HashSet<String> = preds
                .iter()
                .map(|p| dataset.instances[p.episode].id.clone())
                .collect();
            kept_metrics = scored.into_iter().map(|s| s.2).collect();
            kept_lines = std::fs::read_to_string(out)?
                .lines()
                .filter(|l| !l.trim().is_empty())
                .map(str::to_string)
                .collect();
            let before = dataset.instances.len();
            dataset.instances.retain(|i| !done.contains(&i.id));
            println!(
                "resuming {}: {} episodes done, {} to run",
                out.display(),
                before - dataset.instances.len(),
                dataset.instances.len()
            );
        }
    }
    let batch_size = args
        .batch_size
        .unwrap_or(if args.agent == AgentKind::Navagent {
            8
        } else {
            64
        })
        .max(1);
    let models;
    let mut agent: Box<dyn Agent + '_> = match args.agent {
        AgentKind::Gold => Box::new(GoldAgent),
        AgentKind::Random => Box::new(RandomAgent::new(args.seed)),
        AgentKind::Navagent => {
            models = super::navagent::Models::load(&args.navagent)?;
            let mut agent = models.agent(&args.navagent, batch_size)?;
            if models.vision.is_some() && args.navagent.landmarks.is_none() {
                agent = agent.with_landmarks(models.extract_landmarks(&dataset)?);
            }
            Box::new(agent)
        }
    };
    let config = SchedulerConfig {
        batch_size,
        progress: !args.quiet,
    };
    let summary = run_episodes(&dataset, agent.as_mut(), &config)?;
    println!(
        "{} with agent {}: {} episodes, {} steps in {:.3} s ({:.0} steps/s, {} batches)",
        dataset.label(),
        agent.name(),
        summary.results.len(),
        summary.steps,
        summary.elapsed.as_secs_f64(),
        summary.steps_per_second(),
        summary.batches
    );
    if kept_metrics.is_empty() {
        println!("{}", summary.aggregate.table());
    } else {
        let all = AggregateMetrics::from_instances(
            kept_metrics
                .iter()
                .chain(summary.results.iter().map(|r| &r.metrics)),
        );
        println!(
            "all {} episodes (resumed and new):\n{}",
            all.episodes,
            all.table()
        );
    }
    if let Some(report) = agent.report() {
        println!("{report}");
    }
    let capped: Vec<&str> = summary
        .results
        .iter()
        .filter(|r| !r.stopped)
        .map(|r| r.id.as_str())
        .collect();
    if !capped.is_empty() {
        println!(
            "ended by the {}-step cap without stop: {}",
            navagent_gpu::nav::MAX_STEPS,
            capped.join(", ")
        );
    }
    if let Some(out) = &out_path {
        let kept = kept_lines
            .iter()
            .filter_map(|l| serde_json::from_str(l).ok());
        output::write_json_lines(
            out,
            kept.chain(
                summary
                    .results
                    .iter()
                    .map(|r| output::trajectory_line(&dataset, r)),
            ),
        )?;
        println!("trajectories: {}", out.display());
    }
    if let Some(out) = &args.metrics_out {
        output::write_json(
            out,
            &output::aggregate_json(&dataset, agent.name(), &summary.aggregate),
        )?;
    }
    if let Some(png) = &plot_path {
        let r = match &args.plot_id {
            Some(id) => summary
                .results
                .iter()
                .find(|r| &r.id == id)
                .with_context(|| {
                    format!("--plot-id {id} is not an instance of {}", dataset.label())
                })?,
            None => match summary.results.first() {
                Some(r) => r,
                None => return Ok(()),
            },
        };
        let gold = &dataset.instances[r.episode].route;
        plot::plot_episode(&dataset.graph, gold, &r.path, png)?;
        println!("plotted episode {} to {}", r.id, png.display());
    }
    Ok(())
}
