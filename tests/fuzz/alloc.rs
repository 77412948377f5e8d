//! A counting global allocator: each thread keeps its live heap bytes and their peak, so a
//! case's peak is measured on the thread that runs it while other tests run beside it. An
//! allocation that would take a case past [`HARD_CAP_BYTES`] stops the process with the case's
//! identity first (returning null would abort without saying which input did it).
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicU64, Ordering};

/// No case may hold more than this at once: far past every per-case bound (which is checked
/// after the case), low enough that the machine survives to report it.
pub const HARD_CAP_BYTES: isize = 2 << 30;

thread_local! {
    // `const` and without Drop: no lazy initialisation, so the allocator may touch them.
    static LIVE: Cell<isize> = const { Cell::new(0) };
    static PEAK: Cell<isize> = const { Cell::new(0) };
    /// Live bytes when the case started; `isize::MIN` while no case runs.
    static BASE: Cell<isize> = const { Cell::new(isize::MIN) };
}

/// The case being measured (for the message before an abort): target index and case number.
pub static CURRENT_TARGET: AtomicU64 = AtomicU64::new(0);
pub static CURRENT_CASE: AtomicU64 = AtomicU64::new(0);
pub static CURRENT_SEED: AtomicU64 = AtomicU64::new(0);

pub struct CountingAlloc;

fn note(delta: isize) {
    let _ = LIVE.try_with(|live| {
        let now = live.get() + delta;
        live.set(now);
        let _ = PEAK.try_with(|p| {
            if now > p.get() {
                p.set(now);
            }
        });
        let base = BASE.try_with(|b| b.get()).unwrap_or(isize::MIN);
        if delta > 0 && base != isize::MIN && now - base > HARD_CAP_BYTES {
            over_cap(delta as usize);
        }
    });
}

/// Writes "fuzz: allocation of N bytes by seed S case C of target T" to stderr without
/// allocating, then aborts.
fn over_cap(bytes: usize) -> ! {
    let mut buf = [0u8; 256];
    let mut n = 0;
    let mut put = |s: &[u8]| {
        for &b in s {
            if n < buf.len() {
                buf[n] = b;
                n += 1;
            }
        }
    };
    let num = |mut v: u64, out: &mut [u8; 20]| -> usize {
        let mut i = out.len();
        loop {
            i -= 1;
            out[i] = b'0' + (v % 10) as u8;
            v /= 10;
            if v == 0 {
                return i;
            }
        }
    };
    let mut d = [0u8; 20];
    put(b"\nfuzz: one case asked for more than 2 GiB (last allocation ");
    let i = num(bytes as u64, &mut d);
    put(&d[i..]);
    put(b" bytes): target index ");
    let i = num(CURRENT_TARGET.load(Ordering::Relaxed), &mut d);
    put(&d[i..]);
    put(b", seed ");
    let i = num(CURRENT_SEED.load(Ordering::Relaxed), &mut d);
    put(&d[i..]);
    put(b", case ");
    let i = num(CURRENT_CASE.load(Ordering::Relaxed), &mut d);
    put(&d[i..]);
    put(b"; write it out with `--replay CASE`\n");
    // SAFETY: writing a stack buffer to fd 2.
    unsafe {
        libc::write(2, buf.as_ptr().cast(), n);
    }
    std::process::abort()
}

// SAFETY: every call forwards to the system allocator; the bookkeeping never allocates.
unsafe impl GlobalAlloc for CountingAlloc {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        note(layout.size() as isize);
        System.alloc(layout)
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        note(layout.size() as isize);
        System.alloc_zeroed(layout)
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        note(-(layout.size() as isize));
        System.dealloc(ptr, layout)
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        note(new_size as isize - layout.size() as isize);
        System.realloc(ptr, layout, new_size)
    }
}

/// Measures the peak heap bytes `f` holds above what the thread held when it started.
pub fn peak_during<R>(f: impl FnOnce() -> R) -> (R, usize) {
    let base = LIVE.with(|l| l.get());
    PEAK.with(|p| p.set(base));
    BASE.with(|b| b.set(base));
    // Reset on unwind too: the runner catches panics around this call.
    struct Disarm;
    impl Drop for Disarm {
        fn drop(&mut self) {
            BASE.with(|b| b.set(isize::MIN));
        }
    }
    let guard = Disarm;
    let out = f();
    drop(guard);
    let peak = PEAK.with(|p| p.get()) - base;
    (out, peak.max(0) as usize)
}
