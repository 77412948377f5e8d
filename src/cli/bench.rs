//! `navagent-gpu bench [KERNEL...] [--json]`: kernel throughput against a CPU baseline.
use navagent_gpu::bench::{self, BenchOptions};
use navagent_gpu::gpu::Gpu;

use super::info::AdapterArgs;

#[derive(clap::Args, Debug)]
pub struct BenchArgs {
    /// Kernels to time (all when none): matmul, gemv, ...
    pub kernels: Vec<String>,
    /// One JSON object per line instead of a table.
    #[arg(long)]
    pub json: bool,
    /// Timed samples per case (the median is reported).
    #[arg(long, default_value_t = 7)]
    pub repeats: usize,
    #[command(flatten)]
    pub adapter: AdapterArgs,
}

pub fn bench(args: &BenchArgs) -> anyhow::Result<()> {
    let gpu = Gpu::new(&args.adapter.choice())?;
    if !args.json {
        println!(
            "adapter: {} ({:?}), kernel profile {:?}",
            gpu.info.name,
            gpu.info.backend,
            gpu.profile()
        );
    }
    let opts = BenchOptions {
        repeats: args.repeats.max(1),
        ..Default::default()
    };
    bench::run(&gpu, &args.kernels, &opts, |r| {
        if args.json {
            println!("{}", r.json());
        } else {
            println!("{}", r.line());
        }
    })?;
    Ok(())
}
