//! The landmark text extractor: the output parser and grounding filter on hand-written model
//! outputs (the VELMA file: tests/landmarks_file.rs), and extraction with the real
//! SmolLM2-135M-Instruct (fetched by weights/fetch_smollm2.sh). `cargo test --test landmarks -- --ignored --nocapture`
//! measures precision/recall of SmolLM2 against the GPT-3 lists on Map2seq dev.
mod common;

use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::OnceLock;

use common::{fetched, gpu_with};
use navagent_gpu::agent::landmarks::{
    filter_grounded, grounded, parse_landmarks, prompt_template, prompt_text, ExtractorConfig,
    LandmarkExtractor, LandmarkFile, ListScores, PromptChoice, PROMPT_SETS,
};
use navagent_gpu::gpu::Variant;
use navagent_gpu::model::llama::{Llama, LoadOptions};

fn s(v: &[&str]) -> Vec<String> {
    v.iter().map(|x| x.to_string()).collect()
}

#[test]
fn parser_reads_the_prompt_format() {
    assert_eq!(
        parse_landmarks("Landmarks: Duane Reade; Luigi's Pizza; the mailbox; post office"),
        s(&["Duane Reade", "Luigi's Pizza", "mailbox", "post office"])
    );
    assert_eq!(parse_landmarks("Landmarks: none"), Vec::<String>::new());
    assert_eq!(parse_landmarks("None."), Vec::<String>::new());
    assert_eq!(parse_landmarks(""), Vec::<String>::new());
}

#[test]
fn parser_reads_numbered_bulleted_and_comma_lists() {
    let numbered =
        "Landmarks:\n1. a subway entrance\n2. Staples\n3) the library\n\nInstruction: Go \
                    left at Macy's.\nLandmarks:\n1. Macy's";
    assert_eq!(
        parse_landmarks(numbered),
        s(&["subway entrance", "Staples", "library"])
    );
    let bullets = "- Key Food\n* bike rental\n• \"Dunkin' Donuts\"\n- key food";
    assert_eq!(
        parse_landmarks(bullets),
        s(&["Key Food", "bike rental", "Dunkin' Donuts"])
    );
    // Route context around a name is trimmed; a shortened repeat of a name is dropped.
    assert_eq!(
        parse_landmarks(
            "Landmarks: East West Bank to your right; light with the Apple Store; Simply; \
             Simply Bakery; plaza on the right side"
        ),
        s(&["East West Bank", "Apple Store", "Simply Bakery", "plaza"])
    );
    assert_eq!(
        parse_landmarks("Landmarks: Chase Bank, an ATM, Chase Bank, (1) the park."),
        s(&["Chase Bank", "ATM", "park"])
    );
    // Trailing junk after the list: a new turn or a chat token ends it.
    assert_eq!(
        parse_landmarks("Landmarks: CVS; laundromat\n<|im_end|>\nInstruction: pass Rite Aid"),
        s(&["CVS", "laundromat"])
    );
}

#[test]
fn filter_keeps_only_landmarks_grounded_in_the_instruction() {
    let instr = "Turn right at the intersection with Vbar Seaport on the corner. At the next \
                 T-intersection with Abercrombie in front of you, turn right. Go past McDonald’s \
                 and stop just after the florists on the right.";
    assert!(grounded("Vbar Seaport", instr));
    assert!(grounded("a florist", instr), "plural in the instruction");
    assert!(
        grounded("McDonald's", instr),
        "curly apostrophe in the instruction"
    );
    assert!(!grounded("Starbucks", instr), "not in the instruction");
    assert!(!grounded("Vbar Hotel", instr), "one content word missing");
    assert!(!grounded("the intersection", instr), "street structure");
    assert!(!grounded("next T-intersection", instr), "street structure");
    assert!(
        !grounded("2nd set of lights", "Go to the 2nd set of lights."),
        "street structure"
    );
    assert!(
        grounded("7-Eleven", "Stop at the 7-Eleven."),
        "a name with a number"
    );
    for nav in [
        "double intersection",
        "4-way intersection",
        "Merge with a road",
    ] {
        assert!(!grounded(nav, &format!("At the {nav} go on.")), "{nav}");
    }
    assert!(
        !grounded("Turn right at the intersection with Vbar Seaport", instr),
        "a sentence, not a phrase"
    );
    let (kept, dropped) = filter_grounded(
        s(&["Abercrombie", "bike rental", "corner", "McDonald's"]),
        instr,
    );
    assert_eq!(kept, s(&["Abercrombie", "McDonald's"]));
    assert_eq!(dropped, s(&["bike rental", "corner"]));
}

