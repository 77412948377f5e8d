//! Scheduler throughput: gold-agent steps per second over a whole real split from
//! ../shared/data when present (else the embedded sample), environment and scoring included.
//! `cargo bench --bench scheduler`
use std::path::Path;
use std::time::Instant;

use navagent_gpu::nav::sample::map2seq_sample;
use navagent_gpu::nav::{run_episodes, Dataset, DatasetName, GoldAgent, Scenario, SchedulerConfig};

const REAL: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../shared/data");

fn main() {
    let mut sets = Vec::new();
    if Path::new(REAL).exists() {
        for name in [DatasetName::Map2seq, DatasetName::Touchdown] {
            sets.push(
                Dataset::load(Path::new(REAL), name, Scenario::Unseen, "dev")
                    .expect("real split loads"),
            );
        }
    } else {
        eprintln!("note: {REAL} absent, timing the embedded sample");
        sets.push(map2seq_sample());
    }
    let config = SchedulerConfig {
        batch_size: 64,
        progress: false,
    };
    for ds in &sets {
        // One warm-up run, then the best of five.
        let _ = run_episodes(ds, &mut GoldAgent, &config).unwrap();
        let mut best = f64::INFINITY;
        let mut steps = 0;
        for _ in 0..5 {
            let t = Instant::now();
            let run = run_episodes(ds, &mut GoldAgent, &config).unwrap();
            best = best.min(t.elapsed().as_secs_f64());
            steps = run.steps;
        }
        println!(
            "scheduler/gold {}: {} episodes, {steps} steps, best {:.1} ms, {:.0} steps/s (one core)",
            ds.label(),
            ds.instances.len(),
            best * 1e3,
            steps as f64 / best
        );
    }
}
