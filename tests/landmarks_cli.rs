//! `navagent-gpu landmarks` through the binary on the embedded sample: the VELMA file it
//! writes, its extraction cache, and `--reference` scoring against a hand-made file.
mod common;

use std::path::Path;

use common::cli::scratch;
use navagent_gpu::agent::landmarks::{grounded, LandmarkFile};

/// `navagent-gpu landmarks` on the embedded sample: a VELMA file with the sample's ids, then a
/// rerun served from the cache, scored against a hand-made reference file.
#[test]
fn cli_writes_velma_file_and_reuses_its_cache() {
    let model = common::fetched(
        "weights/cache/SmolLM2-135M-Instruct-Q4_1.gguf",
        "fetch_smollm2.sh",
    );
    let dir = scratch("landmarks-cli");
    let out = dir.join("cli_out.json");
    let cache = dir.join("cli_cache");
    let run = |extra: &[&Path]| {
        let mut command = std::process::Command::new(env!("CARGO_BIN_EXE_navagent-gpu"));
        command
            .args([
                "landmarks",
                "--limit",
                "2",
                "--max-tokens",
                "16",
                "--quiet",
                "--model",
            ])
            .arg(&model)
            .arg("--out")
            .arg(&out)
            .arg("--cache-dir")
            .arg(&cache)
            .env_remove("NAVAGENT_DATA_DIR");
        if let Some(reference) = extra.first() {
            command.arg("--reference").arg(reference);
        }
        let o = command.output().unwrap();
        (
            o.status.success(),
            String::from_utf8_lossy(&o.stdout).into_owned(),
            String::from_utf8_lossy(&o.stderr).into_owned(),
        )
    };
    let (ok, first, err) = run(&[]);
    assert!(ok, "{first}\n{err}");
    assert!(
        first.contains("2 instructions (0 from the cache)"),
        "{first}"
    );
    let f = LandmarkFile::read(&out).unwrap();
    let sample = navagent_gpu::nav::sample::map2seq_sample();
    assert_eq!(f.instances.len(), 2);
    for inst in sample.instances.iter().take(2) {
        let r = &f.instances[&inst.id];
        assert_eq!(r.instructions, inst.navigation_text);
        assert!(
            r.instructions_id.as_ref().is_some_and(|v| v.is_u64()),
            "{r:?}"
        );
        for l in &r.unfiltered {
            assert!(grounded(l, &r.instructions), "{l:?}");
        }
    }
    assert!(f.prompt_template.ends_with("Instruction: {}\nLandmarks:"));

    // A reference holding one of the two instances: one phrase the extractor wrote and one
    // it cannot have (not in the instruction), so P = 1/k and R = 1/2 by hand.
    let scored = f
        .instances
        .values()
        .find(|r| !r.unfiltered.is_empty())
        .expect("the extractor wrote some phrase for one of the two instructions");
    let k = scored.unfiltered.len();
    assert_eq!(
        scored
            .unfiltered
            .iter()
            .collect::<std::collections::HashSet<_>>()
            .len(),
        k,
        "{scored:?}"
    );
    let mut reference = f.clone();
    reference.instances.retain(|id, _| *id == scored.id);
    let invented = "the zeppelin hangar".to_string();
    assert!(!grounded(&invented, &scored.instructions));
    reference.instances.get_mut(&scored.id).unwrap().unfiltered =
        vec![scored.unfiltered[0].clone(), invented];
    let reference_path = dir.join("cli_reference.json");
    reference.write(&reference_path).unwrap();
    let (ok, second, err) = run(&[&reference_path]);
    assert!(ok, "{second}\n{err}");
    assert!(
        second.contains("2 instructions (2 from the cache)"),
        "{second}"
    );
    let want = format!(
        "P {:.3} R 0.500 F1 {:.3} over 1 instructions (1 true positives, {k} predicted, 2 \
         reference phrases; 1 instructions not in the reference)",
        1.0 / k as f64,
        2.0 * (0.5 / k as f64) / (1.0 / k as f64 + 0.5)
    );
    assert!(second.contains(&want), "{second}\nwanted: {want}");
    assert_eq!(LandmarkFile::read(&out).unwrap(), f);

    // A reference with none of the instances is an error, after the output is written.
    reference.instances.clear();
    reference.write(&reference_path).unwrap();
    std::fs::remove_file(&out).unwrap();
    let (ok, _, err) = run(&[&reference_path]);
    assert!(!ok);
    assert!(
        err.contains("none of the 2 instructions is in the --reference file"),
        "{err}"
    );
    assert_eq!(LandmarkFile::read(&out).unwrap(), f);
}
