//! The device's allocation counts, and the pool that dropped tensors' buffers go back to so
//! the next tensor of the same size takes one instead of a fresh allocation (a decode step,
//! an agent decision and a training step allocate and free the same activations every time).
//!
//! Reuse is safe because of two rules:
//! - A buffer released while a [`Recorder`](super::Recorder) is open (recorded, not yet
//!   submitted: its dispatches may still read the buffer) is handed out again only once every
//!   recorder open at the release has submitted or been dropped. `queue.write_buffer` runs at
//!   the next submission *before* its command buffers, so an earlier hand-out would let the
//!   new owner's upload overwrite what the recorded dispatch reads. No other encoder outlives
//!   the call that made it (they are submitted at once), so these are the only readers.
//! - wgpu zeroes a new buffer and [`Tensor::empty`](super::Tensor::empty) promises zeros, so a
//!   reused output buffer is cleared by a `clear_buffer` at the head of the next submission
//!   (before any recorded use of it); a host write of such a buffer first submits the clear.
//!
//! Sizes are exact, never rounded to a class: a binding covers the whole buffer, so a larger
//! buffer would change `arrayLength` in a kernel and `buffer.size()` where it is read.
use std::collections::{BTreeSet, HashMap};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};

/// Device memory the pool keeps in free buffers unless `NAVAGENT_POOL_BYTES` says otherwise
/// (0 turns pooling off). Activations of a SmolLM2 step are a few MiB; a training step's
/// logits a few tens.
pub const DEFAULT_POOL_BYTES: u64 = 512 << 20;
pub const POOL_BYTES_ENV: &str = "NAVAGENT_POOL_BYTES";

/// Counts since the device was opened (see [`Gpu::allocation_stats`](super::Gpu)).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct AllocationStats {
    /// Buffers created on the device (tensors, uploads, readback staging, dispatch parameters).
    pub buffers_created: u64,
    pub buffer_bytes_created: u64,
    /// Textures created (weight and activation texture copies, texel tensors).
    pub textures_created: u64,
    pub texture_bytes_created: u64,
    /// Buffers handed out from the pool instead of created.
    pub buffers_reused: u64,
    /// Free buffers the pool holds now, and their bytes.
    pub pooled_buffers: u64,
    pub pooled_bytes: u64,
}

impl AllocationStats {
    /// The counts from `earlier` to `self` (the pool's current holdings are `self`'s).
    pub fn since(&self, earlier: &AllocationStats) -> AllocationStats {
        AllocationStats {
            buffers_created: self.buffers_created - earlier.buffers_created,
            buffer_bytes_created: self.buffer_bytes_created - earlier.buffer_bytes_created,
            textures_created: self.textures_created - earlier.textures_created,
            texture_bytes_created: self.texture_bytes_created - earlier.texture_bytes_created,
            buffers_reused: self.buffers_reused - earlier.buffers_reused,
            ..*self
        }
    }
}

type PoolKey = (u64, u32);

fn key(size: u64, usage: wgpu::BufferUsages) -> PoolKey {
    (size, usage.bits())
}

/// A free buffer and the newest recorder that was open when it was released (0: none).
struct FreeBuffer {
    buffer: wgpu::Buffer,
    fence: u64,
}

/// A reused output buffer waiting for its clear, shared with the tensor that owns it.
struct PendingClear {
    buffer: wgpu::Buffer,
    pending: Arc<AtomicBool>,
}

#[derive(Default)]
struct PoolState {
    free: HashMap<PoolKey, Vec<FreeBuffer>>,
    held_bytes: u64,
    held_buffers: u64,
    open_recorders: BTreeSet<u64>,
    last_recorder: u64,
    clears: Vec<PendingClear>,
}

impl PoolState {
    /// Drop free buffers (largest holdings first) until `bytes` more fit under `cap`.
    fn trim_to_fit(&mut self, bytes: u64, cap: u64) {
        while self.held_bytes + bytes > cap && self.held_buffers > 0 {
            let Some((&k, _)) = self.free.iter().max_by_key(|(k, v)| k.0 * v.len() as u64) else {
                break;
            };
            let list = self.free.get_mut(&k).expect("key just found");
            list.remove(0);
            self.held_bytes -= k.0;
            self.held_buffers -= 1;
            if list.is_empty() {
                self.free.remove(&k);
            }
        }
    }
}

