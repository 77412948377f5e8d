//! Device time per kernel, from timestamp queries around every dispatch: which kernels a
//! model step spends its time in, measured where they run (inside the step, with the caches
//! and textures the step really uses), not in a microbenchmark.
//!
//! Off by default. While on (`Gpu::set_profiling`, or `NAVAGENT_PROFILE=1` when the device
//! opens), each dispatch runs in a compute pass of its own between two timestamp writes, and
//! each submission waits for its timings, so a profiled step is slower than a plain one; the
//! per-kernel split is what it is for. Needs the adapter's TIMESTAMP_QUERY feature; without it
//! `set_profiling` refuses with an error that says so. lavapipe compiles a pipeline's machine
//! code at its first dispatch, inside that dispatch's time: reset the totals after a warm-up
//! (`kernel_times(true)`), as the llm bench does.
use super::device::{read_buffer_words, Gpu};
use super::error::GpuResult;
use super::kernel_times::KernelTime;

/// A query set holds at most this many timestamps (wgpu's QUERY_SET_MAX_QUERIES).
const QUERIES_PER_SET: u32 = wgpu::QUERY_SET_MAX_QUERIES;

/// The timestamps of one recorder's dispatches: two per dispatch, in query sets of
/// QUERIES_PER_SET.
pub(crate) struct DispatchTimer {
    sets: Vec<wgpu::QuerySet>,
    kernels: Vec<String>,
}

impl DispatchTimer {
    pub(crate) fn new() -> Self {
        Self {
            sets: Vec::new(),
            kernels: Vec::new(),
        }
    }

    /// The timestamp writes for the pass of the next dispatch, `kernel`.
    pub(crate) fn next_pass(
        &mut self,
        gpu: &Gpu,
        kernel: String,
    ) -> wgpu::ComputePassTimestampWrites<'_> {
        let index = 2 * self.kernels.len() as u32;
        let (set, at) = (index / QUERIES_PER_SET, index % QUERIES_PER_SET);
        if set as usize == self.sets.len() {
            self.sets
                .push(gpu.device.create_query_set(&wgpu::QuerySetDescriptor {
                    label: Some("dispatch timestamps"),
                    ty: wgpu::QueryType::Timestamp,
                    count: QUERIES_PER_SET,
                }));
        }
        self.kernels.push(kernel);
        wgpu::ComputePassTimestampWrites {
            query_set: &self.sets[set as usize],
            beginning_of_pass_write_index: Some(at),
            end_of_pass_write_index: Some(at + 1),
        }
    }

    /// Record the resolution of every timestamp into a buffer (before the encoder finishes).
    pub(crate) fn resolve(
        &self,
        gpu: &Gpu,
        encoder: &mut wgpu::CommandEncoder,
    ) -> Option<wgpu::Buffer> {
        if self.kernels.is_empty() {
            return None;
        }
        let total = 2 * self.kernels.len() as u64;
        gpu.pool.note_buffer_created(total * 8);
        let buffer = gpu.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("dispatch timestamps"),
            size: total * 8,
            usage: wgpu::BufferUsages::QUERY_RESOLVE | wgpu::BufferUsages::COPY_SRC,
            mapped_at_creation: false,
        });
        for (i, set) in self.sets.iter().enumerate() {
            let first = i as u64 * QUERIES_PER_SET as u64;
            let count = (total - first).min(QUERIES_PER_SET as u64) as u32;
            encoder.resolve_query_set(set, 0..count, &buffer, first * 8);
        }
        Some(buffer)
    }

    /// After the submission: read the timestamps and add each dispatch to the device totals.
    pub(crate) fn collect(self, gpu: &Gpu, resolved: &wgpu::Buffer) -> GpuResult<()> {
        let words = read_buffer_words(gpu, resolved, "dispatch timestamps")?;
        let period_ns = gpu.queue.get_timestamp_period() as f64;
        let tick = |q: usize| words[2 * q] as u64 | (words[2 * q + 1] as u64) << 32;
        for (i, kernel) in self.kernels.iter().enumerate() {
            let (begin, end) = (tick(2 * i), tick(2 * i + 1));
            gpu.kernel_profile
                .add(kernel, end.saturating_sub(begin) as f64 * period_ns * 1e-9);
        }
        Ok(())
    }
}

impl Gpu {
    /// Device time per kernel since the last reset, most time first; `reset` starts afresh.
    pub fn kernel_times(&self, reset: bool) -> Vec<KernelTime> {
        self.kernel_profile.snapshot(reset)
    }
}

/// The kernel times as a table: one line per kernel, with its share of the total.
pub fn format_kernel_times(rows: &[KernelTime]) -> String {
    let total: f64 = rows.iter().map(|r| r.seconds).sum();
    let mut out = format!(
        "{:>10} {:>7} {:>10} {:>6}  kernel\n",
        "total ms", "calls", "µs/call", "share"
    );
    for r in rows {
        out += &format!(
            "{:>10.3} {:>7} {:>10.1} {:>5.1}%  {}\n",
            r.seconds * 1e3,
            r.dispatches,
            r.seconds * 1e6 / r.dispatches.max(1) as f64,
            100.0 * r.seconds / total.max(1e-12),
            r.kernel
        );
    }
    out += &format!(
        "{:>10.3} {:>7}  all kernels\n",
        total * 1e3,
        rows.iter().map(|r| r.dispatches).sum::<u64>()
    );
    out
}
