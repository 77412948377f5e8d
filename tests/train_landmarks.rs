//! `train --task landmarks`: the landmark extractor's adapter learns instruction → GPT-3's
//! phrase list from the VELMA landmark file, with no instruction of an unseen split; the
//! sequences are the extractor's trained prompt; `landmarks --lora` then extracts with it, on
//! a cache key of its own.
mod common;

use std::collections::HashSet;
use std::path::{Path, PathBuf};
use std::process::Command;

use common::cli::{err, ok, scratch};
use navagent_gpu::agent::landmarks::{
    answer_text, prompt_prefix, prompt_query, LandmarkFile, TRAINED_PROMPT, TRAINED_PROMPT_HEADER,
};
use navagent_gpu::model::loaders::gguf::GgufFile;
use navagent_gpu::model::tokenizer::TextTokenizer;
use navagent_gpu::nav::{Dataset, DatasetName, Scenario};
use navagent_gpu::train::{landmark_training_set, unseen_instructions};

const REAL: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../shared/data");

fn model() -> PathBuf {
    common::fetched(
        "weights/cache/SmolLM2-135M-Instruct-Q4_1.gguf",
        "fetch_smollm2.sh",
    )
}

fn landmark_file() -> PathBuf {
    Path::new(REAL).join("landmarks/map2seq/5shot_unfiltered.json")
}

#[test]
fn pairs_are_leak_free_and_laid_out_as_the_trained_prompt() {
    let tok = TextTokenizer::from_gguf(&GgufFile::open(model()).unwrap()).unwrap();
    let file = LandmarkFile::read(&landmark_file()).unwrap();
    let (ids, texts) = unseen_instructions(Path::new(REAL), DatasetName::Map2seq).unwrap();
    let set = landmark_training_set(&file, &ids, &texts, &tok).unwrap();
    // The file holds GPT-3's lists for all 800 unseen dev instructions: none is kept.
    let dev = Dataset::load(
        Path::new(REAL),
        DatasetName::Map2seq,
        Scenario::Unseen,
        "dev",
    )
    .unwrap();
    let dev_ids: HashSet<String> = dev.instances.iter().map(|i| i.id.clone()).collect();
    assert_eq!(set.read, file.instances.len());
    assert_eq!(set.dropped_unseen_id, 800);
    assert_eq!(
        set.sequences.len() + set.dropped_unseen_id + set.dropped_unseen_text,
        set.read
    );
    assert!(set.sequences.iter().all(|(id, _)| !dev_ids.contains(id)));
    let dev_texts: HashSet<String> = dev
        .instances
        .iter()
        .map(|i| {
            i.navigation_text
                .split_whitespace()
                .collect::<Vec<_>>()
                .join(" ")
        })
        .collect();
    for (id, _) in &set.sequences {
        let text = &file.instances[id].instructions;
        assert!(!dev_texts.contains(&text.split_whitespace().collect::<Vec<_>>().join(" ")));
    }

    // Layout: header, query, answer, newline; loss on the answer and the newline only.
    for (id, seq) in set.sequences.iter().take(20) {
        let record = &file.instances[id];
        let prompt = prompt_prefix(TRAINED_PROMPT) + &prompt_query(&record.instructions);
        let answer = answer_text(&record.unfiltered) + "\n";
        assert_eq!(tok.decode(&seq.tokens).unwrap(), prompt.clone() + &answer);
        assert_eq!(tok.decode(&seq.targets).unwrap(), answer, "{id}");
        let n = seq.tokens.len();
        assert_eq!(seq.targets.len(), seq.loss_rows.len());
        for (k, (&row, &t)) in seq.loss_rows.iter().zip(&seq.targets).enumerate() {
            assert_eq!(row as usize, n - seq.targets.len() + k - 1);
            assert_eq!(seq.tokens[row as usize + 1], t);
        }
        // The prompt part is what the extractor feeds: the header with BOS, the query without.
        let mut fed = tok.encode(TRAINED_PROMPT_HEADER).unwrap();
        fed.extend(
            tok.encode_piece(&prompt_query(&record.instructions))
                .unwrap(),
        );
        assert_eq!(&seq.tokens[..n - seq.targets.len()], &fed[..]);
    }
    let empty = set
        .sequences
        .iter()
        .find(|(id, _)| file.instances[id].unfiltered.is_empty())
        .expect("some instruction has no landmark");
    assert_eq!(tok.decode(&empty.1.targets).unwrap(), " none\n");
}

fn navagent(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_navagent-gpu"))
        .args(args)
        .env_remove("NAVAGENT_DATA_DIR")
        .output()
        .unwrap()
}

