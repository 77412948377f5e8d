//! Kernel microbenchmarks: each case times a launcher after warm-up (median of repeats,
//! pipelines already built) and a CPU baseline of the same work, which runs in its own
//! process so the two never compete for the cores. Used by `navagent-gpu bench` and
//! `cargo bench --bench kernels`.
mod cases;
pub mod train;
pub mod train_pairs;

use std::process::Command;
use std::time::Instant;

use crate::gpu::{Gpu, GpuResult, Recorder};

pub use cases::all_cases;

/// Work recorded on the device once per timed iteration.
pub type DeviceWork = Box<dyn FnMut(&mut Recorder) -> GpuResult<()>>;
/// The same work on the host.
pub type HostWork = Box<dyn FnMut()>;

pub struct BenchCase {
    pub kernel: &'static str,
    pub shape: String,
    /// Floating-point operations of one iteration (0 when memory-bound).
    pub flops: f64,
    /// Bytes one iteration must move at least.
    pub bytes: f64,
    pub device: fn(&Gpu) -> GpuResult<DeviceWork>,
    pub baseline_name: &'static str,
    pub baseline: fn() -> HostWork,
}

impl BenchCase {
    pub fn id(&self) -> String {
        format!("{} {}", self.kernel, self.shape)
    }
}

#[derive(Clone, Debug)]
pub struct BenchResult {
    pub kernel: &'static str,
    pub shape: String,
    pub adapter: String,
    pub seconds: f64,
    pub gflops: f64,
    pub gbps: f64,
    pub baseline: &'static str,
    pub baseline_seconds: f64,
    pub baseline_gflops: f64,
    pub ratio: f64,
}

impl BenchResult {
    pub fn json(&self) -> String {
        serde_json::json!({
            "kernel": self.kernel,
            "shape": self.shape,
            "adapter": self.adapter,
            "seconds": self.seconds,
            "gflops": self.gflops,
            "gbps": self.gbps,
            "baseline": self.baseline,
            "baseline_seconds": self.baseline_seconds,
            "baseline_gflops": self.baseline_gflops,
            "ratio": self.ratio,
        })
        .to_string()
    }

    pub fn line(&self) -> String {
        format!(
            "{:<10} {:<26} {:>9.3} ms {:>8.2} GFLOP/s {:>7.2} GB/s | {} {:>9.3} ms {:>8.2} GFLOP/s | ratio {:.3}",
            self.kernel,
            self.shape,
            self.seconds * 1e3,
            self.gflops,
            self.gbps,
            self.baseline,
            self.baseline_seconds * 1e3,
            self.baseline_gflops,
            self.ratio
        )
    }
}

#[derive(Clone, Debug)]
pub struct BenchOptions {
    pub warmup: usize,
    pub repeats: usize,
}

impl Default for BenchOptions {
    fn default() -> Self {
        Self {
            warmup: 2,
            repeats: 7,
        }
    }
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[v.len() / 2]
}

/// Iterations per timed sample, so a sample lasts about 50 ms or more.
fn calibrate(mut once: impl FnMut() -> GpuResult<f64>) -> GpuResult<usize> {
    let t = once()?;
    Ok(((0.05 / t.max(1e-6)).ceil() as usize).clamp(1, 1000))
}

/// Median seconds of one iteration of `work` on the device.
pub fn time_device(gpu: &Gpu, work: &mut DeviceWork, opts: &BenchOptions) -> GpuResult<f64> {
    let mut sample = |iters: usize| -> GpuResult<f64> {
        let start = Instant::now();
        let mut rec = Recorder::new(gpu);
        for _ in 0..iters {
            work(&mut rec)?;
        }
        rec.submit();
        gpu.wait_idle()?;
        Ok(start.elapsed().as_secs_f64() / iters as f64)
    };
    for _ in 0..opts.warmup {
        sample(1)?;
    }
    let iters = calibrate(|| sample(1))?;
    let times = (0..opts.repeats)
        .map(|_| sample(iters))
        .collect::<GpuResult<Vec<_>>>()?;
    Ok(median(times))
}

/// Median seconds of one iteration of the host baseline.
pub fn time_host(work: &mut HostWork, opts: &BenchOptions) -> f64 {
    let mut sample = |iters: usize| {
        let start = Instant::now();
        for _ in 0..iters {
            work();
        }
        start.elapsed().as_secs_f64() / iters as f64
    };
    for _ in 0..opts.warmup {
        sample(1);
    }
    let iters = calibrate(|| Ok(sample(1))).unwrap_or(1);
    median((0..opts.repeats).map(|_| sample(iters)).collect())
}

/// Environment variable that turns a re-invoked benchmark process into a baseline runner.
pub const BASELINE_ENV: &str = "NAVAGENT_BENCH_BASELINE";