pub(crate) struct BufferPool {
    state: Mutex<PoolState>,
    /// Held from taking the pending clears to submitting them, so no other thread's
    /// submission that uses a cleared buffer can land between the two.
    submit_turn: Mutex<()>,
    cap_bytes: AtomicU64,
    buffers_created: AtomicU64,
    buffer_bytes_created: AtomicU64,
    textures_created: AtomicU64,
    texture_bytes_created: AtomicU64,
    buffers_reused: AtomicU64,
}

impl BufferPool {
    pub(crate) fn new(cap_bytes: u64) -> Arc<Self> {
        Arc::new(Self {
            state: Mutex::default(),
            submit_turn: Mutex::new(()),
            cap_bytes: AtomicU64::new(cap_bytes),
            buffers_created: AtomicU64::new(0),
            buffer_bytes_created: AtomicU64::new(0),
            textures_created: AtomicU64::new(0),
            texture_bytes_created: AtomicU64::new(0),
            buffers_reused: AtomicU64::new(0),
        })
    }

    /// The cap `NAVAGENT_POOL_BYTES` asks for (bytes), else the default.
    pub(crate) fn cap_from_env() -> Result<u64, String> {
        match std::env::var(POOL_BYTES_ENV) {
            Err(_) => Ok(DEFAULT_POOL_BYTES),
            Ok(v) => v.trim().parse().map_err(|_| {
                format!("{POOL_BYTES_ENV}={v:?} is not a byte count (0 turns the buffer pool off)")
            }),
        }
    }

    fn lock(&self) -> MutexGuard<'_, PoolState> {
        // A panic elsewhere while holding the lock leaves consistent state (no partial edits).
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }

    pub(crate) fn note_buffer_created(&self, bytes: u64) {
        self.buffers_created.fetch_add(1, Ordering::Relaxed);
        self.buffer_bytes_created
            .fetch_add(bytes, Ordering::Relaxed);
    }

    pub(crate) fn note_texture_created(&self, bytes: u64) {
        self.textures_created.fetch_add(1, Ordering::Relaxed);
        self.texture_bytes_created
            .fetch_add(bytes, Ordering::Relaxed);
    }

    pub(crate) fn stats(&self) -> AllocationStats {
        let state = self.lock();
        AllocationStats {
            buffers_created: self.buffers_created.load(Ordering::Relaxed),
            buffer_bytes_created: self.buffer_bytes_created.load(Ordering::Relaxed),
            textures_created: self.textures_created.load(Ordering::Relaxed),
            texture_bytes_created: self.texture_bytes_created.load(Ordering::Relaxed),
            buffers_reused: self.buffers_reused.load(Ordering::Relaxed),
            pooled_buffers: state.held_buffers,
            pooled_bytes: state.held_bytes,
        }
    }

    pub(crate) fn cap_bytes(&self) -> u64 {
        self.cap_bytes.load(Ordering::Relaxed)
    }

    /// A new cap; free buffers past it are dropped now.
    pub(crate) fn set_cap_bytes(&self, cap: u64) {
        self.cap_bytes.store(cap, Ordering::Relaxed);
        self.lock().trim_to_fit(0, cap);
    }

    /// Drop every free buffer (an allocation failed for lack of memory).
    pub(crate) fn release_all(&self) -> u64 {
        let mut state = self.lock();
        let freed = state.held_bytes;
        state.free.clear();
        state.held_bytes = 0;
        state.held_buffers = 0;
        freed
    }

    /// A free buffer of exactly `size` bytes and `usage` that no open recorder can still read.
    pub(crate) fn take(&self, size: u64, usage: wgpu::BufferUsages) -> Option<wgpu::Buffer> {
        let mut state = self.lock();
        let oldest_open = state.open_recorders.first().copied().unwrap_or(u64::MAX);
        let k = key(size, usage);
        let list = state.free.get_mut(&k)?;
        // Newest first: its memory is likelier to be in cache.
        let at = list.iter().rposition(|f| f.fence < oldest_open)?;
        let free = list.remove(at);
        if list.is_empty() {
            state.free.remove(&k);
        }
        state.held_bytes -= size;
        state.held_buffers -= 1;
        self.buffers_reused.fetch_add(1, Ordering::Relaxed);
        Some(free.buffer)
    }

    /// Take back a buffer its last owner dropped (or drop it when it does not fit the cap).
    /// A clear still pending for it is cancelled: the next owner clears or overwrites it, and
    /// a late clear would wipe an upload made meanwhile.
    pub(crate) fn give_back(
        &self,
        buffer: wgpu::Buffer,
        usage: wgpu::BufferUsages,
        clear: Option<&Arc<AtomicBool>>,
    ) {
        let mut state = self.lock();
        if let Some(clear) = clear.filter(|c| c.load(Ordering::Relaxed)) {
            state.clears.retain(|c| !Arc::ptr_eq(&c.pending, clear));
            clear.store(false, Ordering::Relaxed);
        }
        let cap = self.cap_bytes();
        let size = buffer.size();
        if size > cap {
            return;
        }
        state.trim_to_fit(size, cap);
        let fence = state.open_recorders.last().copied().unwrap_or(0);
        state.held_bytes += size;
        state.held_buffers += 1;
        state
            .free
            .entry(key(size, usage))
            .or_default()
            .push(FreeBuffer { buffer, fence });
    }

    /// A recorder opens; the id to close it with.
    pub(crate) fn open_recorder(&self) -> u64 {
        let mut state = self.lock();
        state.last_recorder += 1;
        let id = state.last_recorder;
        state.open_recorders.insert(id);
        id
    }

    /// The recorder `id` submitted (or was dropped): its buffers' fences may pass.
    pub(crate) fn close_recorder(&self, id: u64) {
        self.lock().open_recorders.remove(&id);
    }

    /// `buffer` must read as zeros from the next submission on.
    pub(crate) fn clear_before_next_submit(&self, buffer: &wgpu::Buffer) -> Arc<AtomicBool> {
        let pending = Arc::new(AtomicBool::new(true));
        self.lock().clears.push(PendingClear {
            buffer: buffer.clone(),
            pending: pending.clone(),
        });
        pending
    }

    /// Hold while taking the pending clears and submitting them.
    pub(crate) fn submit_turn(&self) -> MutexGuard<'_, ()> {
        self.submit_turn.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Record the pending clears into `encoder`; false when there were none.
    pub(crate) fn record_clears(&self, encoder: &mut wgpu::CommandEncoder) -> bool {
        let clears = std::mem::take(&mut self.lock().clears);
        for c in &clears {
            encoder.clear_buffer(&c.buffer, 0, None);
            c.pending.store(false, Ordering::Relaxed);
        }
        !clears.is_empty()
    }

    pub(crate) fn has_clears(&self) -> bool {
        !self.lock().clears.is_empty()
    }
}

