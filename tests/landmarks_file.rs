//! The VELMA landmark file: a round trip, errors that name the file, and the real GPT-3 file
//! of ../shared/data keyed by Map2seq id.
mod common;

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use navagent_gpu::agent::landmarks::{LandmarkFile, LandmarkRecord};
use navagent_gpu::model::error::ModelError;

fn s(v: &[&str]) -> Vec<String> {
    v.iter().map(|x| x.to_string()).collect()
}

fn temp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("navagent-landmarks-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

#[test]
fn velma_file_round_trips() {
    let mut f = LandmarkFile {
        model: serde_json::json!(["navagent-gpu", "SmolLM2-135M-Instruct-Q4_1.gguf"]),
        prompt_template: "Instruction: {}\nLandmarks:".into(),
        max_tokens: 40,
        instances: Default::default(),
    };
    for (id, iid, text, l) in [
        (
            "6918",
            Some(11913),
            "Head to Project Cozy.",
            vec!["Project Cozy"],
        ),
        ("7", None, "Go straight.", vec![]),
    ] {
        f.instances.insert(
            id.into(),
            LandmarkRecord {
                id: id.into(),
                instructions_id: iid.map(serde_json::Value::from),
                instructions: text.into(),
                unfiltered: s(&l),
            },
        );
    }
    let path = temp("round_trip.json");
    f.write(&path).unwrap();
    let raw: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    assert_eq!(
        raw["instances"]["6918"]["id"], 6918,
        "integer ids as numbers"
    );
    assert_eq!(raw["instances"]["6918"]["instructions_id"], 11913);
    let back = LandmarkFile::read(&path).unwrap();
    // An absent instructions_id is written as null and read back as that.
    f.instances.get_mut("7").unwrap().instructions_id = Some(serde_json::Value::Null);
    assert_eq!(back, f);
    let phrases = back.phrases();
    assert_eq!(phrases["6918"], s(&["Project Cozy"]));
    assert!(phrases["7"].is_empty());
}

#[test]
fn velma_file_errors_name_the_file() {
    let bad = temp("bad.json");
    std::fs::write(&bad, "{\"instances\": [").unwrap();
    let e = LandmarkFile::read(&bad).unwrap_err();
    assert!(
        matches!(e, ModelError::Format { format, .. } if format.contains("VELMA")),
        "{e}"
    );
    assert!(
        e.to_string().contains("bad.json") && e.to_string().contains("not valid JSON"),
        "{e}"
    );

    let none = temp("no_instances.json");
    std::fs::write(&none, "{\"model\": \"x\"}").unwrap();
    let e = LandmarkFile::read(&none).unwrap_err();
    assert!(matches!(e, ModelError::Format { .. }), "{e}");
    assert!(
        e.to_string().contains("no_instances.json") && e.to_string().contains("no `instances`"),
        "{e}"
    );

    let wrong = temp("wrong_id.json");
    std::fs::write(
        &wrong,
        r#"{"instances": {"5": {"id": 6, "instructions": "x", "unfiltered": []}}}"#,
    )
    .unwrap();
    let e = LandmarkFile::read(&wrong).unwrap_err().to_string();
    assert!(e.contains("wrong_id.json") && e.contains("\"5\""), "{e}");

    let missing = temp("absent.json");
    let e = LandmarkFile::read(&missing).unwrap_err();
    assert!(matches!(e, ModelError::Io { .. }), "{e}");
    assert!(e.to_string().contains("absent.json"), "{e}");
}

fn shared_data() -> Option<PathBuf> {
    let p = PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../shared/data"));
    if p.join("landmarks/map2seq/5shot_unfiltered.json").exists() {
        Some(p)
    } else {
        println!("note: {} has no landmark file; skipped", p.display());
        None
    }
}

fn gpt3_file(data: &Path) -> &'static LandmarkFile {
    static F: OnceLock<LandmarkFile> = OnceLock::new();
    F.get_or_init(|| {
        LandmarkFile::read(&data.join("landmarks/map2seq/5shot_unfiltered.json")).unwrap()
    })
}

#[test]
fn reads_the_real_velma_file_keyed_by_map2seq_id() {
    let Some(data) = shared_data() else { return };
    let f = gpt3_file(&data);
    assert_eq!(f.instances.len(), 6872);
    assert_eq!(f.max_tokens, 1024);
    assert_eq!(f.model, serde_json::json!(["openai", "text-davinci-003"]));
    assert!(f.prompt_template.ends_with("{}\nLandmarks:"));
    let p = f.phrases();
    assert_eq!(
        p["6918"],
        s(&["Project Cozy", "Mille Miglia", "a bagel shop"])
    );
    assert_eq!(p["990"], s(&["Dunkin' Donuts"]));
    assert_eq!(
        p["1017"],
        s(&[
            "Lin Zexu",
            "a bicycle rental",
            "Chatham Green Professional Suites",
            "St. James Church"
        ])
    );
    assert_eq!(
        f.instances["6918"].instructions_id,
        Some(serde_json::json!(11913))
    );
    // The keys are Map2seq `id`s: every map2seq_unseen dev instance is there with its text.
    let dev = navagent_gpu::nav::Dataset::load(
        &data,
        navagent_gpu::nav::DatasetName::Map2seq,
        navagent_gpu::nav::Scenario::Unseen,
        "dev",
    )
    .unwrap();
    assert_eq!(dev.instances.len(), 800);
    for inst in &dev.instances {
        let r = &f.instances[&inst.id];
        assert_eq!(r.instructions, inst.navigation_text, "instance {}", inst.id);
    }
}
