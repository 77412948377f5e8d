//! `navagent-gpu synth`: writes synthetic episodes (seen-area routes with instructions made
//! from them) as a Map2seq split file to inspect, with their route statistics next to the real
//! seen routes'. Also the `train --synthetic N` options.
use std::path::PathBuf;

use anyhow::Context;

use navagent_gpu::nav::dataset::dataset_dir;
use navagent_gpu::nav::synthetic::{
    cached, generate, to_json_lines, write_atomically, RouteFacts, RouteShape, RouteStats,
    SyntheticSet,
};
use navagent_gpu::nav::{DatasetName, Scenario, StreetGraph};
use navagent_gpu::train::leak_free_instances;

#[derive(clap::Args)]
pub struct SynthArgs {
    /// VELMA-layout datasets folder; the map2seq_seen graph is read from it.
    #[arg(long, env = "NAVAGENT_DATA_DIR")]
    pub data_dir: PathBuf,
    /// The JSON Lines file to write (Map2seq split layout).
    #[arg(long)]
    pub out: PathBuf,
    #[arg(long, default_value_t = 100)]
    pub count: usize,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Replace --out when it already exists.
    #[arg(long)]
    pub force: bool,
}

/// `train`'s options for synthetic episodes.
#[derive(clap::Args)]
pub struct SyntheticArgs {
    /// Add N synthetic episodes (seen-area routes, instructions made from the route) to the
    /// training set, after the --limit of the real ones.
    #[arg(long, default_value_t = 0)]
    pub synthetic: usize,
    #[arg(long, default_value_t = 0)]
    pub synthetic_seed: u64,
    /// Folder of the synthetic episode files, one per seed, count and graph, made once and
    /// then reused.
    #[arg(long, default_value = "runs/synthetic")]
    pub synthetic_cache: PathBuf,
}

impl SyntheticArgs {
    /// The episodes asked for (none for `--synthetic 0`) and a line saying where they are.
    pub fn load(
        &self,
        graph: &StreetGraph,
        dataset: DatasetName,
    ) -> anyhow::Result<Option<SyntheticSet>> {
        if self.synthetic == 0 {
            return Ok(None);
        }
        anyhow::ensure!(
            dataset == DatasetName::Map2seq,
            "--synthetic: synthetic episodes follow Map2seq's episode rules (start heading along \
             the first link, an automatic first forward); train with --dataset map2seq"
        );
        let set = cached(
            graph,
            &self.synthetic_cache,
            self.synthetic_seed,
            self.synthetic,
        )?;
        Ok(Some(set))
    }
}

fn seen_graph(data_dir: &std::path::Path) -> anyhow::Result<StreetGraph> {
    let dir = dataset_dir(data_dir, DatasetName::Map2seq, Scenario::Seen).join("graph");
    StreetGraph::load(&dir).with_context(|| {
        format!(
            "loading the seen-area graph {} (--data-dir must hold map2seq_seen/graph)",
            dir.display()
        )
    })
}

pub fn synth(args: &SynthArgs) -> anyhow::Result<()> {
    anyhow::ensure!(
        args.count > 0,
        "--count 0: nothing to write; ask for 1 or more"
    );
    anyhow::ensure!(
        args.force || !args.out.exists(),
        "{} already exists; pass --force to replace it or choose another --out",
        args.out.display()
    );
    let graph = seen_graph(&args.data_dir)?;
    let episodes = generate(&graph, args.seed, args.count, &RouteShape::map2seq_seen())?;
    let instances: Vec<_> = episodes.iter().map(|(i, _)| i.clone()).collect();
    write_atomically(&args.out, &to_json_lines(&graph, &instances))?;
    let facts: Vec<RouteFacts> = episodes.into_iter().map(|(_, f)| f).collect();
    println!(
        "wrote {} synthetic episodes (seed {}) to {}",
        args.count,
        args.seed,
        args.out.display()
    );
    println!("synthetic: {}", RouteStats::of(&facts));
    // The real routes they imitate, when the seen splits are there.
    let splits = ["dev".to_string(), "test".to_string()];
    match leak_free_instances(
        &args.data_dir,
        DatasetName::Map2seq,
        Scenario::Seen,
        &splits,
    ) {
        Ok(set) => {
            let real: Vec<RouteFacts> = set
                .kept
                .iter()
                .map(|i| RouteFacts::of(&set.graph, i, DatasetName::Map2seq))
                .collect();
            println!(
                "real (leak-free map2seq_seen dev+test): {}",
                RouteStats::of(&real)
            );
        }
        Err(e) => eprintln!("(no real seen routes to compare with: {e})"),
    }
    Ok(())
}
