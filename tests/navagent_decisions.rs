//! NavAgent's decisions and prompt as VELMA takes them, with SmolLM2-135M-Instruct's real
//! tokenizer and weights (weights/fetch_smollm2.sh): which generated token means which action,
//! when the intersection line appears (hand-made graphs whose prompts are written out by
//! hand from the reference's `get_navigation_lines`), and that the agent's KV cache receives
//! exactly the token ids teacher forcing lays out for the same episode, under both rules.
mod common;

use std::path::{Path, PathBuf};

use navagent_gpu::agent::choice::{argmax, velma_action, DecisionRule};
use navagent_gpu::agent::prompt::SHARED_HEADER;
use navagent_gpu::agent::teacher_forcing::TeacherForcing;
use navagent_gpu::agent::{NavAgent, NavAgentConfig};
use navagent_gpu::gpu::Variant;
use navagent_gpu::model::llama::{Llama, LoadOptions, LogitRows, SeqInput};
use navagent_gpu::model::loaders::gguf::GgufFile;
use navagent_gpu::model::tokenizer::TextTokenizer;
use navagent_gpu::nav::sample::{map2seq_sample, touchdown_sample};
use navagent_gpu::nav::{
    run_episodes, Action, Dataset, DatasetName, Episode, Instance, SchedulerConfig, StreetGraph,
};

fn weights() -> PathBuf {
    let p =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("weights/cache/SmolLM2-135M-Instruct-Q4_1.gguf");
    assert!(
        p.exists(),
        "{} is missing: run weights/fetch_smollm2.sh first",
        p.display()
    );
    p
}

fn tokenizer() -> TextTokenizer {
    TextTokenizer::from_gguf(&GgufFile::open(weights()).unwrap()).unwrap()
}

/// The first token of `text` and its decoded text.
fn first_token(tok: &TextTokenizer, text: &str) -> (u32, String) {
    let id = tok.encode_piece(text).unwrap()[0];
    (id, tok.decode(&[id]).unwrap())
}

#[test]
fn velma_rule_reads_smollm2_tokens_like_the_reference() {
    let tok = tokenizer();
    // Each action word's first token, as the model would generate it after "N.".
    for (text, want) in [
        (" forward", Action::Forward),
        (" left", Action::Left),
        (" right", Action::Right),
        (" stop", Action::Stop),
        // " turn_around" starts with " turn", which the reference reads as turn_around.
        (" turn_around", Action::TurnAround),
        (" turn", Action::TurnAround),
        // No action: forward (the navigator then validates it).
        (" the", Action::Forward),
        (" Turn", Action::Forward),
        (" go", Action::Forward),
        ("\n", Action::Forward),
        (" 3", Action::Forward),
    ] {
        let (id, decoded) = first_token(&tok, text);
        assert_eq!(
            velma_action(&decoded),
            want,
            "{text:?}: token {id} {decoded:?}"
        );
    }
    assert_eq!(first_token(&tok, " turn_around").1, " turn");
    // A special token decodes to nothing: forward, like the reference's empty output.
    let end = tok.encode("<|im_end|>").unwrap();
    assert_eq!(end.len(), 1, "{end:?}");
    assert_eq!(tok.decode(&end).unwrap(), "");
    assert_eq!(velma_action(&tok.decode(&end).unwrap()), Action::Forward);
}

/// A plus-shaped crossing C (4 ways) on a north-south street A - S - C - N - M; E and W are
/// dead ends.
fn crossing() -> StreetGraph {
    let nodes = "A,0,0,0,seen\nS,0,1,0,seen\nC,0,2,0,seen\nN,0,3,0,seen\nM,0,4,0,seen\n\
                 E,0,2,1,seen\nW,0,2,-1,seen\n";
    let links = "A,0,S\nS,180,A\nS,0,C\nC,180,S\nC,0,N\nN,180,C\nN,0,M\nM,180,N\n\
                 C,90,E\nE,270,C\nC,270,W\nW,90,C\n";
    StreetGraph::parse("nodes", nodes, "links", links).unwrap()
}

fn instance(g: &StreetGraph, route: &[&str], heading_deg: f64, text: &str) -> Instance {
    Instance {
        id: "hand-made".into(),
        route: route.iter().map(|p| g.index_of(p).unwrap()).collect(),
        navigation_text: text.into(),
        start_heading_deg: heading_deg,
        file_start_heading_deg: heading_deg,
        line: 1,
    }
}

