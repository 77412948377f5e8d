//! Seeded mutation fuzzing on stable Rust, shared by tests/fuzz_parsers.rs (a bounded number
//! of cases per parser in CI) and examples/fuzz.rs (long runs). A case is a reproducible
//! function of (target, seed, case number): the mutated seed files, written to a scratch
//! folder for the readers that take a path. Each case must return (Ok or an error) without a
//! panic, within [`CASE_TIME_LIMIT`], and without holding more heap than its target's bound
//! (measured by the counting allocator the binary installs, alloc.rs).
#![allow(dead_code)]

pub mod alloc;
pub mod fields;
pub mod gguf_writer;
pub mod mutate;
pub mod seeds;
pub mod targets;

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use navagent_gpu::rng::SplitMix64;

use mutate::Field;

/// No case may run longer: the largest seeds parse in well under 50 ms in a debug build, so
/// a case over this is stuck (a loop the input controls), not slow.
pub const CASE_TIME_LIMIT: Duration = Duration::from_secs(5);

/// The heap every case may hold whatever its size: the scratch paths, the error text, a
/// tokenizer's fixed tables and regex (the largest fixed cost, measured in tests/fuzz_parsers.rs
/// on the seeds themselves).
pub const FIXED_ALLOWANCE_BYTES: usize = 2 << 20;

pub struct SeedFile {
    /// Path inside the case folder (may hold `/`).
    pub name: String,
    pub bytes: Vec<u8>,
    /// Located size/length/offset/count fields (found once, on the seed).
    pub fields: Vec<Field>,
    /// Line-oriented text: line edits join the mutations.
    pub text: bool,
    /// Repairs checksums after most mutations (PNG's chunk CRCs), so that a mutation reaches
    /// the code behind the check rather than stopping at it.
    pub fixup: Option<fn(&mut [u8])>,
}

pub struct Seed {
    pub label: String,
    pub files: Vec<SeedFile>,
}

/// The files of one case, and the folder they were written to (when the target reads paths).
pub struct Case<'a> {
    pub files: &'a [(String, Vec<u8>)],
    pub dir: &'a Path,
}

impl Case<'_> {
    pub fn bytes(&self, name: &str) -> &[u8] {
        &self
            .files
            .iter()
            .find(|(n, _)| n == name)
            .expect("case file")
            .1
    }
    pub fn path(&self, name: &str) -> PathBuf {
        self.dir.join(name)
    }
}

pub type Parse = Box<dyn Fn(&Case) -> Result<(), String> + Send + Sync>;

pub struct Target {
    pub name: &'static str,
    pub seeds: Vec<Seed>,
    /// Write the case's files to the scratch folder before parsing (readers that take paths).
    pub on_disk: bool,
    /// Heap a case may hold per byte of input (on top of [`FIXED_ALLOWANCE_BYTES`]).
    pub heap_per_input_byte: usize,
    pub parse: Parse,
}

#[derive(Debug)]
pub enum Problem {
    Panic(String),
    Slow(Duration),
    Heap {
        peak: usize,
        bound: usize,
    },
    /// An error whose text names none of the case's files.
    Unnamed(String),
}

#[derive(Debug)]
pub struct Finding {
    pub case: u64,
    pub problem: Problem,
    /// Where the case's files were saved.
    pub saved: PathBuf,
}

#[derive(Debug, Default)]
pub struct Summary {
    pub cases: u64,
    pub accepted: u64,
    pub refused: u64,
    pub seconds: f64,
    /// Largest heap peak of a case over its bound (1.0 = at the bound).
    pub worst_heap_fraction: f64,
    pub slowest_case: Duration,
    pub findings: Vec<Finding>,
}

fn case_rng(seed: u64, case: u64) -> SplitMix64 {
    let mut mix = SplitMix64::new(seed ^ 0x6675_7a7a);
    let salt = mix.next_u64();
    SplitMix64::new(salt ^ case.wrapping_mul(0x9E37_79B9_7F4A_7C15))
}

