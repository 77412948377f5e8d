//! `navagent-gpu run`: run an agent over the episodes of a split with the batched scheduler.
use std::path::PathBuf;

use anyhow::Context;
use navagent_gpu::nav::shard::{self, covered_positions, describe_coverage, RunMeta, Shard};
use navagent_gpu::nav::{
    output, plot, run_selected, Agent, AggregateMetrics, Dataset, GoldAgent, RandomAgent,
    SchedulerConfig,
};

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
    #[command(flatten)]
    pub source: super::eval::SplitArgs,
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
    /// Run only shard K of N (0 <= K < N): the instances whose position in the split (after
    /// --limit) is K modulo N. Each shard writes its own --out; `merge` joins them.
    #[arg(long, value_name = "K/N")]
    pub shard: Option<Shard>,
}

/// Episodes of the embedded sample that `run` with no arguments runs.
const EMBEDDED_DEFAULT_EPISODES: usize = 8;

/// Where the embedded default writes when no --out/--plot is given.
const DEFAULT_OUT_DIR: &str = "navagent-run";

pub fn run(args: &RunArgs) -> anyhow::Result<()> {
    let mut dataset = args.source.load()?;
    let embedded_default = args.source.data_dir.is_none() && args.agent == AgentKind::Navagent;
    // The embedded default is a newcomer's first run: one batch of episodes, a few minutes on
    // a 2-core machine through lavapipe (`--limit 30` runs the whole sample).
    let limit = args
        .limit
        .or(embedded_default.then_some(EMBEDDED_DEFAULT_EPISODES));
    // The instances this run covers, by position in the split: episodes keep that position
    // as their number, so a resumed run makes the same choices as one run in one go.
    let covered = covered_positions(dataset.instances.len(), limit, args.shard);
    // What made the file, recorded beside it (FILE.meta.json) for --resume and `merge`.
    let mut meta = RunMeta::for_split(&dataset, args.source.data_dir.as_deref());
    meta.limit = limit;
    meta.shard = args.shard;
    meta.config = run_config(args);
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
    if args.resume && out_path.is_none() {
        anyhow::bail!("--resume needs --out FILE (the trajectories to resume)");
    }
    // Opened before any work (models, episodes): an unwritable --out stops the run here.
    let mut writer = out_path
        .as_deref()
        .map(output::TrajectoryWriter::open)
        .transpose()?;
    // Resuming: keep the file's finished episodes (their lines byte for byte), run the rest.
    let mut kept = output::KeptEpisodes::default();
    let mut selection = covered.clone();
    let mut resumed_meta = None;
    if let (true, Some(out)) = (args.resume, &out_path) {
        resumed_meta = RunMeta::read(out)?;
        if let Some(old) = &resumed_meta {
            check_same_run(old, &meta, out)?;
        }
        if std::fs::metadata(out).is_ok_and(|m| m.len() > 0) {
            kept = output::read_kept(&dataset, out)
                .with_context(|| format!("reading {} to resume", out.display()))?;
            check_kept_covered(&dataset, &kept, &covered, limit, args.shard, out)?;
            let done: std::collections::HashSet<usize> =
                kept.lines.iter().map(|l| l.position).collect();
            selection.retain(|p| !done.contains(p));
            println!(
                "resuming {}: {} episodes done, {} to run",
                out.display(),
                kept.lines.len(),
                selection.len()
            );
            if kept.torn_bytes > 0 {
                println!(
                    "note: the last line ({} bytes, an episode cut off while it was written) \
                     is dropped; that episode runs again",
                    kept.torn_bytes
                );
            }
        }
    }
    let batch_size = args
        .batch_size
        .unwrap_or(if args.agent == AgentKind::Navagent {
            8
        } else {
            64
        })
        .max(1)
        // No more episodes are ever live than this run has to run: the agent's KV cache is
        // sized by this, so `--batch-size 100 --limit 2` reserves two episodes' rows, not 100.
        .min(selection.len().max(1));
    let models;
    let mut models_for_meta: Option<(PathBuf, String)> = None;
    let mut agent: Box<dyn Agent + '_> = match args.agent {
        AgentKind::Gold => Box::new(GoldAgent),
        AgentKind::Random => Box::new(RandomAgent::new(args.seed)),
        AgentKind::Navagent => {
            models = super::navagent::Models::load(&args.navagent)?;
            models_for_meta = Some((
                models.model_path.clone(),
                weights_digest(&models.model_path, &args.navagent)?,
            ));
            let mut agent = models.agent(&args.navagent, batch_size)?;
            if models.vision.is_some() && args.navagent.landmarks.is_none() {
                // The extractor reads only `instances`: hand it this run's, then put all back.
                let all = std::mem::take(&mut dataset.instances);
                dataset.instances = selection.iter().map(|&p| all[p].clone()).collect();
                let extracted = models.extract_landmarks(&dataset);
                dataset.instances = all;
                agent = agent.with_landmarks(extracted?);
            }
            Box::new(agent)
        }
    };
    let config = SchedulerConfig {
        batch_size,
        progress: !args.quiet,
    };
    if let Some(m) = &models_for_meta {
        meta.model = Some(m.0.display().to_string());
        meta.weights_digest = Some(m.1.clone());
    }
    if let (Some(old), Some(out)) = (&resumed_meta, &out_path) {
        check_same_run(old, &meta, out)?;
    }
    if let Some(out) = &out_path {
        meta.write(out)?;
    }
    // Before the first episode: a fresh run empties the file; a resumed one whose last line
    // was torn is rewritten without it (through a temporary file, then appended to).
    if let (Some(w), Some(out)) = (writer.as_mut(), &out_path) {
        if !args.resume {
            w.truncate()?;
        } else if kept.torn_bytes > 0 {
            output::write_atomic(
                out,
                joined_lines(kept.lines.iter().map(|l| &l.text)).as_bytes(),
            )?;
            *w = output::TrajectoryWriter::open(out)?;
        }
    }
    let summary = run_selected(
        &dataset,
        &selection,
        agent.as_mut(),
        &config,
        &mut |r| match writer.as_mut() {
            Some(w) => w.append(&output::trajectory_line(&dataset, r).to_string()),
            None => Ok(()),
        },
    )?;
    drop(writer);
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
    let all = AggregateMetrics::from_instances(
        kept.metrics
            .iter()
            .chain(summary.results.iter().map(|r| &r.metrics)),
    );
    if kept.metrics.is_empty() {
        println!("{}", summary.aggregate.table());
    } else {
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
        // Every episode was appended as it ended; the finished file is rewritten once in split
        // order (kept lines as they were), through a temporary file.
        let mut lines: Vec<(usize, String)> = kept
            .lines
            .into_iter()
            .map(|l| (l.position, l.text))
            .collect();
        lines.extend(
            summary
                .results
                .iter()
                .map(|r| (r.episode, output::trajectory_line(&dataset, r).to_string())),
        );
        lines.sort_by_key(|(p, _)| *p);
        output::write_atomic(out, joined_lines(lines.iter().map(|(_, l)| l)).as_bytes())?;
        println!("trajectories: {}", out.display());
        // Read back from the file just written, so a resumed run's report holds every episode.
        let landmarks = super::report::landmark_phrases(
            args.source.data_dir.as_deref(),
            args.source.dataset,
            args.navagent.landmarks.as_deref(),
        )?;
        super::report::write_report(
            &dataset,
            out,
            landmarks,
            &super::report::report_path_beside(out),
        )?;
    }
    if let Some(out) = &args.metrics_out {
        output::write_json(out, &output::aggregate_json(&dataset, agent.name(), &all))?;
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
        let title = plot::episode_title(&r.id, r.metrics.tc, r.metrics.spd);
        plot::plot_episode(&dataset.graph, gold, &r.path, &title, png)?;
        println!("plotted episode {} to {}", r.id, png.display());
    }
    Ok(())
}