/// The decoded teacher-forced prompt of `actions`, its actions and the taught words.
fn layout(
    g: &StreetGraph,
    inst: &Instance,
    dataset: DatasetName,
    actions: &[Action],
) -> (String, Vec<Action>, String) {
    let tok = tokenizer();
    let seq = TeacherForcing::new(&tok)
        .unwrap()
        .replayed(g, inst, dataset, actions, 0)
        .unwrap();
    for (&r, &t) in seq.loss_rows.iter().zip(&seq.targets) {
        assert_eq!(seq.tokens[r as usize + 1], t);
    }
    let taught = tok.decode(&seq.targets).unwrap();
    (tok.decode(&seq.tokens).unwrap(), seq.actions, taught)
}

#[test]
fn intersection_line_on_arrival_only_not_after_turning_in_place() {
    use Action::*;
    let g = crossing();
    // Map2seq from A: the automatic forward reaches S (2 ways: no line), forward arrives at C,
    // left turns in place there (no second line), forward leaves to the dead end W, stop.
    let inst = instance(&g, &["A", "S", "C", "W"], 0.0, "Turn left at the light.");
    let (text, taken, taught) = layout(
        &g,
        &inst,
        DatasetName::Map2seq,
        &[Forward, Left, Forward, Stop],
    );
    let want = format!(
        "{SHARED_HEADER}Turn left at the light.\"\nAction Sequence:\n1. forward\n2. forward\n\
         There is a 4-way intersection.\n3. left\n4. forward\n5. stop"
    );
    assert_eq!(text, want);
    assert_eq!(taken, vec![Forward, Left, Forward, Stop]);
    assert_eq!(taught, " forward left forward stop");
    let ep = navagent_gpu::nav::replay(&g, &inst, DatasetName::Map2seq, &taken);
    assert_eq!(
        ep.nav.path(),
        &inst.route[..],
        "the hand-made walk is the route"
    );

    // Map2seq from the crossing itself: its line comes at the start state, before the
    // automatic "1. forward"; turning around mid-block at N shows nothing; coming back to C
    // is a new arrival and shows the line again; turning left there does not.
    let inst = instance(&g, &["C", "N", "C", "E"], 0.0, "Go north, come back.");
    let (text, taken, _) = layout(
        &g,
        &inst,
        DatasetName::Map2seq,
        &[TurnAround, Forward, Left, Forward],
    );
    assert!(
        text.ends_with(
            "Action Sequence:\nThere is a 4-way intersection.\n1. forward\n2. turn_around\n\
             3. forward\nThere is a 4-way intersection.\n4. left\n5. forward"
        ),
        "{text}"
    );
    assert_eq!(taken, vec![TurnAround, Forward, Left, Forward]);
    let ep = navagent_gpu::nav::replay(&g, &inst, DatasetName::Map2seq, &taken);
    assert_eq!(ep.nav.path(), &inst.route[..]);

    // The prompt shows the action taken: left at the dead end W is validated to stop.
    let inst = instance(&g, &["C", "W"], 270.0, "Go west.");
    let (text, taken, _) = layout(&g, &inst, DatasetName::Map2seq, &[Left]);
    assert!(text.ends_with("1. forward\n2. stop"), "{text}");
    assert_eq!(taken, vec![Stop]);

    // Touchdown has no automatic step: the start state's line precedes "1.", and turning in
    // place at the start does not repeat it.
    let inst = instance(&g, &["C", "E"], 0.0, "Turn right.");
    let (text, taken, _) = layout(&g, &inst, DatasetName::Touchdown, &[Right, Forward, Stop]);
    assert!(
        text.ends_with(
            "\"Turn right.\"\nAction Sequence:\nThere is a 4-way intersection.\n1. right\n\
             2. forward\n3. stop"
        ),
        "{text}"
    );
    assert_eq!(taken, vec![Right, Forward, Stop]);
    let ep = navagent_gpu::nav::replay(&g, &inst, DatasetName::Touchdown, &taken);
    assert_eq!(ep.nav.path(), &inst.route[..]);
}

