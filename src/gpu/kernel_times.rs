//! The device's running per-kernel totals while profiling (filled by gpu::profiler). Below
//! the device so that the device can own them without importing the profiler.
use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Mutex;

/// Device time of one kernel (entry point and grid) summed over its dispatches.
#[derive(Clone, Debug, PartialEq)]
pub struct KernelTime {
    /// `family/entry [x, y, z]`: the same kernel on another grid (another shape) is its own row.
    pub kernel: String,
    pub dispatches: u64,
    pub seconds: f64,
}

/// The device's running totals, and whether dispatches are being timed.
#[derive(Default)]
pub(crate) struct KernelProfile {
    on: AtomicBool,
    totals: Mutex<HashMap<String, (u64, f64)>>,
}

impl KernelProfile {
    pub(crate) fn is_on(&self) -> bool {
        self.on.load(Ordering::Relaxed)
    }

    pub(crate) fn set(&self, on: bool) {
        self.on.store(on, Ordering::Relaxed);
    }

    pub(crate) fn add(&self, kernel: &str, seconds: f64) {
        let mut totals = self.totals.lock().expect("kernel profile lock");
        let entry = totals.entry(kernel.to_string()).or_insert((0, 0.0));
        entry.0 += 1;
        entry.1 += seconds;
    }

    /// The totals so far, most time first; `reset` clears them.
    pub(crate) fn snapshot(&self, reset: bool) -> Vec<KernelTime> {
        let mut totals = self.totals.lock().expect("kernel profile lock");
        let mut rows: Vec<KernelTime> = totals
            .iter()
            .map(|(kernel, &(dispatches, seconds))| KernelTime {
                kernel: kernel.clone(),
                dispatches,
                seconds,
            })
            .collect();
        if reset {
            totals.clear();
        }
        rows.sort_by(|a, b| b.seconds.total_cmp(&a.seconds));
        rows
    }
}
