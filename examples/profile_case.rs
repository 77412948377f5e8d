//! Run one `navagent-gpu bench` case's device work in a loop, for a profiler:
//! `cargo run --release --example profile_case -- "1x576x3072 Bt q4_1" 1000 6`
//! (case id substring, iterations per submission, submissions). Each submission prints its
//! time per iteration; `perf record -p PID` or `/usr/bin/time` around it shows where the
//! adapter's threads spend it.
use navagent_gpu::bench::all_cases;
use navagent_gpu::gpu::{DeviceConfig, Gpu, Recorder};
use std::time::Instant;

fn arg<T: std::str::FromStr>(i: usize, default: T) -> T {
    std::env::args()
        .nth(i)
        .and_then(|s| s.parse().ok())
        .unwrap_or(default)
}

fn main() {
    // First, before any thread: the Vulkan loader reads the variable it sets.
    navagent_gpu::gpu::quiet_headless_vulkan_layers();
    let Some(want) = std::env::args().nth(1) else {
        eprintln!("usage: profile_case CASE [ITERATIONS] [SUBMISSIONS]; cases:");
        for case in all_cases() {
            eprintln!("  {}", case.id());
        }
        std::process::exit(2);
    };
    let (iters, rounds): (usize, usize) = (arg(2, 200), arg(3, 6));
    let Some(case) = all_cases().into_iter().find(|c| c.id().contains(&want)) else {
        eprintln!("no bench case matches {want:?} (run without arguments for the list)");
        std::process::exit(2);
    };
    let gpu = Gpu::new(&DeviceConfig::default()).unwrap_or_else(|e| panic!("{e}"));
    let mut work = (case.device)(&gpu).unwrap_or_else(|e| panic!("{e}"));
    for round in 0..rounds {
        let t = Instant::now();
        let mut rec = Recorder::new(&gpu);
        for _ in 0..iters {
            work(&mut rec).unwrap_or_else(|e| panic!("{e}"));
        }
        rec.submit();
        gpu.wait_idle().unwrap_or_else(|e| panic!("{e}"));
        let ms = t.elapsed().as_secs_f64() * 1e3 / iters as f64;
        println!("{} submission {round}: {ms:.3} ms per iteration", case.id());
    }
}
