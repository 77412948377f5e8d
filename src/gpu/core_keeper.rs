//! Keeps the cores of a CPU adapter awake while it has work in flight.
//!
//! lavapipe runs each dispatch on a pool of worker threads that sleep between dispatches.
//! In a virtual machine an idle vCPU halts, and waking it again for the next dispatch takes
//! longer than many of our dispatches run: on the 2-vCPU development VM one worker often did
//! a whole dispatch alone before the other woke (a 1x576x3072 GEMV took 0.5-0.75 ms instead
//! of 0.27-0.3, and the CPUs were idle half the time). llama.cpp avoids the same cost by
//! spin-waiting in its own thread pool between ops.
//!
//! While work is in flight (a submit, a wait, and a short linger after either), one thread
//! per core spins at the lowest scheduling class (`SCHED_IDLE` on Linux): it only ever runs
//! on a core nothing else wants, and any woken worker preempts it at once, but the core never
//! halts. The spinners also yield every few spins: a worker woken onto a core that a spinner
//! holds otherwise waits for the reschedule interrupt, which a busy vCPU takes tens of
//! microseconds to receive (`perf sched latency` over a loop of GEMVs: lavapipe's threads
//! waited 59 µs on average per wake-up with a pure spin and 38 µs yielding every 16 spins, and
//! their share of the two cores rose from 68 to 88 %); a decode step wakes them ~360 times. Off for GPUs; off where the process has a CPU quota (a cgroup `cpu.max`), where
//! spinning would spend the quota; `DeviceConfig::keep_cores_awake` (`NAVAGENT_KEEP_CORES_AWAKE=0`/`1`, `--keep-cores-awake`) turns it off or on.
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{Condvar, Mutex, OnceLock};
use std::time::{Duration, Instant};

/// How long the cores stay awake after the last submit or wait: longer than the host-side
/// recording between two decode steps (2-4 ms), so the cores do not halt in that gap.
const LINGER: Duration = Duration::from_millis(20);
/// Pause instructions between two `sched_yield` calls of a spinning thread: 16 gave decode
/// 1.2x the tokens/s of a pure spin on the development VM (two alternating rounds), 256 1.1x.
const SPINS_BETWEEN_YIELDS: usize = 16;
/// Name prefix of the spinning threads (benchmarks leave them out of CPU-time figures).
pub const THREAD_PREFIX: &str = "core-keeper";

/// Whether keeping a CPU adapter's cores awake is wanted unless the device's configuration
/// says otherwise (`DeviceConfig::keep_cores_awake`).
pub fn wanted_by_default() -> bool {
    cfg!(target_os = "linux") && !has_cpu_quota()
}

/// A cgroup v2 CPU quota ("200000 100000"), as opposed to "max": spinning would count against it.
fn has_cpu_quota() -> bool {
    std::fs::read_to_string("/sys/fs/cgroup/cpu.max")
        .map(|s| !s.trim_start().starts_with("max"))
        .unwrap_or(false)
}

/// The process-wide keeper (one set of threads however many devices are open).
pub fn global() -> &'static CoreKeeper {
    static KEEPER: OnceLock<CoreKeeper> = OnceLock::new();
    KEEPER.get_or_init(CoreKeeper::new)
}

pub struct CoreKeeper {
    epoch: Instant,
    /// Waits in progress: the cores stay awake throughout.
    holds: AtomicUsize,
    /// Nanoseconds after `epoch` until which the cores stay awake.
    awake_until: AtomicU64,
    started: OnceLock<()>,
    lock: Mutex<()>,
    wake: Condvar,
}

