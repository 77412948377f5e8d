//! Mutation fuzzing of every reader of untrusted bytes (issue 18): a bounded number of seeded
//! cases per reader, each of which must end in Ok or an error naming the file, without a
//! panic, a hang or a heap peak beyond its bound (tests/fuzz/). Long runs:
//! `cargo run --release --example fuzz -- --target gguf --cases 1000000 --seed 1`.
//! `FUZZ_CASES=N` changes the number of cases per reader here (default 3000).
mod fuzz;

use std::path::PathBuf;

use fuzz::targets::{target, NAMES};

#[global_allocator]
static ALLOC: fuzz::alloc::CountingAlloc = fuzz::alloc::CountingAlloc;

fn findings_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("fuzz-findings")
}

fn cases() -> u64 {
    std::env::var("FUZZ_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(3000)
}

fn check(name: &str) {
    let t = target(name).expect("target");
    let s = fuzz::run(&t, 1, 0, cases(), &findings_dir());
    eprintln!(
        "{name}: {} cases in {:.1} s ({} accepted, {} refused), slowest {:?}, worst heap {:.0}% \
         of its bound",
        s.cases,
        s.seconds,
        s.accepted,
        s.refused,
        s.slowest_case,
        100.0 * s.worst_heap_fraction
    );
    let report: Vec<String> = s
        .findings
        .iter()
        .map(|f| {
            format!(
                "case {}: {:?} (saved in {})",
                f.case,
                f.problem,
                f.saved.display()
            )
        })
        .collect();
    assert!(
        report.is_empty(),
        "{name}: {} findings:\n{}",
        report.len(),
        report.join("\n")
    );
    // A fuzzer whose cases all fail at the first byte tests nothing: some must get through.
    assert!(
        s.accepted > 0,
        "{name}: no case was accepted; the seeds or mutations are broken"
    );
}

#[test]
fn every_seed_parses_and_has_located_fields() {
    for &name in NAMES {
        let t = target(name).expect("target");
        for s in &t.seeds {
            let files: Vec<(String, Vec<u8>)> = s
                .files
                .iter()
                .map(|f| (f.name.clone(), f.bytes.clone()))
                .collect();
            let dir = std::env::temp_dir()
                .join(format!("navagent-fuzz-seed-{name}-{}", std::process::id()));
            for (n, b) in &files {
                let p = dir.join(n);
                std::fs::create_dir_all(p.parent().unwrap()).unwrap();
                std::fs::write(&p, b).unwrap();
            }
            let got = (t.parse)(&fuzz::Case {
                files: &files,
                dir: &dir,
            });
            let _ = std::fs::remove_dir_all(&dir);
            if s.label == "unsupported dtype" {
                let e = got.expect_err("an I32 tensor is refused");
                assert!(e.contains("I32") && e.contains("model.safetensors"), "{e}");
            } else {
                got.unwrap_or_else(|e| panic!("{name} seed {:?} does not parse: {e}", s.label));
            }
            for f in &s.files {
                assert!(
                    !f.fields.is_empty(),
                    "{name} seed {:?}: no field located in {}",
                    s.label,
                    f.name
                );
            }
        }
    }
}

/// Every input the fuzzer once crashed on (tests/fixtures/fuzz/<target>/<case>/, see the
/// README there) is now an error naming its file, within its heap bound.
#[test]
fn found_inputs_are_errors_naming_the_file() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/fuzz");
    let mut checked = 0;
    for &name in NAMES {
        let Ok(found) = std::fs::read_dir(root.join(name)) else {
            continue;
        };
        let t = target(name).expect("target");
        for case in found {
            let dir = case.unwrap().path();
            let files: Vec<(String, Vec<u8>)> = walk(&dir, &dir);
            let (got, peak) = fuzz::alloc::peak_during(|| {
                std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                    (t.parse)(&fuzz::Case {
                        files: &files,
                        dir: &dir,
                    })
                }))
            });
            let input: usize = files.iter().map(|(_, b)| b.len()).sum();
            let bound = fuzz::FIXED_ALLOWANCE_BYTES + t.heap_per_input_byte * input;
            assert!(
                peak <= bound,
                "{}: held {peak} bytes, over its bound {bound}",
                dir.display()
            );
            let e = match got {
                Ok(Err(e)) => e,
                Ok(Ok(())) => panic!("{}: accepted", dir.display()),
                Err(_) => panic!("{}: panicked", dir.display()),
            };
            assert!(
                files
                    .iter()
                    .any(|(f, _)| e.contains(f.rsplit('/').next().unwrap())),
                "{}: the error names no file: {e}",
                dir.display()
            );
            checked += 1;
        }
    }
    assert!(checked > 0, "no fixture under {}", root.display());
}

/// The files under `dir` as (path relative to `root`, bytes).
fn walk(root: &std::path::Path, dir: &std::path::Path) -> Vec<(String, Vec<u8>)> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            out.extend(walk(root, &p));
        } else {
            let rel = p.strip_prefix(root).unwrap().to_string_lossy().into_owned();
            out.push((rel, std::fs::read(&p).unwrap()));
        }
    }
    out.sort();
    out
}

#[test]
fn cases_repeat_from_their_seed_and_number() {
    let t = target("gguf").unwrap();
    let a = fuzz::case_files(&t, 7, 12345).0;
    let b = fuzz::case_files(&t, 7, 12345).0;
    let c = fuzz::case_files(&t, 7, 12346).0;
    assert_eq!(a, b);
    assert_ne!(a, c);
}

macro_rules! fuzz_tests {
    ($($name:ident),*) => {$(
        #[test]
        fn $name() {
            check(stringify!($name));
        }
    )*};
}

fuzz_tests!(
    gguf,
    safetensors,
    pth_legacy,
    pth_zip,
    peft,
    dataset,
    graph,
    predictions,
    trajectories,
    images
);
