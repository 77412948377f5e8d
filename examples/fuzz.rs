//! Long fuzzing runs of the readers of untrusted bytes (the harness of tests/fuzz_parsers.rs):
//!
//! ```text
//! cargo run --release --example fuzz -- --target gguf --cases 1000000 --seed 1
//! cargo run --release --example fuzz -- --target gguf --seed 1 --replay 4711 --out case/
//! ```
//! `--target all` runs every reader in turn; `--max-seconds T` stops a target after the chunk
//! of 10,000 cases that passes T seconds (the count printed is the number run). Findings (panics, slow cases, heap beyond the
//! bound, errors that name no file) are saved under `--findings` (default target/fuzz-findings).
//! `--first C` starts at case C (a run cut short goes on where it stopped). The readers that
//! take a path write each case to a scratch folder under the temp dir: `TMPDIR=/dev/shm` (tmpfs)
//! ran them 6-21x faster on the 2-core box (less loaded then, too: BENCHMARKS.md).
#[path = "../tests/fuzz/mod.rs"]
mod fuzz;

use std::path::PathBuf;

const CHUNK: u64 = 10_000;

#[global_allocator]
static ALLOC: fuzz::alloc::CountingAlloc = fuzz::alloc::CountingAlloc;

fn main() {
    let mut target = String::from("all");
    let mut cases = 10_000u64;
    let mut seed = 1u64;
    let mut first = 0u64;
    let mut replay = None;
    let mut out = PathBuf::from("fuzz-case");
    let mut findings = PathBuf::from("target/fuzz-findings");
    let mut max_seconds = f64::INFINITY;
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        let mut value = || {
            args.next()
                .unwrap_or_else(|| usage(&format!("{a} needs a value")))
        };
        let number = |v: String| {
            v.parse::<u64>()
                .unwrap_or_else(|_| usage(&format!("{v} is not a number")))
        };
        match a.as_str() {
            "--target" => target = value(),
            "--cases" => cases = number(value()),
            "--seed" => seed = number(value()),
            "--first" => first = number(value()),
            "--replay" => replay = Some(number(value())),
            "--out" => out = PathBuf::from(value()),
            "--findings" => findings = PathBuf::from(value()),
            "--max-seconds" => max_seconds = number(value()) as f64,
            other => usage(&format!("unknown argument {other}")),
        }
    }
    let names: Vec<&str> = if target == "all" {
        fuzz::targets::NAMES.to_vec()
    } else {
        vec![target.as_str()]
    };
    let mut failed = false;
    for name in names {
        let t = fuzz::targets::target(name).unwrap_or_else(|| {
            usage(&format!(
                "no target {name}; one of {}",
                fuzz::targets::NAMES.join(", ")
            ))
        });
        if let Some(case) = replay {
            let (files, label) = fuzz::case_files(&t, seed, case);
            let _ = std::fs::remove_dir_all(&out);
            for (n, b) in &files {
                let p = out.join(n);
                std::fs::create_dir_all(p.parent().expect("folder")).expect("replay folder");
                std::fs::write(&p, b).expect("replay file");
            }
            println!(
                "{name} seed {seed} case {case} (from seed file {label:?}) written to {}",
                out.display()
            );
            return;
        }
        // In chunks, so that `--max-seconds` can stop a slow target with an honest count.
        let mut s = fuzz::Summary::default();
        let mut next = first;
        while next < first + cases && s.seconds < max_seconds {
            let n = CHUNK.min(first + cases - next);
            let part = fuzz::run(&t, seed, next, n, &findings);
            s.cases += part.cases;
            s.accepted += part.accepted;
            s.refused += part.refused;
            s.seconds += part.seconds;
            s.worst_heap_fraction = s.worst_heap_fraction.max(part.worst_heap_fraction);
            s.slowest_case = s.slowest_case.max(part.slowest_case);
            s.findings.extend(part.findings);
            next += n;
        }
        println!(
            "{name}: {} cases (seed {seed}, from {first}) in {:.1} s: {} accepted, {} refused, \
             slowest case {:.1} ms, worst heap peak {:.1}% of its bound, {} findings",
            s.cases,
            s.seconds,
            s.accepted,
            s.refused,
            s.slowest_case.as_secs_f64() * 1e3,
            100.0 * s.worst_heap_fraction,
            s.findings.len()
        );
        for f in &s.findings {
            failed = true;
            println!(
                "  case {}: {:?} (saved in {})",
                f.case,
                f.problem,
                f.saved.display()
            );
        }
    }
    if failed {
        std::process::exit(1);
    }
}

fn usage(why: &str) -> ! {
    eprintln!(
        "fuzz: {why}\nusage: fuzz [--target NAME|all] [--cases N] [--seed S] [--first C] \
         [--max-seconds T] [--replay C --out DIR] [--findings DIR]"
    );
    std::process::exit(2)
}