/// Keeps the cores awake until dropped (and [`LINGER`] after).
pub struct Hold(&'static CoreKeeper);

impl Drop for Hold {
    fn drop(&mut self) {
        self.0.linger();
        self.0.holds.fetch_sub(1, Ordering::SeqCst);
    }
}

impl CoreKeeper {
    fn new() -> Self {
        Self {
            epoch: Instant::now(),
            holds: AtomicUsize::new(0),
            awake_until: AtomicU64::new(0),
            started: OnceLock::new(),
            lock: Mutex::new(()),
            wake: Condvar::new(),
        }
    }

    fn now_ns(&self) -> u64 {
        self.epoch.elapsed().as_nanos() as u64
    }

    fn awake(&self) -> bool {
        self.holds.load(Ordering::SeqCst) > 0
            || self.now_ns() < self.awake_until.load(Ordering::SeqCst)
    }

    /// Work was just submitted: stay awake for a while.
    pub fn linger(&'static self) {
        self.start_threads();
        let until = self.now_ns() + LINGER.as_nanos() as u64;
        self.awake_until.fetch_max(until, Ordering::SeqCst);
        self.notify();
    }

    /// Stay awake until the returned guard drops (around a blocking wait on the device).
    pub fn hold(&'static self) -> Hold {
        self.start_threads();
        self.holds.fetch_add(1, Ordering::SeqCst);
        self.notify();
        Hold(self)
    }

    fn notify(&self) {
        let _guard = self.lock.lock().unwrap_or_else(|e| e.into_inner());
        self.wake.notify_all();
    }

    fn start_threads(&'static self) {
        self.started.get_or_init(|| {
            let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
            for i in 0..cores {
                let spawned = std::thread::Builder::new()
                    .name(format!("{THREAD_PREFIX}-{i}"))
                    .spawn(move || self.spin_forever());
                if spawned.is_err() {
                    break;
                }
            }
        });
    }

    fn spin_forever(&self) {
        if !lowest_priority() {
            return;
        }
        loop {
            while self.awake() {
                for _ in 0..SPINS_BETWEEN_YIELDS {
                    std::hint::spin_loop();
                }
                // SAFETY: sched_yield takes no arguments and cannot fail on Linux.
                unsafe { libc::sched_yield() };
            }
            let mut guard = self.lock.lock().unwrap_or_else(|e| e.into_inner());
            while !self.awake() {
                guard = self
                    .wake
                    .wait_timeout(guard, Duration::from_secs(1))
                    .unwrap_or_else(|e| e.into_inner())
                    .0;
            }
        }
    }
}

/// Move the calling thread to `SCHED_IDLE`; false (the thread should not spin) if that fails.
#[cfg(target_os = "linux")]
fn lowest_priority() -> bool {
    let param = libc::sched_param { sched_priority: 0 };
    // SAFETY: pid 0 is the calling thread; `param` is a valid sched_param.
    unsafe { libc::sched_setscheduler(0, libc::SCHED_IDLE, &param) == 0 }
}

#[cfg(not(target_os = "linux"))]
fn lowest_priority() -> bool {
    false
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn awake_while_held_and_for_the_linger_after() {
        let k: &'static CoreKeeper = Box::leak(Box::new(CoreKeeper::new()));
        assert!(!k.awake());
        {
            let _h = k.hold();
            std::thread::sleep(LINGER + Duration::from_millis(5));
            assert!(k.awake(), "a hold outlasts the linger");
        }
        let dropped = Instant::now();
        let awake = k.awake();
        // Only checkable if this thread was not descheduled for the whole linger.
        if dropped.elapsed() < LINGER {
            assert!(awake, "the linger starts when the hold drops");
        }
        std::thread::sleep(LINGER + Duration::from_millis(5));
        assert!(!k.awake());
    }

    #[cfg(target_os = "linux")]
    #[test]
    fn spinning_threads_run_at_idle_priority() {
        let policies = || {
            let mut policies = Vec::new();
            for task in std::fs::read_dir("/proc/self/task").unwrap().flatten() {
                let comm = std::fs::read_to_string(task.path().join("comm")).unwrap_or_default();
                if comm.starts_with(THREAD_PREFIX) {
                    let stat = std::fs::read_to_string(task.path().join("stat")).unwrap();
                    // Field 41 (policy), counted after the parenthesised command name.
                    let after = stat.rsplit(')').next().unwrap();
                    policies.push(after.split_whitespace().nth(38).unwrap().parse().unwrap());
                }
            }
            policies
        };
        global().linger();
        // The global keeper's threads, and those of any other test's keeper; a thread sets its
        // policy when it starts, so give a loaded machine time.
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        let started = Instant::now();
        let mut seen: Vec<i32> = policies();
        while (seen.len() < cores || seen.iter().any(|&p| p != libc::SCHED_IDLE))
            && started.elapsed() < Duration::from_secs(5)
        {
            std::thread::sleep(Duration::from_millis(20));
            seen = policies();
        }
        assert!(
            seen.len() >= cores,
            "{} spinning threads for {cores} cores",
            seen.len()
        );
        assert!(
            seen.iter().all(|&p| p == libc::SCHED_IDLE),
            "policies {seen:?}"
        );
    }
}
