//! Records many dispatches into one command encoder and submits them together: a model step
//! is one submission, not a submit-and-wait per op. Consecutive dispatches share one compute
//! pass, and their parameters one uniform buffer (at aligned offsets): a pass and a buffer per
//! dispatch cost wgpu more host time than the recording itself (usage scopes sized by every
//! buffer the device holds, an allocation per buffer).
use std::num::NonZeroU64;

use super::buffer_pool::{OpenRecording, PooledBuffer};
use super::device::Gpu;
use super::error::{shape_error, GpuResult};
use super::pipelines::{Access, KernelSpec};
use super::profiler::DispatchTimer;
use super::tensor::Tensor;
use super::texel_tensor::TexelTensor;

/// What one binding of a dispatch refers to.
#[derive(Clone, Copy)]
pub enum Binding<'a> {
    Tensor(&'a Tensor),
    Texture(&'a wgpu::TextureView),
}

pub struct Recorder<'g> {
    gpu: &'g Gpu,
    /// The open compute pass; ended before any copy and before submitting.
    pass: Option<wgpu::ComputePass<'static>>,
    encoder: wgpu::CommandEncoder,
    params: ParamArena,
    dispatches: usize,
    /// While the device is profiling: the timestamps around each dispatch.
    timer: Option<DispatchTimer>,
    /// Buffers dropped while this is open are not handed out again before it submits.
    _open: OpenRecording,
}

/// Bytes of each uniform buffer the parameters of a recorder's dispatches are packed into.
const PARAM_ARENA_BYTES: u64 = 64 << 10;

/// Dispatch parameters packed into shared uniform buffers; the bytes are written by the queue
/// just before the recorder's commands are submitted (each buffer serves one submission).
struct ParamArena {
    align: u64,
    /// Each buffer with the bytes it will hold; the last one is being filled. Pooled: the
    /// recorder is open until its submission, so none is handed out before the write lands.
    buffers: Vec<(PooledBuffer, Vec<u8>)>,
}

impl ParamArena {
    fn new(gpu: &Gpu) -> Self {
        Self {
            align: (gpu.limits.min_uniform_buffer_offset_alignment as u64).max(16),
            buffers: Vec::new(),
        }
    }

    /// Place `bytes` (a multiple of 16 long); returns the buffer and offset it will be at.
    fn push(&mut self, gpu: &Gpu, bytes: &[u8]) -> (wgpu::Buffer, u64) {
        let len = bytes.len() as u64;
        let align = self.align;
        let fits = |(buffer, data): &(PooledBuffer, Vec<u8>)| {
            (data.len() as u64).next_multiple_of(align) + len <= buffer.size()
        };
        if !self.buffers.last().is_some_and(fits) {
            const USAGE: wgpu::BufferUsages =
                wgpu::BufferUsages::UNIFORM.union(wgpu::BufferUsages::COPY_DST);
            let size = PARAM_ARENA_BYTES.max(len);
            let buffer = gpu.reuse_buffer(size, USAGE).unwrap_or_else(|| {
                gpu.pool.note_buffer_created(size);
                let buffer = gpu.device.create_buffer(&wgpu::BufferDescriptor {
                    label: Some("params"),
                    size,
                    usage: USAGE,
                    mapped_at_creation: false,
                });
                PooledBuffer::new(buffer, USAGE, Some(&gpu.pool))
            });
            self.buffers.push((buffer, Vec::new()));
        }
        let (buffer, data) = self.buffers.last_mut().expect("arena buffer just ensured");
        let offset = (data.len() as u64).next_multiple_of(align);
        data.resize(offset as usize, 0);
        data.extend_from_slice(bytes);
        (wgpu::Buffer::clone(buffer), offset)
    }

    /// Queue the writes of every buffer's bytes (they land before the next submission).
    fn write(self, queue: &wgpu::Queue) {
        for (buffer, data) in &self.buffers {
            queue.write_buffer(buffer, 0, data);
        }
    }
}

