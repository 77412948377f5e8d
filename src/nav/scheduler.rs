//! Runs many episodes at once: each step gathers the requests of every live episode into one
//! batch for the agent, applies the actions, retires finished episodes (scoring them) and
//! refills the batch from the queue.
use std::time::{Duration, Instant};

use super::action::Action;
use super::agent::{Agent, DecisionRecord, StepRequest};
use super::dataset::Dataset;
use super::episode::Episode;
use super::error::{NavError, NavResult};
use super::graph::PanoIdx;
use super::metrics::{evaluate_path, AggregateMetrics, InstanceMetrics};
use super::progress::RunProgress;
use super::topology_map::TopologyMap;

#[derive(Clone, Debug)]
pub struct SchedulerConfig {
    /// Episodes live at once (the agent's batch size).
    pub batch_size: usize,
    /// Draw the progress bar (still hidden when stderr is not a terminal).
    pub progress: bool,
}

impl Default for SchedulerConfig {
    fn default() -> Self {
        Self {
            batch_size: 64,
            progress: true,
        }
    }
}

#[derive(Clone, Debug)]
pub struct EpisodeResult {
    /// Position in the dataset's instance list.
    pub episode: usize,
    pub id: String,
    /// The validated actions the agent chose (Map2seq's automatic forward not included), so
    /// replaying them reproduces the path.
    pub actions: Vec<Action>,
    pub path: Vec<PanoIdx>,
    /// Ended by stop rather than by the step cap.
    pub stopped: bool,
    pub metrics: InstanceMetrics,
    /// What the agent recorded of each decision (empty for agents that keep no record).
    pub decisions: Vec<DecisionRecord>,
}

pub struct RunSummary {
    /// In instance order (the order of the selection, which is ascending for `run_episodes`).
    pub results: Vec<EpisodeResult>,
    /// Agent steps applied (one per request).
    pub steps: u64,
    /// Agent calls (one per batch).
    pub batches: u64,
    pub elapsed: Duration,
    pub aggregate: AggregateMetrics,
}

impl RunSummary {
    pub fn steps_per_second(&self) -> f64 {
        self.steps as f64 / self.elapsed.as_secs_f64().max(1e-9)
    }
}

struct Live<'g> {
    /// Position in the dataset.
    episode: usize,
    /// Position in the selection (where its result goes).
    slot: usize,
    ep: Episode<'g>,
    topology: Option<TopologyMap>,
}

/// Runs `agent` on every instance of `dataset`.
pub fn run_episodes(
    dataset: &Dataset,
    agent: &mut dyn Agent,
    config: &SchedulerConfig,
) -> NavResult<RunSummary> {
    let all: Vec<usize> = (0..dataset.instances.len()).collect();
    run_selected(dataset, &all, agent, config, &mut |_| Ok(()))
}

/// Runs `agent` on the instances at `selection` (positions in `dataset.instances`, each at
/// most once) and calls `on_finished` with each episode as it ends, before the next step, so
/// a caller can save it at once. Episodes keep their position in the split as their number
/// ([`StepRequest::episode`]), so a shard or a resumed run sees the same episode numbers as
/// one run over the whole split.
pub fn run_selected(
    dataset: &Dataset,
    selection: &[usize],
    agent: &mut dyn Agent,
    config: &SchedulerConfig,
    on_finished: &mut dyn FnMut(&EpisodeResult) -> NavResult<()>,
) -> NavResult<RunSummary> {
    let started = Instant::now();
    let graph = &dataset.graph;
    let n = selection.len();
    let batch_size = config.batch_size.max(1);
    let want_map = agent.wants_topology_map();
    let progress = RunProgress::new(n, config.progress);
    let mut results: Vec<Option<EpisodeResult>> = vec![None; n];
    let mut live: Vec<Live<'_>> = Vec::with_capacity(batch_size);
    let mut next = 0usize;
    let (mut steps, mut batches, mut done, mut correct) = (0u64, 0u64, 0usize, 0usize);
    let mut actions = Vec::with_capacity(batch_size);

    loop {
        // Refill from the queue (a fresh episode always asks: the cap is far away).
        while live.len() < batch_size && next < n {
            let episode = selection[next];
            let inst = &dataset.instances[episode];
            agent.begin_episode(episode, inst)?;
            let ep = Episode::start(graph, inst, dataset.name);
            let topology = want_map.then(|| {
                let mut m = TopologyMap::new();
                for s in ep.nav.states() {
                    m.update(graph, *s);
                }
                m
            });
            live.push(Live {
                episode,
                slot: next,
                ep,
                topology,
            });
            next += 1;
        }
        if live.is_empty() {
            break;
        }

        actions.clear();
        {
            let batch: Vec<StepRequest<'_>> = live
                .iter()
                .map(|l| StepRequest {
                    episode: l.episode,
                    instance: &dataset.instances[l.episode],
                    dataset: dataset.name,
                    navigator: &l.ep.nav,
                    topology: l.topology.as_ref(),
                    step: l.ep.agent_steps(),
                })
                .collect();
            agent.act(&batch, &mut actions)?;
        }
        if actions.len() != live.len() {
            return Err(NavError::BatchSize {
                agent: agent.name().to_string(),
                expected: live.len(),
                got: actions.len(),
            });
        }
        batches += 1;
        steps += live.len() as u64;

        let mut i = 0;
        while i < live.len() {
            let l = &mut live[i];
            l.ep.apply(actions[i]);
            if let Some(m) = l.topology.as_mut() {
                m.update(graph, l.ep.nav.state());
            }
            if l.ep.wants_action() {
                i += 1;
                continue;
            }
            // swap_remove keeps the batch dense; `actions` is realigned the same way.
            let finished = live.swap_remove(i);
            actions.swap_remove(i);
            let inst = &dataset.instances[finished.episode];
            let metrics = evaluate_path(graph, &inst.route, finished.ep.nav.path())?;
            let decisions = agent.take_decisions(finished.episode);
            agent.end_episode(finished.episode);
            done += 1;
            correct += metrics.tc as usize;
            let result = EpisodeResult {
                episode: finished.episode,
                id: inst.id.clone(),
                actions: finished.ep.agent_actions().to_vec(),
                path: finished.ep.nav.path().to_vec(),
                stopped: finished.ep.stopped(),
                metrics,
                decisions,
            };
            on_finished(&result)?;
            results[finished.slot] = Some(result);
            progress.update(done, steps, correct);
        }
    }
    progress.finish();
    let results: Vec<EpisodeResult> = results
        .into_iter()
        .map(|r| r.expect("every episode retires"))
        .collect();
    let aggregate = AggregateMetrics::from_instances(results.iter().map(|r| &r.metrics));
    Ok(RunSummary {
        results,
        steps,
        batches,
        elapsed: started.elapsed(),
        aggregate,
    })
}