#[test]
fn a_trained_adapter_extracts_on_its_own_cache_key() {
    let dir = scratch("train-landmarks");
    let out = dir.join("train");
    let model = model();
    let model = model.to_str().unwrap();
    let printed = ok(&navagent(&[
        "train",
        "--task",
        "landmarks",
        "--data-dir",
        REAL,
        "--limit",
        "4",
        "--max-steps",
        "1",
        "--batch-size",
        "4",
        "--train-layers",
        "1",
        "--quiet",
        "--model",
        model,
        "--out",
        out.to_str().unwrap(),
    ]));
    assert!(printed.contains("1 steps"), "{printed}");
    let data = std::fs::read_to_string(out.join("data.txt")).unwrap();
    assert!(
        data.contains("kept 6072, dropped 800 whose id is in an unseen split")
            && data.contains("training on 4 instructions"),
        "{data}"
    );
    let lora = out.join("lora");
    let cache = dir.join("cache");
    let extract = |extra: &[&str], file: &str| {
        let path = dir.join(file);
        let mut args = vec![
            "landmarks",
            "--limit",
            "2",
            "--max-tokens",
            "12",
            "--quiet",
            "--model",
            model,
            "--cache-dir",
            cache.to_str().unwrap(),
            "--out",
            path.to_str().unwrap(),
        ];
        args.extend_from_slice(extra);
        (ok(&navagent(&args)), LandmarkFile::read(&path).unwrap())
    };
    let with = ["--lora", lora.to_str().unwrap()];
    let (first, trained) = extract(&with, "trained.json");
    assert!(
        first.contains("2 instructions (0 from the cache)"),
        "{first}"
    );
    assert!(trained.prompt_template.starts_with(TRAINED_PROMPT_HEADER));
    let (again, _) = extract(&with, "trained.json");
    assert!(
        again.contains("2 instructions (2 from the cache)"),
        "{again}"
    );
    // The base model's few-shot outputs are other entries of the same cache.
    let (few, few_file) = extract(&["--few-shot"], "few.json");
    assert!(few.contains("2 instructions (0 from the cache)"), "{few}");
    assert!(!few_file.prompt_template.starts_with(TRAINED_PROMPT_HEADER));

    // Options of the navigation task are refused with the landmark task, before any work.
    let e = err(&navagent(&[
        "train",
        "--task",
        "landmarks",
        "--data-dir",
        REAL,
        "--val-limit",
        "5",
        "--model",
        model,
        "--out",
        dir.join("refused").to_str().unwrap(),
    ]));
    assert!(
        e.contains("--task landmarks trains the extractor's adapter only"),
        "{e}"
    );
    let e = err(&navagent(&[
        "landmarks",
        "--limit",
        "1",
        "--model",
        model,
        "--out",
        dir.join("x.json").to_str().unwrap(),
        "--lora",
        dir.join("no-such-adapter").to_str().unwrap(),
    ]));
    assert!(
        e.contains("no-such-adapter") && e.contains("train --task landmarks"),
        "{e}"
    );
}

/// The shipped adapter (weights/landmark-lora, weights/README.md) is what `landmarks` uses
/// with no flag (the default model; another --model gets the few-shot prompts), and on the embedded sample's first 8 instructions its phrases score against
/// GPT-3's lists as measured when it was shipped (F1 0.698; the few-shot prompts 0.650).
#[test]
fn the_shipped_landmark_adapter_is_the_default() {
    let dir = scratch("shipped-landmarks");
    model(); // the default model, fetched when missing
    let out = dir.join("out.json");
    let printed = ok(&navagent(&[
        "landmarks",
        "--limit",
        "8",
        "--quiet",
        "--no-cache",
        "--reference",
        landmark_file().to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]));
    let file = LandmarkFile::read(&out).unwrap();
    assert!(file.prompt_template.starts_with(TRAINED_PROMPT_HEADER));
    let f1: f64 = printed
        .split(" F1 ")
        .nth(1)
        .and_then(|rest| rest.split_whitespace().next())
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no F1 in {printed}"));
    assert!(
        f1 >= 0.65,
        "the shipped adapter's F1 on the sample fell to {f1}: {printed}"
    );
    // Another --model (here the same file, named) gets the few-shot prompts.
    ok(&navagent(&[
        "landmarks",
        "--limit",
        "1",
        "--quiet",
        "--no-cache",
        "--model",
        model().to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]));
    let file = LandmarkFile::read(&out).unwrap();
    assert!(!file.prompt_template.starts_with(TRAINED_PROMPT_HEADER));
}

/// `run --panoramas` without a --landmarks file extracts the phrases itself, with the shipped
/// extractor adapter on the default model (both named on stderr).
#[test]
fn a_run_that_extracts_its_landmarks_uses_the_shipped_adapter() {
    common::fetch_recognizer_weights();
    model();
    let dir = scratch("run-extracts-landmarks");
    let panoramas = dir.join("panoramas");
    std::fs::create_dir_all(&panoramas).unwrap();
    let o = navagent(&[
        "run",
        "--limit",
        "1",
        "--batch",
        "1",
        "--quiet",
        "--panoramas",
        panoramas.to_str().unwrap(),
        "--missing-panorama",
        "blind",
        "--out",
        dir.join("traj.jsonl").to_str().unwrap(),
    ]);
    ok(&o);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(
        stderr.contains("landmark extraction: LoRA adapter")
            && stderr.contains("weights/landmark-lora")
            && stderr.contains("landmarks: 1 instructions"),
        "{stderr}"
    );
}
