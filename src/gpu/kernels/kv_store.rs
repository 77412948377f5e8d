//! Where a layer's keys and values live for the kernels that write and read them (the QKV
//! projection's epilogue, qkv_rope_scatter, attention): storage buffers, or on CPU adapters
//! texel tensors; and the [`KvCache`] that decode steps append to, with the per-sequence
//! lengths attention reads ([`seq_info`]). Both are re-exported by gpu::kernels::attention.
use super::u32_of;
use crate::gpu::error::{guard, shape_error, GpuResult};
use crate::gpu::{Access, Binding, DType, Gpu, Recorder, Tensor, TexelTensor};

const KERNEL: &str = "kv store";
/// `seq_info` reports as part of the attention launcher, whose `seq` tensor it builds.
const ATTENTION: &str = "attention";

/// Where one layer's keys (or values) live: a storage buffer, or on CPU adapters a texel
/// tensor (gpu::texel_tensor), which lavapipe reads with vector gathers instead of a loop over
/// the lanes. Both hold f32 `[batch, kv_cap, n_kv_heads, head_dim]` in the same element order.
#[derive(Clone, Copy, Debug)]
pub enum KvRef<'a> {
    Buffer(&'a Tensor),
    Texture(&'a TexelTensor),
}

impl<'a> KvRef<'a> {
    pub fn shape(&self) -> &'a [usize] {
        match *self {
            KvRef::Buffer(t) => t.shape(),
            KvRef::Texture(t) => t.shape(),
        }
    }

    pub fn is_f32(&self) -> bool {
        match self {
            KvRef::Buffer(t) => t.dtype() == DType::F32,
            KvRef::Texture(_) => true,
        }
    }

    pub fn is_texture(&self) -> bool {
        matches!(self, KvRef::Texture(_))
    }

    /// The elements in row-major order (tests and debugging).
    pub fn read_f32(&self, gpu: &Gpu) -> GpuResult<Vec<f32>> {
        match self {
            KvRef::Buffer(t) => t.read_f32(gpu),
            KvRef::Texture(t) => t.read_f32(gpu),
        }
    }

    /// The binding of a kernel that writes it.
    pub(crate) fn write_binding(&self) -> Binding<'a> {
        match *self {
            KvRef::Buffer(t) => Binding::Tensor(t),
            KvRef::Texture(t) => Binding::Texture(t.view()),
        }
    }

    /// The binding and how a kernel that reads it declares it.
    pub(crate) fn read_binding(&self) -> (Binding<'a>, Access) {
        match *self {
            KvRef::Buffer(t) => (Binding::Tensor(t), Access::Read),
            KvRef::Texture(t) => (Binding::Texture(t.view()), Access::Texture),
        }
    }
}

/// An owned layer of keys (or values): what a [`KvRef`] points at.
#[derive(Debug)]
pub enum KvStore {
    Buffer(Tensor),
    Texture(TexelTensor),
}

impl KvStore {
    /// f32 `[batch, kv_cap, n_kv_heads, head_dim]`: a texel tensor when `textures` asks for one
    /// and the adapter's texture limit holds it (head_dim a multiple of 4), else a buffer.
    pub fn new(gpu: &Gpu, shape: [usize; 4], textures: bool) -> GpuResult<KvStore> {
        if textures && shape[3].is_multiple_of(4) {
            if let Some(t) = TexelTensor::zeros(gpu, &shape) {
                return Ok(KvStore::Texture(t));
            }
        }
        Ok(KvStore::Buffer(Tensor::empty(gpu, &shape, DType::F32)?))
    }

    pub fn as_kv(&self) -> KvRef<'_> {
        match self {
            KvStore::Buffer(t) => KvRef::Buffer(t),
            KvStore::Texture(t) => KvRef::Texture(t),
        }
    }

    /// Record a copy of `count` elements from element `src_at` of `src` to `dst_at` of `dst`
    /// (whole rows of a cache: multiples of 4 for texel tensors). Both must be of one kind.
    pub fn record_copy(
        rec: &mut Recorder,
        src: &KvStore,
        src_at: usize,
        dst: &KvStore,
        dst_at: usize,
        count: usize,
    ) -> GpuResult<()> {
        match (src, dst) {
            (KvStore::Buffer(s), KvStore::Buffer(d)) => {
                guard(
                    (src_at + count) <= s.numel() && (dst_at + count) <= d.numel(),
                    KERNEL,
                    || {
                        format!("copy of {count} elements from {src_at} of {s:?} to {dst_at} of {d:?} does not fit")
                    },
                )?;
                rec.copy(s, src_at as u64 * 4, d, dst_at as u64 * 4, count as u64 * 4);
                Ok(())
            }
            (KvStore::Texture(s), KvStore::Texture(d)) => {
                guard(
                    src_at.is_multiple_of(4) && dst_at.is_multiple_of(4) && count.is_multiple_of(4),
                    KERNEL,
                    || {
                        format!("texel copies move whole vec4s: {count} elements from {src_at} to {dst_at}")
                    },
                )?;
                rec.copy_texels(s, src_at / 4, d, dst_at / 4, count / 4)
            }
            _ => Err(shape_error(
                KERNEL,
                format!("cannot copy between a buffer and a texture cache ({src:?} → {dst:?})"),
            )),
        }
    }
}

impl<'a> From<&'a Tensor> for KvRef<'a> {
    fn from(t: &'a Tensor) -> Self {
        KvRef::Buffer(t)
    }
}

impl<'a> From<&'a TexelTensor> for KvRef<'a> {
    fn from(t: &'a TexelTensor) -> Self {
        KvRef::Texture(t)
    }
}

