//! The training loop on the tiny LLaMA and real gold episodes: the loss falls, the same seed
//! gives the same loss curve bit for bit, and a run resumed from a checkpoint repeats the
//! uninterrupted one (losses and final adapter bytes). Plus the leakage filter on the public
//! splits (../shared/data, when present) and the teacher-forced layout.
mod common;

use common::training::{sample_episodes, tiny_llama};

use std::path::{Path, PathBuf};

use navagent_gpu::agent::teacher_forcing::TeacherForcing;
use navagent_gpu::gpu::Variant;
use navagent_gpu::model::llama::training::Projection;
use navagent_gpu::model::llama::{Llama, LogitRows, SeqInput};
use navagent_gpu::nav::sample::map2seq_sample;
use navagent_gpu::nav::{
    run_episodes, Dataset, DatasetName, GoldAgent, Instance, Scenario, SchedulerConfig, StreetGraph,
};
use navagent_gpu::train::trainer::grad_tensors;
use navagent_gpu::train::{
    leak_free_instances, ActionWeighting, AdapterSpec, Example, TrainOptions, Trainer,
};

const REAL: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../shared/data");

fn options() -> TrainOptions {
    TrainOptions {
        adapter: AdapterSpec {
            rank: 4,
            alpha: 8.0,
            dropout: 0.0,
            targets: vec![Projection::Q, Projection::V, Projection::Down],
            layers: 1..2,
        },
        lr: 2e-2,
        min_lr: 0.0,
        warmup_steps: 1,
        epochs: 3,
        max_steps: None,
        batch_size: 2,
        weight_decay: 0.01,
        max_grad_norm: 1.0,
        seed: 7,
        map: None,
        action_weighting: ActionWeighting::None,
    }
}

fn adapter_bits(t: &Trainer) -> Vec<u32> {
    let gpu = &t.llm().gpu;
    grad_tensors(&t.params)
        .iter()
        .flat_map(|x| x.read_f32(gpu).unwrap())
        .map(f32::to_bits)
        .collect()
}

fn run(m: &Llama, ex: &[Example], steps: usize, t: Option<Trainer<'_>>) -> (Vec<f64>, Vec<u32>) {
    let mut t = t.unwrap_or_else(|| Trainer::new(m, options(), ex.len(), None).unwrap());
    let mut losses = Vec::new();
    for _ in 0..steps {
        losses.push(t.train_step(ex).unwrap().loss);
    }
    (losses, adapter_bits(&t))
}

#[test]
fn loss_falls_repeats_for_a_seed_and_resumes_bit_identically() {
    let m = tiny_llama(Variant::Register);
    let (_, ex) = sample_episodes(&m, 4, 0);
    let total = Trainer::new(&m, options(), ex.len(), None)
        .unwrap()
        .total_steps();
    assert_eq!(total, 6, "4 examples, batch 2, 3 epochs");
    let (losses, bits) = run(&m, &ex, total, None);
    eprintln!("losses {losses:?}");
    // Each epoch sees every example once: compare epoch means, first against last.
    let epoch = |e: usize| (losses[2 * e] + losses[2 * e + 1]) / 2.0;
    assert!(
        epoch(2) < 0.8 * epoch(0),
        "the loss did not fall: {losses:?}"
    );
    let (again, bits_again) = run(&m, &ex, total, None);
    assert_eq!(losses, again, "same seed, different loss curve");
    assert_eq!(bits, bits_again, "same seed, different adapter");

    // Kill after 3 steps (a checkpoint of step 3), resume in a new trainer.
    let dir = tempdir("resume");
    let mut first = Trainer::new(&m, options(), ex.len(), None).unwrap();
    for _ in 0..3 {
        first.train_step(&ex).unwrap();
    }
    first.save_checkpoint(&dir.join("checkpoint")).unwrap();
    drop(first);
    let mut second = Trainer::new(&m, options(), ex.len(), None).unwrap();
    second.resume(&dir.join("checkpoint")).unwrap();
    assert_eq!(second.step, 3);
    let (rest, bits_resumed) = run(&m, &ex, total - 3, Some(second));
    assert_eq!(rest, losses[3..], "resumed loss curve differs");
    assert_eq!(bits_resumed, bits, "resumed adapter differs");

    // Other options are refused, naming the difference.
    let mut other = Trainer::new(
        &m,
        TrainOptions {
            seed: 8,
            ..options()
        },
        ex.len(),
        None,
    )
    .unwrap();
    let err = other
        .resume(&dir.join("checkpoint"))
        .unwrap_err()
        .to_string();
    assert!(err.contains("other options"), "{err}");
}