#[test]
fn prompt_sets_are_ten_sets_of_three_grounded_examples() {
    assert_eq!(PROMPT_SETS.len(), 10);
    let mut n = 0;
    for set in &PROMPT_SETS {
        for e in set {
            for l in e.landmarks {
                assert!(grounded(l, e.instruction), "{l:?} in {:?}", e.instruction);
                assert!(
                    e.instruction.contains(l),
                    "{l:?} is copied from {:?}",
                    e.instruction
                );
                n += 1;
            }
            // The worked answer is what the parser reads back.
            let answer = if e.landmarks.is_empty() {
                "Landmarks: none".to_string()
            } else {
                format!("Landmarks: {}", e.landmarks.join("; "))
            };
            assert_eq!(parse_landmarks(&answer), s(e.landmarks));
        }
    }
    assert!(n >= 60, "{n} landmarks in the 30 examples");
    let p = prompt_text(3, "Go past the\n Apple Store.");
    assert!(p.starts_with("Instruction: Go to the intersection with Whole Foods"));
    assert!(p.contains("\nLandmarks: Le Pain Quotidien; bench\n\nInstruction: "));
    assert!(p.ends_with("\n\nInstruction: Go past the Apple Store.\nLandmarks:"));
    assert_eq!(p.matches("Instruction: ").count(), 4);
    assert_eq!(prompt_template(3).matches("{}").count(), 1);
    // The choice by instruction is stable and uses every set over a few hundred instructions.
    let sets: std::collections::HashSet<usize> = (0..200)
        .map(|i| PromptChoice::ByInstruction.set_for(&format!("Walk {i} blocks")))
        .collect();
    assert_eq!(sets.len(), 10);
    assert_eq!(
        PromptChoice::ByInstruction.set_for("Walk 3 blocks"),
        PromptChoice::ByInstruction.set_for("Walk 3 blocks ")
    );
}

#[test]
fn list_scores_compare_normalised_phrases() {
    let mut sc = ListScores::default();
    sc.add(
        &s(&["bike rental", "Key Food", "tree"]),
        &s(&["a bike rental", "Key Food", "an overpass"]),
    );
    assert_eq!((sc.true_positive, sc.predicted, sc.reference), (2, 3, 3));
    assert!((sc.precision() - 2.0 / 3.0).abs() < 1e-12);
    assert!((sc.f1() - 2.0 / 3.0).abs() < 1e-12);
}

// ---------------------------------------------------------------------------------------------
// The real SmolLM2

fn weights() -> PathBuf {
    // Fetched on first use, as on a fresh clone.
    fetched(
        "weights/cache/SmolLM2-135M-Instruct-Q4_1.gguf",
        "fetch_smollm2.sh",
    )
}

fn model() -> &'static Llama {
    static M: OnceLock<Llama> = OnceLock::new();
    M.get_or_init(|| {
        Llama::load(
            gpu_with(Variant::Register),
            &weights(),
            &LoadOptions::default(),
        )
        .unwrap_or_else(|e| panic!("{e}"))
    })
}

