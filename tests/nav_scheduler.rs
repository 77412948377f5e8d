//! The scheduler batches every live episode into one agent call, refills from the queue and
//! checks what the agent returns.
use navagent_gpu::nav::sample::map2seq_sample;
use navagent_gpu::nav::{
    run_episodes, Action, Agent, GoldAgent, NavError, NavResult, SchedulerConfig, StepRequest,
};

/// Records batch sizes and the episodes seen, then acts like the gold teacher.
#[derive(Default)]
struct Recording {
    batches: Vec<usize>,
    begun: Vec<usize>,
    ended: Vec<usize>,
    maps_seen: usize,
}

impl Agent for Recording {
    fn name(&self) -> &str {
        "recording"
    }
    fn wants_topology_map(&self) -> bool {
        true
    }
    fn begin_episode(&mut self, episode: usize, _: &navagent_gpu::nav::Instance) -> NavResult<()> {
        self.begun.push(episode);
        Ok(())
    }
    fn act(&mut self, batch: &[StepRequest<'_>], actions: &mut Vec<Action>) -> NavResult<()> {
        self.batches.push(batch.len());
        for r in batch {
            let map = r.topology.expect("asked for a map");
            assert_eq!(
                map.current_slot().map(|s| map.nodes()[s]),
                Some(r.state().pano)
            );
            self.maps_seen += 1;
        }
        GoldAgent.act(batch, actions)
    }
    fn end_episode(&mut self, episode: usize) {
        self.ended.push(episode);
    }
}

#[test]
fn one_agent_call_per_step_holding_every_live_episode() {
    let ds = map2seq_sample();
    let n = ds.instances.len();
    let mut agent = Recording::default();
    let run = run_episodes(
        &ds,
        &mut agent,
        &SchedulerConfig {
            batch_size: 8,
            progress: false,
        },
    )
    .unwrap();
    // The batch starts full and stays full while the queue lasts.
    assert_eq!(agent.batches[0], 8);
    let total: usize = agent.batches.iter().sum();
    assert_eq!(total as u64, run.steps);
    assert_eq!(agent.batches.len() as u64, run.batches);
    assert!(agent.batches.iter().all(|&b| (1..=8).contains(&b)));
    assert_eq!(agent.maps_seen, total);
    assert_eq!(agent.begun, (0..n).collect::<Vec<_>>());
    let mut ended = agent.ended.clone();
    ended.sort();
    assert_eq!(ended, (0..n).collect::<Vec<_>>());
    // Same results as with one episode at a time.
    let single = run_episodes(
        &ds,
        &mut GoldAgent,
        &SchedulerConfig {
            batch_size: 1,
            progress: false,
        },
    )
    .unwrap();
    assert_eq!(single.batches, single.steps);
    for (a, b) in run.results.iter().zip(&single.results) {
        assert_eq!((&a.id, &a.path, &a.actions), (&b.id, &b.path, &b.actions));
    }
    assert_eq!(run.aggregate.tc, 100.0);
}

struct Short;
impl Agent for Short {
    fn name(&self) -> &str {
        "short"
    }
    fn act(&mut self, batch: &[StepRequest<'_>], actions: &mut Vec<Action>) -> NavResult<()> {
        actions.extend(std::iter::repeat_n(Action::Forward, batch.len() - 1));
        Ok(())
    }
}

#[test]
fn a_wrong_number_of_actions_is_an_error() {
    let ds = map2seq_sample();
    let e = run_episodes(
        &ds,
        &mut Short,
        &SchedulerConfig {
            batch_size: 4,
            progress: false,
        },
    )
    .err()
    .unwrap();
    assert!(
        matches!(
            e,
            NavError::BatchSize {
                expected: 4,
                got: 3,
                ..
            }
        ),
        "{e}"
    );
    assert_eq!(
        e.to_string(),
        "agent short returned 3 actions for a batch of 4"
    );
}

#[test]
fn requests_expose_instruction_panorama_and_candidates() {
    let ds = map2seq_sample();
    struct Peek(Vec<(String, String, usize)>);
    impl Agent for Peek {
        fn name(&self) -> &str {
            "peek"
        }
        fn act(&mut self, batch: &[StepRequest<'_>], actions: &mut Vec<Action>) -> NavResult<()> {
            for r in batch {
                let fwd = r.candidates()[0];
                assert_eq!(
                    fwd.1,
                    r.navigator
                        .next_state(r.navigator.validate(Action::Forward))
                );
                self.0
                    .push((r.instruction().to_string(), r.panoid().to_string(), r.step));
                actions.push(Action::Stop);
            }
            Ok(())
        }
    }
    let mut peek = Peek(Vec::new());
    let run = run_episodes(
        &ds,
        &mut peek,
        &SchedulerConfig {
            batch_size: 64,
            progress: false,
        },
    )
    .unwrap();
    assert_eq!(peek.0.len(), ds.instances.len());
    let first = &ds.instances[0];
    assert!(peek.0[0]
        .0
        .starts_with("Head to the corner with Project Cozy"));
    // Map2seq: the agent is first asked after the automatic forward, at the route's second panorama.
    assert_eq!(peek.0[0].1, ds.graph.panoid(first.route[1]));
    assert_eq!(peek.0[0].2, 0);
    assert_eq!(run.results[0].actions, vec![Action::Stop]);
}