/// The files of case `case` (the seed's files with one of them mutated) and the seed's label.
pub fn case_files(target: &Target, seed: u64, case: u64) -> (Vec<(String, Vec<u8>)>, &str) {
    let mut rng = case_rng(seed, case);
    let s = &target.seeds[rng.below(target.seeds.len())];
    let victim = rng.below(s.files.len());
    let files = s
        .files
        .iter()
        .enumerate()
        .map(|(i, f)| {
            let bytes = if i == victim {
                let mut b = mutate::mutate(&mut rng, &f.bytes, &f.fields, f.text);
                if let Some(fix) = f.fixup.filter(|_| rng.below(4) != 0) {
                    fix(&mut b);
                }
                b
            } else {
                f.bytes.clone()
            };
            (f.name.clone(), bytes)
        })
        .collect();
    (files, &s.label)
}

/// Writes the case's files into `dir`, first emptying it when it holds other names (cases of
/// one seed overwrite the same files, which saves most of the file system's work).
fn write_case(dir: &Path, files: &[(String, Vec<u8>)]) {
    let same_names =
        files.iter().all(|(name, _)| dir.join(name).is_file()) && count_files(dir) == files.len();
    if !same_names {
        let _ = std::fs::remove_dir_all(dir);
    }
    for (name, bytes) in files {
        let path = dir.join(name);
        std::fs::create_dir_all(path.parent().expect("case file has a folder"))
            .and_then(|()| std::fs::write(&path, bytes))
            .unwrap_or_else(|e| panic!("writing fuzz case {}: {e}", path.display()));
    }
}

fn count_files(dir: &Path) -> usize {
    std::fs::read_dir(dir).map_or(0, |entries| {
        entries
            .filter_map(Result::ok)
            .map(|e| {
                let p = e.path();
                if p.is_dir() {
                    count_files(&p)
                } else {
                    1
                }
            })
            .sum()
    })
}

/// Saves a case's files under `findings/<target>-s<seed>-c<case>/`.
pub fn save_case(findings: &Path, target: &Target, seed: u64, case: u64) -> PathBuf {
    let dir = findings.join(format!("{}-s{seed}-c{case}", target.name));
    write_case(&dir, &case_files(target, seed, case).0);
    dir
}

thread_local! {
    static PANIC_AT: std::cell::RefCell<String> = const { std::cell::RefCell::new(String::new()) };
}

/// Quiet panics (the runner reports them with their input) but remember where they were.
fn install_panic_hook() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        let default = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            if std::thread::current()
                .name()
                .is_some_and(|n| n.starts_with("fuzz-"))
            {
                let at = info.location().map(|l| l.to_string()).unwrap_or_default();
                PANIC_AT.with(|p| *p.borrow_mut() = at);
            } else {
                default(info);
            }
        }));
    });
}

fn panic_text(payload: Box<dyn std::any::Any + Send>) -> String {
    let msg = payload
        .downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| payload.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "non-string panic".into());
    let at = PANIC_AT.with(|p| p.borrow().clone());
    format!("{msg} (at {at})")
}

/// Runs cases `first..first + cases` of `target` on a thread named `fuzz-<target>`, with a
/// watchdog that stops the process (naming the case) when one runs past [`CASE_TIME_LIMIT`].
pub fn run(target: &Target, seed: u64, first: u64, cases: u64, findings_dir: &Path) -> Summary {
    install_panic_hook();
    let scratch = std::env::temp_dir().join(format!(
        "navagent-fuzz-{}-{}-{seed}",
        target.name,
        std::process::id()
    ));
    let started_ms = Arc::new(AtomicU64::new(0));
    let current = Arc::new(AtomicU64::new(0));
    let done = Arc::new(AtomicBool::new(false));
    let clock = Instant::now();
    let watchdog = {
        let (started_ms, current, done) = (started_ms.clone(), current.clone(), done.clone());
        let name = target.name;
        std::thread::spawn(move || {
            while !done.load(Ordering::Relaxed) {
                std::thread::sleep(Duration::from_millis(50));
                let s = started_ms.load(Ordering::Relaxed);
                let now = clock.elapsed().as_millis() as u64;
                if s != 0 && now.saturating_sub(s) > CASE_TIME_LIMIT.as_millis() as u64 {
                    eprintln!(
                        "fuzz: target {name} seed {seed} case {} has run over {:?} (a hang); \
                         write it out with `cargo run --release --example fuzz -- --target \
                         {name} --seed {seed} --replay {}`",
                        current.load(Ordering::Relaxed),
                        CASE_TIME_LIMIT,
                        current.load(Ordering::Relaxed)
                    );
                    std::process::abort();
                }
            }
        })
    };
    let summary = std::thread::scope(|s| {
        std::thread::Builder::new()
            .name(format!("fuzz-{}", target.name))
            .spawn_scoped(s, || {
                run_cases(
                    target,
                    seed,
                    first,
                    cases,
                    &scratch,
                    findings_dir,
                    &started_ms,
                    &current,
                    clock,
                )
            })
            .expect("fuzz thread")
            .join()
            .expect("fuzz runner")
    });
    done.store(true, Ordering::Relaxed);
    watchdog.join().expect("watchdog");
    let _ = std::fs::remove_dir_all(&scratch);
    summary
}

