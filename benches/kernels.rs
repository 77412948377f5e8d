//! `cargo bench --bench kernels [KERNEL...]`: the same case table as `navagent-gpu bench`.
use navagent_gpu::bench::{self, BenchOptions};
use navagent_gpu::gpu::{DeviceConfig, Gpu};

fn main() {
    // First, before any thread: the Vulkan loader reads the variable it sets.
    navagent_gpu::gpu::quiet_headless_vulkan_layers();
    bench::serve_baseline_request();
    // cargo passes `--bench`; everything else names kernels.
    let filter: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| !a.starts_with("--"))
        .collect();
    let gpu = Gpu::new(&DeviceConfig::default()).unwrap_or_else(|e| panic!("{e}"));
    println!("adapter: {} ({:?})", gpu.info.name, gpu.info.backend);
    bench::run(&gpu, &filter, &BenchOptions::default(), |r| {
        println!("{}", r.line())
    })
    .unwrap_or_else(|e| panic!("{e:#}"));
}