/// Cache writers for the rope epilogue and qkv_rope_scatter, with k and v at `bindings`:
/// `kv_put_k/v(e, value)` writes element e of a buffer cache, `kv_texel_k/v(i, value)` vec4 i
/// of a texel tensor. Both pairs exist in either mode so every entry point compiles; the
/// other pair is empty and never called.
pub(crate) fn wgsl_cache_writers(texels: bool, bindings: [u32; 2]) -> String {
    let mut text = String::new();
    for (name, binding) in [("k", bindings[0]), ("v", bindings[1])] {
        if texels {
            text += &crate::gpu::texel_tensor::wgsl_store(
                binding,
                &format!("{name}_cache_tex"),
                &format!("kv_texel_{name}"),
            );
            text += &format!("fn kv_put_{name}(e: u32, value: f32) {{}}\n");
        } else {
            text += &format!(
                "@group(0) @binding({binding}) var<storage, read_write> {name}_cache: array<f32>;\n\
                 fn kv_put_{name}(e: u32, value: f32) {{\n    {name}_cache[e] = value;\n}}\n\
                 fn kv_texel_{name}(i: u32, value: vec4<f32>) {{}}\n"
            );
        }
    }
    text
}

/// Per-sequence `(kv_len, q_offset)` as the u32 `[batch, 2]` tensor `attention` reads.
pub fn seq_info(gpu: &Gpu, kv_lens: &[usize], q_offsets: &[usize]) -> GpuResult<Tensor> {
    guard(kv_lens.len() == q_offsets.len(), ATTENTION, || {
        format!(
            "seq_info: {} kv lengths but {} query offsets",
            kv_lens.len(),
            q_offsets.len()
        )
    })?;
    let mut words = Vec::with_capacity(2 * kv_lens.len());
    for (&l, &o) in kv_lens.iter().zip(q_offsets) {
        words.push(u32_of(l, ATTENTION, "kv_len")?);
        words.push(u32_of(o, ATTENTION, "q_offset")?);
    }
    Tensor::from_u32(gpu, &[kv_lens.len(), 2], &words)
}

/// Keys and values of `batch` sequences with room for `max_len` rows each, in the layout
/// `attention` reads (`[batch, max_len, n_kv_heads, head_dim]` f32). The host keeps each
/// sequence's length; `append` records copies of new rows at those lengths.
pub struct KvCache {
    pub k: Tensor,
    pub v: Tensor,
    lens: Vec<usize>,
}

impl KvCache {
    pub fn new(
        gpu: &Gpu,
        batch: usize,
        max_len: usize,
        n_kv_heads: usize,
        head_dim: usize,
    ) -> GpuResult<KvCache> {
        let shape = [batch, max_len, n_kv_heads, head_dim];
        Ok(KvCache {
            k: Tensor::empty(gpu, &shape, DType::F32)?,
            v: Tensor::empty(gpu, &shape, DType::F32)?,
            lens: vec![0; batch],
        })
    }

    pub fn batch(&self) -> usize {
        self.k.dim(0)
    }
    pub fn max_len(&self) -> usize {
        self.k.dim(1)
    }
    /// Rows held per sequence.
    pub fn lens(&self) -> &[usize] {
        &self.lens
    }

    /// Forget sequence `b` (its slot is reused by the next episode); rows are overwritten later.
    pub fn reset(&mut self, b: usize) {
        self.lens[b] = 0;
    }

    /// Record copies of `rows[b]` new rows of sequence b (the first ones of `k_new[b]`,
    /// `v_new[b]`, both `[batch, t, n_kv_heads, head_dim]` f32) to its current length, and
    /// advance the lengths. Returns the `seq` tensor for attention of the new rows as queries:
    /// `(kv_len, q_offset) = (new length, old length)`.
    #[track_caller]
    pub fn append(
        &mut self,
        rec: &mut Recorder,
        k_new: &Tensor,
        v_new: &Tensor,
        rows: &[usize],
    ) -> GpuResult<Tensor> {
        const KV: &str = "kv_cache_append";
        let (batch, max_len) = (self.batch(), self.max_len());
        let row_shape = &self.k.shape()[2..];
        for (name, t) in [("k_new", k_new), ("v_new", v_new)] {
            guard(
                t.dtype() == DType::F32
                    && t.rank() == 4
                    && t.dim(0) == batch
                    && &t.shape()[2..] == row_shape,
                KV,
                || {
                    format!(
                        "{name} must be f32 [batch = {batch}, t, {}, {}], got {t:?}",
                        row_shape[0], row_shape[1]
                    )
                },
            )?;
        }
        guard(k_new.shape() == v_new.shape(), KV, || {
            format!("k_new {k_new:?} and v_new {v_new:?} differ")
        })?;
        guard(rows.len() == batch, KV, || {
            format!("{} row counts for a batch of {batch}", rows.len())
        })?;
        let t = k_new.dim(1);
        for (b, &n) in rows.iter().enumerate() {
            guard(n <= t, KV, || {
                format!("sequence {b}: {n} new rows but k_new {k_new:?} holds {t}")
            })?;
            guard(self.lens[b] + n <= max_len, KV, || {
                format!(
                    "sequence {b}: {} rows + {n} new exceed the cache's max_len = {max_len}",
                    self.lens[b]
                )
            })?;
        }
        let row_bytes = (row_shape[0] * row_shape[1] * 4) as u64;
        let old = self.lens.clone();
        for (b, &n) in rows.iter().enumerate() {
            if n == 0 {
                continue;
            }
            let src = (b * t) as u64 * row_bytes;
            let dst = (b * max_len + old[b]) as u64 * row_bytes;
            rec.copy(k_new, src, &self.k, dst, n as u64 * row_bytes);
            rec.copy(v_new, src, &self.v, dst, n as u64 * row_bytes);
            self.lens[b] += n;
        }
        seq_info(rec.gpu(), &self.lens, &old)
    }
}