#[test]
fn smollm2_extracts_grounded_landmarks_and_caches_them() {
    let items: Vec<(String, String)> = [
        ("a", "Head to the light and turn right. Go past the Starbucks on your left and stop in front of the bank."),
        ("b", "Turn left at the intersection with the pizza place on the corner. Walk past the church and stop at the bus stop."),
        ("c", "Go straight through two lights. Turn right when you see Walgreens and stop next to the park."),
    ]
    .iter()
    .map(|(i, t)| (i.to_string(), t.to_string()))
    .collect();
    let cache_dir = common::cli::scratch("landmarks-extract").join("cache");
    let config = ExtractorConfig {
        max_tokens: 24,
        batch: 3,
        cache_dir: Some(cache_dir.clone()),
        ..Default::default()
    };
    let ex = LandmarkExtractor::new(model(), &weights(), config).unwrap();
    let (out, stats) = ex.extract(&items, |_, _| {}).unwrap();
    println!("{stats:?}");
    assert_eq!(stats.cached, 0);
    for e in &out {
        println!(
            "{} set {}: {:?} -> {:?} (dropped {:?})",
            e.id, e.prompt_set, e.raw, e.landmarks, e.dropped
        );
        assert!(
            !e.landmarks.is_empty(),
            "{}: nothing from {:?}",
            e.id,
            e.raw
        );
        for l in &e.landmarks {
            assert!(
                grounded(l, &e.instruction),
                "{l:?} not in {:?}",
                e.instruction
            );
        }
    }
    // A rerun reads everything from the cache and gives the same lists.
    let (again, stats2) = ex.extract(&items, |_, _| {}).unwrap();
    assert_eq!(stats2.cached, 3);
    assert_eq!(stats2.generated_tokens, 0);
    for (a, b) in out.iter().zip(&again) {
        assert_eq!(a.landmarks, b.landmarks);
        assert!(b.cached);
    }
    let cache_files: Vec<_> = std::fs::read_dir(&cache_dir).unwrap().collect();
    assert_eq!(cache_files.len(), 1, "one file per model");
}

/// Precision/recall of SmolLM2 (filtered and not) against the GPT-3 lists on the first N
/// Map2seq unseen dev instructions after the first NAVAGENT_LANDMARK_SKIP (N =
/// NAVAGENT_LANDMARK_N, default 20). Raw outputs are cached in the temp folder.
#[test]
#[ignore]
fn smollm2_against_gpt3_lists() {
    let data = PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../shared/data"));
    let f = LandmarkFile::read(&data.join("landmarks/map2seq/5shot_unfiltered.json")).unwrap();
    let n: usize = std::env::var("NAVAGENT_LANDMARK_N")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(20);
    let skip: usize = std::env::var("NAVAGENT_LANDMARK_SKIP")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(0);
    let dev = navagent_gpu::nav::Dataset::load(
        &data,
        navagent_gpu::nav::DatasetName::Map2seq,
        navagent_gpu::nav::Scenario::Unseen,
        "dev",
    )
    .unwrap();
    let items: Vec<(String, String)> = dev
        .instances
        .iter()
        .skip(skip)
        .take(n)
        .map(|i| (i.id.clone(), i.navigation_text.clone()))
        .collect();
    // Raw outputs cached across runs, so filter changes are re-measured for free.
    let config = ExtractorConfig {
        filter: false,
        cache_dir: Some(std::env::temp_dir().join("navagent-landmark-bench-cache")),
        ..Default::default()
    };
    let ex = LandmarkExtractor::new(model(), &weights(), config).unwrap();
    let (out, stats) = ex.extract(&items, |d, t| eprint!("\r{d}/{t}")).unwrap();
    eprintln!();
    let reference: HashMap<String, Vec<String>> = f.phrases();
    let mut raw = ListScores::default();
    let mut kept = ListScores::default();
    for e in &out {
        let (k, _) = filter_grounded(e.landmarks.clone(), &e.instruction);
        raw.add(&e.landmarks, &reference[&e.id]);
        kept.add(&k, &reference[&e.id]);
        println!("{}: {:?}\n    gpt3 {:?}", e.id, k, reference[&e.id]);
    }
    println!(
        "{} instructions in {:.1} s ({:.2} s each; {} prompt tokens, {} generated)",
        out.len(),
        stats.secs,
        stats.secs / out.len() as f64,
        stats.prompt_tokens,
        stats.generated_tokens
    );
    for (name, sc) in [("unfiltered", raw), ("grounded", kept)] {
        println!(
            "{name}: P {:.3} R {:.3} F1 {:.3} ({} tp, {} predicted, {} reference)",
            sc.precision(),
            sc.recall(),
            sc.f1(),
            sc.true_positive,
            sc.predicted,
            sc.reference
        );
    }
    assert!(kept.predicted > 0);
}