/// Lines, each followed by a newline.
fn joined_lines<'a>(lines: impl Iterator<Item = &'a String>) -> String {
    let mut text = String::new();
    for l in lines {
        text.push_str(l);
        text.push('\n');
    }
    text
}

/// A resumed file must hold only instances this run covers; one from outside (beyond --limit,
/// or another shard's) means the file was written with other flags, which is said, with the fix.
fn check_kept_covered(
    dataset: &Dataset,
    kept: &output::KeptEpisodes,
    covered: &[usize],
    limit: Option<usize>,
    shard: Option<Shard>,
    out: &std::path::Path,
) -> anyhow::Result<()> {
    let inside: std::collections::HashSet<usize> = covered.iter().copied().collect();
    let outside: Vec<usize> = kept
        .lines
        .iter()
        .map(|l| l.position)
        .filter(|p| !inside.contains(p))
        .collect();
    let Some(&first) = outside.first() else {
        return Ok(());
    };
    let total = dataset.instances.len();
    let furthest = outside.iter().max().copied().unwrap_or(first);
    let flags = match (limit, shard) {
        (Some(n), Some(s)) => format!("--limit {n} --shard {s}"),
        (Some(n), None) => format!("--limit {n}"),
        (None, Some(s)) => format!("--shard {s}"),
        (None, None) => "no --limit".to_string(),
    };
    let fix = match shard {
        Some(s) if !s.holds(first) => format!(
            "it holds another shard's episodes: resume it with the --shard it was written with \
             ({}/{} holds this one)",
            first % s.count,
            s.count
        ),
        _ => format!(
            "it was written with another --limit: resume with --limit {} or more (or without \
             --limit)",
            furthest + 1
        ),
    };
    anyhow::bail!(
        "{} holds {} finished episodes that this run does not cover: instance {} is number {} \
         of {}, and {flags} covers {}. {fix}, or write to another --out",
        out.display(),
        outside.len(),
        dataset.instances[first].id,
        first + 1,
        dataset.label(),
        describe_coverage(total, limit, shard),
    )
}