/// A device buffer that goes back to its device's pool when the last tensor holding it drops.
pub struct PooledBuffer {
    buffer: Option<wgpu::Buffer>,
    usage: wgpu::BufferUsages,
    pool: Option<Arc<BufferPool>>,
    /// Set while a clear of this reused buffer waits for the next submission.
    clear_pending: Option<Arc<AtomicBool>>,
}

impl PooledBuffer {
    /// `buffer` returns to `pool` on drop; `None` frees it as before.
    pub(crate) fn new(
        buffer: wgpu::Buffer,
        usage: wgpu::BufferUsages,
        pool: Option<&Arc<BufferPool>>,
    ) -> Self {
        Self {
            buffer: Some(buffer),
            usage,
            pool: pool.cloned(),
            clear_pending: None,
        }
    }

    pub(crate) fn with_clear_pending(mut self, pending: Arc<AtomicBool>) -> Self {
        self.clear_pending = Some(pending);
        self
    }

    /// The buffer alone, no longer returned to the pool by itself (the caller may give it back).
    pub(crate) fn detach(mut self) -> wgpu::Buffer {
        self.pool = None;
        self.buffer.take().expect("taken only here or in drop")
    }

    /// Whether a host write must first submit this buffer's clear.
    pub(crate) fn clear_pending(&self) -> bool {
        self.clear_pending
            .as_ref()
            .is_some_and(|p| p.load(Ordering::Relaxed))
    }
}

impl std::ops::Deref for PooledBuffer {
    type Target = wgpu::Buffer;
    fn deref(&self) -> &wgpu::Buffer {
        self.buffer.as_ref().expect("taken only in drop")
    }
}

impl Drop for PooledBuffer {
    fn drop(&mut self) {
        if let (Some(pool), Some(buffer)) = (self.pool.take(), self.buffer.take()) {
            pool.give_back(buffer, self.usage, self.clear_pending.as_ref());
        }
    }
}

/// Registers a recorder as open with the pool until it drops (after its submission).
pub(crate) struct OpenRecording {
    pool: Arc<BufferPool>,
    id: u64,
}

impl OpenRecording {
    pub(crate) fn new(pool: &Arc<BufferPool>) -> Self {
        Self {
            pool: pool.clone(),
            id: pool.open_recorder(),
        }
    }
}

impl Drop for OpenRecording {
    fn drop(&mut self) {
        self.pool.close_recorder(self.id);
    }
}