fn smollm2() -> Llama {
    Llama::load(
        common::gpu_with(Variant::Register),
        &weights(),
        &LoadOptions::default(),
    )
    .unwrap()
}

/// Runs the agent under `rule` on the first `n` episodes of `data`, recording its prompts,
/// and checks each against teacher forcing of the actions it took.
fn agent_prompts_match_teacher(llm: &Llama, mut data: Dataset, n: usize, rule: DecisionRule) {
    data.truncate(n);
    let config = NavAgentConfig {
        batch_capacity: n,
        max_context: 2048,
        adapter: None,
    };
    let mut agent = NavAgent::new(llm, config)
        .unwrap()
        .with_decision(rule)
        .recording_prompts();
    let summary = run_episodes(
        &data,
        &mut agent,
        &SchedulerConfig {
            batch_size: n,
            progress: false,
        },
    )
    .unwrap();
    assert_eq!(agent.times.context_stops, 0);
    let tok = llm.tokenizer.as_ref().unwrap();
    let teacher = TeacherForcing::new(tok).unwrap();
    for r in &summary.results {
        let inst = &data.instances[r.episode];
        let seq = teacher
            .replayed(&data.graph, inst, data.name, &r.actions, 0)
            .unwrap();
        assert_eq!(seq.actions, r.actions);
        // The cache never receives the last action's word (the episode ends with it).
        let want = &seq.tokens[..seq.tokens.len() - word_len(tok, *r.actions.last().unwrap())];
        let got = agent.transcript(r.episode).unwrap();
        if got != want {
            let at = got.iter().zip(want).take_while(|(a, b)| a == b).count();
            panic!(
                "{rule:?}, {} episode {}: the agent's prompt leaves the teacher layout at token \
                 {at}:\nagent:   {:?}\nteacher: {:?}",
                data.name.as_str(),
                inst.id,
                tok.decode(&got[at.saturating_sub(20)..(at + 20).min(got.len())])
                    .unwrap(),
                tok.decode(&want[at.saturating_sub(20)..(at + 20).min(want.len())])
                    .unwrap()
            );
        }
    }
    // The first decision of the first episode, from a fresh prefill of its first prompt.
    let r = &summary.results[0];
    let inst = &data.instances[r.episode];
    let first_prompt = first_step_prompt(&teacher, &data, inst, tok);
    let mut cache = llm.new_cache(1, first_prompt.len()).unwrap();
    let logits = llm
        .forward(
            &mut cache,
            &[SeqInput::tokens(&first_prompt)],
            LogitRows::Last,
            None,
        )
        .unwrap();
    let wanted = match rule {
        DecisionRule::Velma => velma_action(&tok.decode(&[argmax(&logits[0]).unwrap()]).unwrap()),
        DecisionRule::Constrained => *Action::ALL
            .iter()
            .max_by(|a, b| {
                let l = |x: &Action| {
                    logits[0][first_token(tok, &format!(" {}", x.as_str())).0 as usize]
                };
                l(a).total_cmp(&l(b))
            })
            .unwrap(),
    };
    let ep = Episode::start(&data.graph, inst, data.name);
    assert_eq!(
        r.actions[0],
        ep.nav.validate(wanted),
        "{rule:?}: the agent's first action is not the rule's reading of a fresh prefill"
    );
}

fn word_len(tok: &TextTokenizer, a: Action) -> usize {
    tok.encode_piece(&format!(" {}", a.as_str())).unwrap().len()
}

/// The prompt up to the first step number, as teacher forcing lays it out.
fn first_step_prompt(
    teacher: &TeacherForcing,
    data: &Dataset,
    inst: &Instance,
    tok: &TextTokenizer,
) -> Vec<u32> {
    let seq = teacher
        .replayed(&data.graph, inst, data.name, &[Action::Stop], 0)
        .unwrap();
    let n = seq.tokens.len() - word_len(tok, Action::Stop);
    seq.tokens[..n].to_vec()
}

#[test]
fn agent_prompt_is_the_teacher_layout_under_both_rules() {
    let llm = smollm2();
    for rule in [DecisionRule::Velma, DecisionRule::Constrained] {
        agent_prompts_match_teacher(&llm, map2seq_sample(), 2, rule);
        agent_prompts_match_teacher(&llm, touchdown_sample(), 1, rule);
    }
}