/// When this process was started to time one baseline, do that, print seconds, and exit.
/// Call first thing in any binary that runs benchmarks.
pub fn serve_baseline_request() {
    let Ok(id) = std::env::var(BASELINE_ENV) else {
        return;
    };
    let opts = BenchOptions::default();
    let case = all_cases().into_iter().find(|c| c.id() == id);
    match case {
        Some(case) => {
            let mut work = (case.baseline)();
            println!("{}", time_host(&mut work, &opts));
            std::process::exit(0);
        }
        None => {
            eprintln!("unknown benchmark case {id:?}");
            std::process::exit(2);
        }
    }
}

/// Time the baseline of `case` in a child process (the same executable).
fn baseline_in_child(case: &BenchCase) -> anyhow::Result<f64> {
    let exe = std::env::current_exe()?;
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    let out = Command::new(exe)
        .env(BASELINE_ENV, case.id())
        .env("MATMUL_NUM_THREADS", threads.to_string())
        .output()?;
    let text = String::from_utf8_lossy(&out.stdout);
    text.trim()
        .lines()
        .last()
        .and_then(|l| l.trim().parse::<f64>().ok())
        .ok_or_else(|| {
            anyhow::anyhow!(
                "baseline process for {:?} printed {text:?}: {}",
                case.id(),
                String::from_utf8_lossy(&out.stderr)
            )
        })
}

/// Run the cases whose kernel name is in `filter` (all when empty).
pub fn run(
    gpu: &Gpu,
    filter: &[String],
    opts: &BenchOptions,
    mut report: impl FnMut(&BenchResult),
) -> anyhow::Result<Vec<BenchResult>> {
    let cases: Vec<BenchCase> = all_cases()
        .into_iter()
        .filter(|c| filter.is_empty() || filter.iter().any(|f| f == c.kernel))
        .collect();
    if cases.is_empty() {
        let names: Vec<_> = all_cases().iter().map(|c| c.kernel).collect();
        anyhow::bail!(
            "no benchmark named {filter:?}; known kernels: {}",
            names.join(", ")
        );
    }
    let mut results = Vec::new();
    for case in cases {
        let mut work = (case.device)(gpu)?;
        let seconds = time_device(gpu, &mut work, opts)?;
        drop(work);
        let baseline_seconds = baseline_in_child(&case)?;
        let r = BenchResult {
            kernel: case.kernel,
            shape: case.shape.clone(),
            adapter: gpu.info.name.clone(),
            seconds,
            gflops: case.flops / seconds / 1e9,
            gbps: case.bytes / seconds / 1e9,
            baseline: case.baseline_name,
            baseline_seconds,
            baseline_gflops: case.flops / baseline_seconds / 1e9,
            ratio: baseline_seconds / seconds,
        };
        report(&r);
        results.push(r);
    }
    Ok(results)
}

/// CPU seconds of this process's threads so far, leaving out core_keeper's spinning threads
/// (they only use cores the device's workers leave idle): on a shared machine the steadier figure beside wall time.
pub fn process_cpu_secs() -> f64 {
    let Ok(tasks) = std::fs::read_dir("/proc/self/task") else {
        return 0.0;
    };
    let mut ticks = 0.0;
    for task in tasks.flatten() {
        let comm = std::fs::read_to_string(task.path().join("comm")).unwrap_or_default();
        if comm.starts_with(crate::gpu::core_keeper::THREAD_PREFIX) {
            continue;
        }
        let s = std::fs::read_to_string(task.path().join("stat")).unwrap_or_default();
        // utime and stime: fields 14 and 15, counted after the parenthesised command name.
        let after = s.rsplit(')').next().unwrap_or("");
        let f: Vec<&str> = after.split_whitespace().collect();
        let tick = |i: usize| f.get(i).and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0);
        ticks += tick(11) + tick(12);
    }
    ticks / 100.0
}

/// SmolLM2-135M-Instruct Q4_1 from weights/fetch_smollm2.sh on the environment's adapter, for
/// the model benchmarks; panics naming the fetch script when the file is missing.
pub fn load_bench_smollm2() -> (std::sync::Arc<Gpu>, crate::model::llama::Llama) {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("weights/cache/SmolLM2-135M-Instruct-Q4_1.gguf");
    if !path.exists() {
        panic!(
            "{} is missing: run weights/fetch_smollm2.sh first",
            path.display()
        );
    }
    let gpu = Gpu::new(&crate::gpu::DeviceConfig::default()).unwrap_or_else(|e| panic!("{e}"));
    let llm = crate::model::llama::Llama::load(gpu.clone(), &path, &Default::default())
        .unwrap_or_else(|e| panic!("{e}"));
    (gpu, llm)
}