/// A resume continues the run that wrote the file: same split, agent flags, shard, weights.
fn check_same_run(old: &RunMeta, now: &RunMeta, out: &std::path::Path) -> anyhow::Result<()> {
    let mut now_cmp = now.clone();
    if now.model.is_none() {
        // Before the models load: their fields are compared once they have.
        now_cmp.model = old.model.clone();
        now_cmp.weights_digest = old.weights_digest.clone();
    }
    let what = now_cmp.difference(old).or_else(|| {
        (old.shard != now.shard).then(|| {
            let show = |s: Option<Shard>| s.map_or("no --shard".into(), |s| format!("--shard {s}"));
            format!("{} vs {}", show(now.shard), show(old.shard))
        })
    });
    match what {
        Some(what) => anyhow::bail!(
            "--resume: {} was written by another run ({what}, this run first; see {}); resume \
             with the flags that wrote it, or write to another --out",
            out.display(),
            shard::meta_path(out).display()
        ),
        None => Ok(()),
    }
}

/// The agent and each of its flags that changes its choices (batch size and adapter do not).
fn run_config(args: &RunArgs) -> serde_json::Value {
    match args.agent {
        AgentKind::Gold => serde_json::json!({"agent": "gold"}),
        AgentKind::Random => serde_json::json!({"agent": "random", "seed": args.seed}),
        AgentKind::Navagent => {
            let n = &args.navagent;
            let vision = n.panoramas.is_some() && !n.no_recognizer;
            serde_json::json!({
                "agent": "navagent",
                "lora": super::navagent::decision_lora(n),
                "map_weights": n.map_weights.as_ref().filter(|_| !n.no_map),
                "max_context": n.max_context,
                "landmarks": n.landmarks,
                "panoramas": n.panoramas.as_ref().filter(|_| vision),
                "tau": vision.then_some(n.tau),
                "missing_panorama": vision.then(|| format!("{:?}", n.missing_panorama)),
                "efficientnet": n.efficientnet.as_ref().filter(|_| vision),
                "minilm": n.minilm.as_ref().filter(|_| vision),
            })
        }
    }
}

/// SHA-256 over the weight files the agent reads: the model, its LoRA adapter, map weights.
fn weights_digest(
    model: &std::path::Path,
    n: &super::navagent::NavAgentArgs,
) -> anyhow::Result<String> {
    let lora = super::navagent::decision_lora(n);
    let mut paths = vec![model];
    paths.extend(lora.as_deref());
    paths.extend(n.map_weights.as_deref().filter(|_| !n.no_map));
    Ok(shard::digest_paths(&paths)?)
}