/// Prompt-format probe (not a check): prints SmolLM2's greedy answers under a few formats.
#[test]
#[ignore]
fn probe_prompt_formats() {
    use navagent_gpu::model::llama::GenerateOptions;
    let m = model();
    let tok = m.tokenizer.as_ref().unwrap();
    let instrs = [
        "Head to the corner with Project Cozy straight ahead and make a right. Go through another light and make a left at the following light with Mille Miglia on the corner. Head down the block and at the following light make a right. Make a left at the following light and stop just past the bagel shop.",
        "Go to second set of lights and turn left. You will immediately be at another set of lights, turn right. Go to next set of lights and turn left. Lin Zexu is on your left. Follow this road around the bend past a bicycle rental and Chatham Green Professional Suites. Take the first left and stop at the St. James Church on the left.",
        "Head to the light and turn right. Go past the Starbucks on your left and stop in front of the bank.",
    ];
    let set = &PROMPT_SETS[1];
    let answer = |l: &[&str]| {
        if l.is_empty() {
            "none".to_string()
        } else {
            l.join("; ")
        }
    };
    let which = std::env::var("PROBE").unwrap_or_else(|_| "ABC".into());
    let mut prompts: Vec<(String, String)> = Vec::new();
    for q in instrs {
        if which.contains('A') {
            // chat turns, default system
            let mut msgs: Vec<(String, String)> = Vec::new();
            for e in set {
                msgs.push((
                    "user".into(),
                    format!("List the landmarks in: {}", e.instruction),
                ));
                msgs.push(("assistant".into(), answer(e.landmarks)));
            }
            msgs.push(("user".into(), format!("List the landmarks in: {q}")));
            let r: Vec<(&str, &str)> = msgs.iter().map(|(a, b)| (a.as_str(), b.as_str())).collect();
            prompts.push(("A".into(), tok.chat_prompt(&r)));
        }
        if which.contains('B') {
            let mut p = String::new();
            for e in set {
                p.push_str(&format!(
                    "Instruction: {}\nLandmarks: {}\n\n",
                    e.instruction,
                    answer(e.landmarks)
                ));
            }
            p.push_str(&format!("Instruction: {q}\nLandmarks:"));
            prompts.push(("B".into(), p));
        }
        if which.contains('C') {
            let mut p = String::from("Extract the landmarks (shops, buildings, objects) from each navigation instruction.\n\n");
            for e in set {
                p.push_str(&format!(
                    "Instruction: {}\nLandmarks: {}\n\n",
                    e.instruction,
                    answer(e.landmarks)
                ));
            }
            p.push_str(&format!("Instruction: {q}\nLandmarks:"));
            prompts.push(("C".into(), tok.chat_prompt(&[("user", &p)])));
        }
        if which.contains('D') {
            let mut p = String::new();
            for e in set {
                p.push_str(&format!("{}\nLandmarks:\n", e.instruction));
                if e.landmarks.is_empty() {
                    p.push_str("None\n");
                }
                for (i, l) in e.landmarks.iter().enumerate() {
                    p.push_str(&format!("{}. {l}\n", i + 1));
                }
                p.push('\n');
            }
            p.push_str(&format!("{q}\nLandmarks:\n"));
            prompts.push(("D".into(), p));
        }
    }
    let ids: Vec<Vec<u32>> = prompts
        .iter()
        .map(|(_, p)| tok.encode(p).unwrap())
        .collect();
    let mut stop = m.config.eos.clone();
    for s in ["\n\n", "<|im_end|>"] {
        stop.extend(
            tok.inner
                .encode(s, false)
                .unwrap()
                .get_ids()
                .iter()
                .copied(),
        );
    }
    let opts = GenerateOptions {
        max_tokens: 30,
        stop,
        ..Default::default()
    };
    let t = std::time::Instant::now();
    let outs = m.generate_batch(&ids, &opts).unwrap();
    println!(
        "{:.1} s, prefill {:.1} s, {} prompt tokens",
        t.elapsed().as_secs_f64(),
        outs[0].prefill_secs,
        ids.iter().map(|i| i.len()).sum::<usize>()
    );
    for ((name, _), g) in prompts.iter().zip(&outs) {
        println!("{name}: {:?}", tok.decode(&g.tokens).unwrap());
    }
}