/// LoRA dropout: the masks change the gradients (not the first loss, where B = 0 hides the
/// adapters) and are drawn per step from the seed, so a resumed run still repeats bit for bit.
#[test]
fn lora_dropout_changes_the_curve_and_resumes_bit_identically() {
    let m = tiny_llama(Variant::Register);
    let (_, ex) = sample_episodes(&m, 4, 0);
    let with_dropout = || {
        let mut o = options();
        o.adapter.dropout = 0.3;
        o
    };
    let steps = |t: &mut Trainer, n: usize| -> Vec<f64> {
        (0..n).map(|_| t.train_step(&ex).unwrap().loss).collect()
    };
    let (plain, _) = run(&m, &ex, 6, None);
    let mut whole = Trainer::new(&m, with_dropout(), ex.len(), None).unwrap();
    let dropped = steps(&mut whole, 6);
    assert_eq!(
        dropped[0], plain[0],
        "step 1 sees B = 0: {dropped:?} {plain:?}"
    );
    for (i, (a, b)) in dropped.iter().zip(&plain).enumerate().skip(1) {
        assert!(a != b, "step {}: dropout changed nothing ({a})", i + 1);
    }
    assert!(
        dropped[5] < dropped[0],
        "the loss did not fall: {dropped:?}"
    );

    let dir = tempdir("resume-dropout");
    let mut first = Trainer::new(&m, with_dropout(), ex.len(), None).unwrap();
    assert_eq!(steps(&mut first, 3), dropped[..3]);
    first.save_checkpoint(&dir.join("checkpoint")).unwrap();
    drop(first);
    let mut second = Trainer::new(&m, with_dropout(), ex.len(), None).unwrap();
    second.resume(&dir.join("checkpoint")).unwrap();
    assert_eq!(
        steps(&mut second, 3),
        dropped[3..],
        "resumed loss curve differs"
    );
    assert_eq!(
        adapter_bits(&second),
        adapter_bits(&whole),
        "resumed adapter differs"
    );
}

#[test]
fn step_zero_is_the_base_model_and_bad_specs_are_refused() {
    let m = tiny_llama(Variant::Workgroup);
    let (_, ex) = sample_episodes(&m, 1, 0);
    // B = 0 at the start: the first loss is the base model's mean token cross-entropy, which
    // an independent f64 log-softmax of the inference forward's logits gives.
    let seq = &ex[0].sequence;
    let mut cache = m.new_cache(1, seq.tokens.len()).unwrap();
    let logits = m
        .forward(
            &mut cache,
            &[SeqInput::tokens(&seq.tokens)],
            LogitRows::All,
            None,
        )
        .unwrap()
        .remove(0);
    let v = m.config.vocab;
    let want: f64 = seq
        .loss_rows
        .iter()
        .zip(&seq.targets)
        .map(|(&r, &t)| {
            let row: Vec<f64> = logits[r as usize * v..(r as usize + 1) * v]
                .iter()
                .map(|&x| x as f64)
                .collect();
            let mx = row.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
            mx + row.iter().map(|x| (x - mx).exp()).sum::<f64>().ln() - row[t as usize]
        })
        .sum::<f64>()
        / seq.targets.len() as f64;
    let mut t = Trainer::new(
        &m,
        TrainOptions {
            batch_size: 1,
            ..options()
        },
        1,
        None,
    )
    .unwrap();
    let got = t.train_step(&ex).unwrap().loss;
    assert!(
        (got - want).abs() < 1e-4 * want,
        "step-0 loss {got}, base model {want}"
    );

    for (spec, needle) in [
        (
            AdapterSpec {
                rank: 0,
                ..options().adapter
            },
            "rank 0",
        ),
        (
            AdapterSpec {
                rank: 100,
                ..options().adapter
            },
            "rank 100",
        ),
        (
            AdapterSpec {
                layers: 1..3,
                ..options().adapter
            },
            "layers",
        ),
        (
            AdapterSpec {
                targets: vec![],
                ..options().adapter
            },
            "target",
        ),
        (
            AdapterSpec {
                dropout: 1.0,
                ..options().adapter
            },
            "LoRA dropout 1 must be in [0, 1)",
        ),
    ] {
        let opts = TrainOptions {
            adapter: spec,
            ..options()
        };
        let err = Trainer::new(&m, opts, 1, None).err().unwrap().to_string();
        assert!(err.contains(needle), "{err}");
    }
}