impl<'g> Recorder<'g> {
    pub fn new(gpu: &'g Gpu) -> Self {
        let encoder = gpu
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                label: Some("step"),
            });
        Self {
            gpu,
            pass: None,
            encoder,
            params: ParamArena::new(gpu),
            dispatches: 0,
            timer: gpu.is_profiling().then(DispatchTimer::new),
            _open: OpenRecording::new(&gpu.pool),
        }
    }

    /// The encoder for a copy: the open compute pass (if any) ends first.
    pub(crate) fn encoder(&mut self) -> &mut wgpu::CommandEncoder {
        self.pass = None;
        &mut self.encoder
    }

    pub fn gpu(&self) -> &'g Gpu {
        self.gpu
    }

    pub fn dispatch_count(&self) -> usize {
        self.dispatches
    }

    /// Record one dispatch: binding 0 gets `params` as a uniform, bindings 1.. the tensors.
    #[track_caller]
    pub fn dispatch<P: bytemuck::Pod>(
        &mut self,
        spec: &KernelSpec,
        params: &P,
        tensors: &[&Tensor],
        workgroups: [u32; 3],
    ) -> GpuResult<()> {
        let bindings: Vec<Binding> = tensors.iter().map(|t| Binding::Tensor(t)).collect();
        self.dispatch_bindings(spec, params, &bindings, workgroups)
    }

    /// `dispatch` for kernels that also bind textures.
    #[track_caller]
    pub fn dispatch_bindings<P: bytemuck::Pod>(
        &mut self,
        spec: &KernelSpec,
        params: &P,
        tensors: &[Binding],
        workgroups: [u32; 3],
    ) -> GpuResult<()> {
        assert_eq!(
            tensors.len(),
            spec.bindings.len(),
            "{}: launcher passed {} tensors for {} bindings",
            spec.entry,
            tensors.len(),
            spec.bindings.len()
        );
        let max = self.gpu.limits.max_compute_workgroups_per_dimension;
        if workgroups.iter().any(|&w| w > max) {
            return Err(shape_error(
                spec.family,
                format!(
                    "{} needs {workgroups:?} workgroups but the adapter allows {max} per dimension; \
                     split the input into smaller batches",
                    spec.entry
                ),
            ));
        }
        if workgroups.contains(&0) {
            return Ok(());
        }
        let compiled = self.gpu.pipelines.get(&self.gpu.device, spec);
        // Uniform bindings are read in 16-byte rows; pad so a short struct is still valid.
        let mut bytes = bytemuck::bytes_of(params).to_vec();
        bytes.resize(bytes.len().div_ceil(16).max(1) * 16, 0);
        let (uniform, offset) = self.params.push(self.gpu, &bytes);
        let mut entries = vec![wgpu::BindGroupEntry {
            binding: 0,
            resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                buffer: &uniform,
                offset,
                size: NonZeroU64::new(bytes.len() as u64),
            }),
        }];
        for (i, t) in tensors.iter().enumerate() {
            entries.push(wgpu::BindGroupEntry {
                binding: i as u32 + 1,
                resource: match t {
                    Binding::Tensor(t) => t.buffer.as_entire_binding(),
                    Binding::Texture(view) => wgpu::BindingResource::TextureView(view),
                },
            });
        }
        let bind_group = self
            .gpu
            .device
            .create_bind_group(&wgpu::BindGroupDescriptor {
                label: Some(spec.entry),
                layout: &compiled.layout,
                entries: &entries,
            });
        if let Some(timer) = &mut self.timer {
            // A pass of its own between two timestamps (ended after the dispatch).
            let kernel = if spec.family == spec.entry {
                format!("{} {workgroups:?}", spec.entry)
            } else {
                format!("{}/{} {workgroups:?}", spec.family, spec.entry)
            };
            self.pass = None;
            let timed = self
                .encoder
                .begin_compute_pass(&wgpu::ComputePassDescriptor {
                    label: Some("timed dispatch"),
                    timestamp_writes: Some(timer.next_pass(self.gpu, kernel)),
                })
                .forget_lifetime();
            self.pass = Some(timed);
        }
        let encoder = &mut self.encoder;
        let pass = self.pass.get_or_insert_with(|| {
            encoder
                .begin_compute_pass(&wgpu::ComputePassDescriptor {
                    label: Some("dispatches"),
                    timestamp_writes: None,
                })
                .forget_lifetime()
        });
        pass.set_pipeline(&compiled.pipeline);
        pass.set_bind_group(0, &bind_group, &[]);
        pass.dispatch_workgroups(workgroups[0], workgroups[1], workgroups[2]);
        if self.timer.is_some() {
            self.pass = None;
        }
        self.dispatches += 1;
        self.after_writes(spec, tensors);
        Ok(())
    }

    /// Keep the device-specific copies of the tensors a dispatch wrote equal to their buffers:
    /// a weight's texture is copied again; a texel copy stays current only when the same
    /// dispatch wrote it too (bound as a write texture), else it is marked stale.
    fn after_writes(&mut self, spec: &KernelSpec, bindings: &[Binding]) {
        let wrote_texture = |view: &wgpu::TextureView| {
            bindings.iter().zip(spec.bindings).any(|(b, access)| {
                matches!((b, access), (Binding::Texture(v), Access::TextureWrite) if std::ptr::eq(*v, view))
            })
        };
        for (b, access) in bindings.iter().zip(spec.bindings) {
            let (Binding::Tensor(t), Access::ReadWrite) = (b, access) else {
                continue;
            };
            t.note_buffer_write(t.texel_mirror().is_some_and(|m| wrote_texture(m.view())));
            self.refresh_weight_texture(t);
        }
    }

    fn refresh_weight_texture(&mut self, t: &Tensor) {
        if let Some(texture) = t.weight_texture_copy() {
            texture.record_refresh(self.encoder(), &t.buffer);
        }
    }

    /// Copy `src` into `dst` at byte offsets (e.g. appending rows to a KV cache).
    pub fn copy(
        &mut self,
        src: &Tensor,
        src_offset: u64,
        dst: &Tensor,
        dst_offset: u64,
        bytes: u64,
    ) {
        self.encoder().copy_buffer_to_buffer(
            &src.buffer,
            src_offset,
            &dst.buffer,
            dst_offset,
            bytes,
        );
        // The copies beside the buffers follow: texels copied along where both sides have
        // current ones and the range is whole vec4s, else the destination's marked stale.
        const VEC4: u64 = 16;
        let whole = [src_offset, dst_offset, bytes]
            .iter()
            .all(|v| v.is_multiple_of(VEC4));
        let texels_too = match (src.texels(), dst.texels()) {
            (Some(s), Some(d)) if whole => {
                let at = |offset: u64| (offset / VEC4) as usize;
                self.copy_texels(s, at(src_offset), d, at(dst_offset), at(bytes))
                    .is_ok()
            }
            _ => false,
        };
        dst.note_buffer_write(texels_too);
        self.refresh_weight_texture(dst);
    }

    /// Copy `count` vec4s from vec4 `src_at` of `src` to vec4 `dst_at` of `dst` (rows of a KV
    /// cache, say), as rectangles that follow each texture's rows.
    pub fn copy_texels(
        &mut self,
        src: &TexelTensor,
        src_at: usize,
        dst: &TexelTensor,
        dst_at: usize,
        count: usize,
    ) -> GpuResult<()> {
        TexelTensor::record_copy(self.encoder(), src, src_at, dst, dst_at, count)
    }

    /// A texel tensor holding `t`'s values, for kernels that read them cheaper from one: a
    /// copy of the buffer recorded before the dispatches that follow. None when `t` is not
    /// f32 or the texel layout cannot hold it.
    pub fn texel_copy(&mut self, t: &Tensor) -> Option<TexelTensor> {
        if t.dtype() != super::DType::F32 {
            return None;
        }
        let copy = TexelTensor::zeros(self.gpu, t.shape())?;
        copy.record_fill(self.encoder(), t.buffer());
        Some(copy)
    }

    /// A texture copy of `t` (see gpu::weight_texture), recorded before the dispatches that
    /// follow: lavapipe fetches a texel with one gather where a storage load loops over the
    /// lanes. None when `t` does not fit the layout; the caller reads the buffer then.
    pub fn texture_copy(&mut self, t: &Tensor) -> Option<wgpu::TextureView> {
        let bytes = t.dtype().storage_bytes(t.numel());
        super::weight_texture::record_texture_copy(
            self.gpu,
            self.encoder(),
            &t.buffer,
            bytes,
            "activation texture",
        )
        .map(|(_texture, view)| view)
    }

    /// Submit what is recorded so far and go on recording into a fresh encoder: the device
    /// starts on the first part of a step while the host records the rest.
    pub fn flush(&mut self) {
        let fresh = Recorder::new(self.gpu);
        let dispatches = self.dispatches;
        std::mem::replace(self, fresh).submit();
        self.dispatches = dispatches;
    }

    /// Submit what is recorded. While profiling, this waits for the submission and adds its
    /// dispatch times to the device's totals (a failed readback drops them with a warning:
    /// timings never fail a step).
    pub fn submit(mut self) -> wgpu::SubmissionIndex {
        self.pass = None;
        self.params.write(&self.gpu.queue);
        let timer = self.timer.take();
        let resolved = timer
            .as_ref()
            .and_then(|t| t.resolve(self.gpu, &mut self.encoder));
        let index = self.gpu.submit([self.encoder.finish()]);
        // Only now may buffers dropped during the recording go to a new owner.
        drop(self._open);
        if let (Some(timer), Some(resolved)) = (timer, resolved) {
            if let Err(e) = timer.collect(self.gpu, &resolved) {
                eprintln!("warning: dispatch timings lost: {e}");
            }
        }
        index
    }
}

impl Gpu {
    /// Record a batch of dispatches with `f`, then submit them as one command buffer.
    pub fn record<T>(&self, f: impl FnOnce(&mut Recorder) -> GpuResult<T>) -> GpuResult<T> {
        let mut rec = Recorder::new(self);
        let out = f(&mut rec)?;
        rec.submit();
        Ok(out)
    }
}

/// Spread `groups` workgroups over x and y so no dimension passes the adapter's limit;
/// shaders recover the linear index as `wid.x + wid.y * nwg.x`.
pub fn grid_1d(gpu: &Gpu, groups: u32) -> [u32; 3] {
    let max = gpu.limits.max_compute_workgroups_per_dimension.max(1);
    if groups <= max {
        [groups, 1, 1]
    } else {
        let y = groups.div_ceil(max);
        [groups.div_ceil(y), y, 1]
    }
}
