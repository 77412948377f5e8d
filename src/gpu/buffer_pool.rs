//! The device's allocation counts: buffers and textures created, so benchmarks and tests can
//! see what a decode step, an agent decision or a training step allocates.
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

/// Counts since the device was opened (see [`Gpu::allocation_stats`](super::Gpu)).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct AllocationStats {
    /// Buffers created on the device (tensors, uploads, readback staging, dispatch parameters).
    pub buffers_created: u64,
    pub buffer_bytes_created: u64,
    /// Textures created (weight and activation texture copies, texel tensors).
    pub textures_created: u64,
    pub texture_bytes_created: u64,
}

impl AllocationStats {
    /// The counts from `earlier` to `self`.
    pub fn since(&self, earlier: &AllocationStats) -> AllocationStats {
        AllocationStats {
            buffers_created: self.buffers_created - earlier.buffers_created,
            buffer_bytes_created: self.buffer_bytes_created - earlier.buffer_bytes_created,
            textures_created: self.textures_created - earlier.textures_created,
            texture_bytes_created: self.texture_bytes_created - earlier.texture_bytes_created,
        }
    }
}

pub(crate) struct BufferPool {
    buffers_created: AtomicU64,
    buffer_bytes_created: AtomicU64,
    textures_created: AtomicU64,
    texture_bytes_created: AtomicU64,
}

impl BufferPool {
    pub(crate) fn new() -> Arc<Self> {
        Arc::new(Self {
            buffers_created: AtomicU64::new(0),
            buffer_bytes_created: AtomicU64::new(0),
            textures_created: AtomicU64::new(0),
            texture_bytes_created: AtomicU64::new(0),
        })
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
        AllocationStats {
            buffers_created: self.buffers_created.load(Ordering::Relaxed),
            buffer_bytes_created: self.buffer_bytes_created.load(Ordering::Relaxed),
            textures_created: self.textures_created.load(Ordering::Relaxed),
            texture_bytes_created: self.texture_bytes_created.load(Ordering::Relaxed),
        }
    }
}