#[allow(clippy::too_many_arguments)]
fn run_cases(
    target: &Target,
    seed: u64,
    first: u64,
    cases: u64,
    scratch: &Path,
    findings_dir: &Path,
    started_ms: &AtomicU64,
    current: &AtomicU64,
    clock: Instant,
) -> Summary {
    let mut summary = Summary::default();
    let t0 = Instant::now();
    let target_index = targets::NAMES
        .iter()
        .position(|&n| n == target.name)
        .unwrap_or(usize::MAX) as u64;
    for case in first..first + cases {
        let (files, _) = case_files(target, seed, case);
        if target.on_disk {
            write_case(scratch, &files);
        }
        let input: usize = files.iter().map(|(_, b)| b.len()).sum();
        let bound = FIXED_ALLOWANCE_BYTES + target.heap_per_input_byte * input;
        alloc::CURRENT_TARGET.store(target_index, Ordering::Relaxed);
        alloc::CURRENT_SEED.store(seed, Ordering::Relaxed);
        alloc::CURRENT_CASE.store(case, Ordering::Relaxed);
        current.store(case, Ordering::Relaxed);
        started_ms.store(clock.elapsed().as_millis().max(1) as u64, Ordering::Relaxed);
        let start = Instant::now();
        let case_view = Case {
            files: &files,
            dir: scratch,
        };
        let (outcome, peak) =
            alloc::peak_during(|| catch_unwind(AssertUnwindSafe(|| (target.parse)(&case_view))));
        let took = start.elapsed();
        started_ms.store(0, Ordering::Relaxed);
        summary.cases += 1;
        summary.slowest_case = summary.slowest_case.max(took);
        summary.worst_heap_fraction = summary.worst_heap_fraction.max(peak as f64 / bound as f64);
        let mut problems = Vec::new();
        match outcome {
            Ok(Ok(())) => summary.accepted += 1,
            Ok(Err(message)) => {
                summary.refused += 1;
                let named = files.iter().any(|(name, _)| {
                    let file = name.rsplit('/').next().unwrap_or(name);
                    message.contains(file)
                }) || message.contains(&scratch.display().to_string());
                if !named {
                    problems.push(Problem::Unnamed(message));
                }
            }
            Err(payload) => problems.push(Problem::Panic(panic_text(payload))),
        }
        if took > CASE_TIME_LIMIT {
            problems.push(Problem::Slow(took));
        }
        if peak > bound {
            problems.push(Problem::Heap { peak, bound });
        }
        for problem in problems {
            // Save each kind of problem a few times, not a million.
            let same = summary
                .findings
                .iter()
                .filter(|f| std::mem::discriminant(&f.problem) == std::mem::discriminant(&problem))
                .count();
            if same < 20 {
                let saved = save_case(findings_dir, target, seed, case);
                summary.findings.push(Finding {
                    case,
                    problem,
                    saved,
                });
            }
        }
    }
    summary.seconds = t0.elapsed().as_secs_f64();
    summary
}