#[test]
fn teacher_sequence_is_the_agent_prompt_with_gold_actions() {
    let m = tiny_llama(Variant::Register);
    let tok = m.tokenizer.as_ref().unwrap();
    let ds = map2seq_sample();
    let inst = &ds.instances[0];
    let seq = TeacherForcing::new(tok)
        .unwrap()
        .sequence(&ds.graph, inst, ds.name, 0)
        .unwrap();
    // The gold agent through the scheduler takes the same actions.
    let summary = run_episodes(
        &ds,
        &mut GoldAgent,
        &SchedulerConfig {
            batch_size: 1,
            progress: false,
        },
    )
    .unwrap();
    let gold = &summary.results[0];
    assert_eq!(
        seq.actions, gold.actions,
        "teacher actions differ from the gold agent's"
    );
    // The text: header, "1. forward" (Map2seq's automatic step), then numbered steps whose
    // last line is the action word the loss sits on.
    let text = tok.decode(&seq.tokens).unwrap();
    assert!(
        text.starts_with("Navigate to the described target location!"),
        "{text}"
    );
    assert!(text.contains(inst.navigation_text.trim()));
    assert!(text.contains("\n1. forward\n2."), "{text}");
    let taught: String = seq
        .targets
        .iter()
        .map(|&t| tok.decode(&[t]).unwrap())
        .collect();
    let words: String = seq
        .actions
        .iter()
        .map(|a| format!(" {}", a.as_str()))
        .collect();
    assert_eq!(taught, words);
    for (&r, &t) in seq.loss_rows.iter().zip(&seq.targets) {
        assert_eq!(
            seq.tokens[r as usize + 1],
            t,
            "loss row {r} does not predict the next token"
        );
    }
}

#[test]
fn leak_free_selection_on_the_public_splits() {
    if !Path::new(REAL).join("map2seq_seen").is_dir() {
        eprintln!("{REAL} not present: the public splits are not checked here");
        return;
    }
    let splits = ["dev".to_string(), "test".to_string()];
    let set = leak_free_instances(
        Path::new(REAL),
        DatasetName::Map2seq,
        Scenario::Seen,
        &splits,
    )
    .unwrap();
    let unseen_dev = Dataset::load(
        Path::new(REAL),
        DatasetName::Map2seq,
        Scenario::Unseen,
        "dev",
    )
    .unwrap();
    let unseen_ids: std::collections::HashSet<&str> =
        unseen_dev.instances.iter().map(|i| i.id.as_str()).collect();
    // Independently of the filter: how many seen instances the unseen dev split shares.
    let mut shared = 0;
    let mut touching = 0;
    for split in &splits {
        let ds =
            Dataset::load(Path::new(REAL), DatasetName::Map2seq, Scenario::Seen, split).unwrap();
        shared += ds
            .instances
            .iter()
            .filter(|i| unseen_ids.contains(i.id.as_str()))
            .count();
        touching += ds
            .instances
            .iter()
            .filter(|i| touches_unseen(&ds.graph, i))
            .count();
    }
    assert_eq!((set.read, shared, touching), (1600, 168, 428));
    assert_eq!(
        set.kept.len(),
        1600 - 428 - set.dropped_in_unseen_split - set.dropped_duplicate
    );
    for inst in &set.kept {
        assert!(
            !touches_unseen(&set.graph, inst),
            "{} touches the unseen area",
            inst.id
        );
        assert!(
            !unseen_ids.contains(inst.id.as_str()),
            "{} is in unseen dev",
            inst.id
        );
    }
    assert!(set.summary().contains("kept"));
}

fn touches_unseen(g: &StreetGraph, inst: &Instance) -> bool {
    inst.route
        .iter()
        .any(|&p| g.panorama(p).partition == "unseen")
}

fn tempdir(tag: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("navagent-train-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}
