//! NavAgent end to end with tiny random weights (the committed tiny LLaMA fixture and a
//! random topology-map encoder) on real Map2seq episodes of the embedded sample: batching,
//! KV-cache reuse and determinism, checked against independent recomputation.
mod common;

use std::path::Path;

use navagent_gpu::agent::choice::DecisionRule;
use navagent_gpu::agent::{NavAgent, NavAgentConfig};
use navagent_gpu::gpu::Variant;
use navagent_gpu::model::llama::{Llama, LoadOptions, LogitRows, SeqInput};
use navagent_gpu::model::topo_encoder::{TopoEncoder, TopoEncoderConfig};
use navagent_gpu::nav::sample::map2seq_sample;
use navagent_gpu::nav::{run_episodes, Action, SchedulerConfig};

fn tiny_llama() -> Llama {
    let gpu = common::gpu_with(Variant::Register);
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tiny_llama");
    Llama::load(gpu, &dir, &LoadOptions::default()).unwrap()
}

fn run(
    llm: &Llama,
    map: Option<&TopoEncoder>,
    batch: usize,
    episodes: usize,
) -> Vec<(String, Vec<Action>)> {
    let mut data = map2seq_sample();
    data.truncate(episodes);
    let config = NavAgentConfig {
        batch_capacity: batch,
        max_context: 2048,
        adapter: None,
    };
    // The constrained rule: the first-decision test below scores the five words.
    let mut agent = NavAgent::new(llm, config)
        .unwrap()
        .with_decision(DecisionRule::Constrained);
    if let Some(m) = map {
        agent = agent.with_map(m).unwrap();
    }
    let summary = run_episodes(
        &data,
        &mut agent,
        &SchedulerConfig {
            batch_size: batch,
            progress: false,
        },
    )
    .unwrap();
    assert_eq!(summary.results.len(), episodes);
    assert!(agent.times.llm_forwards > 0);
    assert_eq!(
        agent.times.shared_header_reuses, episodes,
        "every episode should start from the shared header's KV rows"
    );
    eprintln!("batch {batch}: {:?}", agent.times);
    summary
        .results
        .iter()
        .map(|r| (r.id.clone(), r.actions.clone()))
        .collect()
}

#[test]
fn batched_episodes_with_the_map_equal_one_at_a_time_and_repeat_exactly() {
    let llm = tiny_llama();
    let mut cfg = TopoEncoderConfig::for_llm(llm.config.hidden);
    cfg.hidden = 16;
    cfg.attn_dim = 8;
    cfg.projector_hidden = 16;
    // A random (nonzero) projector, so the map really changes the LLM's input.
    let mut weights = TopoEncoder::init_host(&cfg, 9);
    let mut rng = navagent_gpu::rng::SplitMix64::new(4);
    for v in weights.get_mut("proj.fc2.weight").unwrap() {
        *v = rng.uniform(-0.5, 0.5) as f32;
    }
    let enc = TopoEncoder::from_host(&llm.gpu, cfg, &weights).unwrap();
    let batched = run(&llm, Some(&enc), 3, 3);
    let single = run(&llm, Some(&enc), 1, 3);
    assert_eq!(
        batched, single,
        "a batch of 3 must decide exactly as one episode at a time"
    );
    assert_eq!(
        batched,
        run(&llm, Some(&enc), 3, 3),
        "same inputs, same trajectories"
    );
    let without_map = run(&llm, None, 3, 3);
    assert_ne!(
        batched, without_map,
        "a nonzero map encoder should change some decision"
    );
}

/// The agent reuses each episode's KV cache across steps; re-running its whole prompt from
/// scratch must give the logits that picked the first action.
#[test]
fn first_decision_equals_a_fresh_prefill_of_the_whole_prompt() {
    let llm = tiny_llama();
    let actions = run(&llm, None, 2, 2);
    let data = map2seq_sample();
    let inst = &data.instances[0];
    let tok = llm.tokenizer.as_ref().unwrap();
    // The first step has no observation unless the start is an intersection.
    let graph = &data.graph;
    let mut nav = navagent_gpu::nav::Navigator::new(graph, inst.route[0], inst.start_heading_deg);
    let start = navagent_gpu::agent::prompt::header_observation(&nav, data.name);
    let header = navagent_gpu::agent::prompt::episode_header(
        &inst.navigation_text,
        data.name,
        start.as_deref(),
    );
    nav.step(Action::Forward); // Map2seq's automatic forward
    let degree = graph.out_degree(nav.state().pano);
    let obs = if degree > 2 {
        format!("There is a {degree}-way intersection.\n")
    } else {
        String::new()
    };
    let text = format!("{header}{obs}2.");
    let ids = tok.encode(&text).unwrap();
    let mut cache = llm.new_cache(1, ids.len() + 8).unwrap();
    let logits = llm
        .forward(&mut cache, &[SeqInput::tokens(&ids)], LogitRows::Last, None)
        .unwrap();
    // Byte-level tokens: every action word starts with " " then a distinct letter.
    let space = tok.inner.encode(" ", false).unwrap().get_ids()[0];
    let mut cache2 = llm.new_cache(1, ids.len() + 8).unwrap();
    let mut with_space = ids.clone();
    with_space.push(space);
    let logits2 = llm
        .forward(
            &mut cache2,
            &[SeqInput::tokens(&with_space)],
            LogitRows::Last,
            None,
        )
        .unwrap();
    assert!(!logits[0].is_empty());
    let letter = |a: Action| {
        tok.inner
            .encode(format!(" {}", a.as_str()).as_str(), false)
            .unwrap()
            .get_ids()[1]
    };
    let best = Action::ALL
        .iter()
        .copied()
        .max_by(|a, b| logits2[0][letter(*a) as usize].total_cmp(&logits2[0][letter(*b) as usize]))
        .unwrap();
    // Validation may turn the chosen action into another one (e.g. left -> forward mid-block).
    let want = nav.validate(best);
    assert_eq!(
        actions[0].1[0], want,
        "the agent's first action must be the prefill's choice"
    );
}
