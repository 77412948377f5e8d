//! Device tensors: a storage buffer with a shape and a dtype. Upload, download, poisoning.
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use wgpu::util::DeviceExt;

use super::buffer_pool::PooledBuffer;
use super::device::{read_buffer_words, Gpu};
use super::dtype::{
    dequantize_words, pack_f16, repack_ggml_blocks, unpack_f16, DType, QUANT_BLOCK,
};
use super::error::{GpuError, GpuResult};
use super::texel_tensor::TexelTensor;
use super::weight_texture::WeightTexture;

#[derive(Clone)]
pub struct Tensor {
    /// Back to the device's pool when the last tensor holding it drops (gpu::buffer_pool).
    pub(crate) buffer: Arc<PooledBuffer>,
    shape: Vec<usize>,
    dtype: DType,
    /// A read-only copy for kernels that read weights as a texture (see [`Tensor::into_weight`]).
    texture: Option<Arc<WeightTexture>>,
    /// The same values in a texel tensor, for kernels that read activations cheaper from a
    /// texture (see `KernelRegistry::texel_activations`), kept equal to the buffer by the
    /// recorder: a write that does not also write it marks it stale.
    texels: Option<Arc<TexelMirror>>,
}

/// A texel tensor mirroring a tensor's buffer, and whether it still holds the buffer's values
/// at this point of the recording (recording order is execution order).
struct TexelMirror {
    texels: TexelTensor,
    current: AtomicBool,
}

impl TexelMirror {
    fn new(texels: TexelTensor) -> Arc<Self> {
        Arc::new(Self {
            texels,
            current: AtomicBool::new(true),
        })
    }
}

impl std::fmt::Debug for Tensor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Tensor({:?}, {})", self.shape, self.dtype.name())
    }
}

fn describe(shape: &[usize], dtype: DType) -> String {
    format!("{shape:?} {}", dtype.name())
}

impl Tensor {
    pub fn shape(&self) -> &[usize] {
        &self.shape
    }
    pub fn dtype(&self) -> DType {
        self.dtype
    }
    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }
    pub fn rank(&self) -> usize {
        self.shape.len()
    }
    /// Size of dimension `d`, counting negative indices from the end.
    pub fn dim(&self, d: isize) -> usize {
        let i = if d < 0 {
            self.shape.len() as isize + d
        } else {
            d
        };
        self.shape[i as usize]
    }
    pub fn buffer(&self) -> &wgpu::Buffer {
        &self.buffer
    }

    /// Same buffer, another shape with the same element count.
    pub fn reshape(&self, shape: &[usize]) -> GpuResult<Tensor> {
        let n: usize = shape.iter().product();
        if n != self.numel() {
            return Err(super::error::shape_error(
                "reshape",
                format!(
                    "cannot view {:?} ({} elements) as {shape:?}",
                    self.shape,
                    self.numel()
                ),
            ));
        }
        Ok(Tensor {
            buffer: self.buffer.clone(),
            shape: shape.to_vec(),
            dtype: self.dtype,
            texture: self.texture.clone(),
            texels: self.texels.clone(),
        })
    }

    fn check_size(gpu: &Gpu, what: &str, shape: &[usize], dtype: DType) -> GpuResult<u64> {
        let numel = shape
            .iter()
            .try_fold(1usize, |n, &d| n.checked_mul(d))
            .unwrap_or(usize::MAX);
        let bytes = dtype.storage_bytes(numel);
        let limit = gpu.max_binding_bytes();
        if bytes > limit {
            return Err(GpuError::TensorTooLarge {
                what: format!("{what} {}", describe(shape, dtype)),
                bytes,
                limit,
                adapter: gpu.info.name.clone(),
            });
        }
        Ok(bytes)
    }

    const USAGE: wgpu::BufferUsages = wgpu::BufferUsages::STORAGE
        .union(wgpu::BufferUsages::COPY_SRC)
        .union(wgpu::BufferUsages::COPY_DST);

    /// An output tensor. Contents are zero, or NaN when the device poisons new tensors.
    /// A pooled buffer is cleared (or poisoned) before any later use, like a new one.
    pub fn empty(gpu: &Gpu, shape: &[usize], dtype: DType) -> GpuResult<Tensor> {
        let bytes = Self::check_size(gpu, "output", shape, dtype)?;
        let poison = gpu.poison_new_tensors();
        let nan_words = || vec![dtype.nan_word(); (bytes / 4) as usize];
        let buffer = match gpu.reuse_buffer(bytes, Self::USAGE) {
            Some(buffer) if poison => {
                gpu.queue
                    .write_buffer(&buffer, 0, bytemuck::cast_slice(&nan_words()));
                buffer
            }
            Some(buffer) => {
                let pending = gpu.pool.clear_before_next_submit(&buffer);
                buffer.with_clear_pending(pending)
            }
            None => {
                let what = format!("tensor {}", describe(shape, dtype));
                gpu.new_buffer(&what, bytes, Self::USAGE, || {
                    if poison {
                        gpu.device
                            .create_buffer_init(&wgpu::util::BufferInitDescriptor {
                                label: Some("tensor(poisoned)"),
                                contents: bytemuck::cast_slice(&nan_words()),
                                usage: Self::USAGE,
                            })
                    } else {
                        gpu.device.create_buffer(&wgpu::BufferDescriptor {
                            label: Some("tensor"),
                            size: bytes,
                            usage: Self::USAGE,
                            mapped_at_creation: false,
                        })
                    }
                })?
            }
        };
        Ok(Self::wrap(buffer, shape, dtype))
    }

    fn wrap(buffer: PooledBuffer, shape: &[usize], dtype: DType) -> Tensor {
        Tensor {
            buffer: Arc::new(buffer),
            shape: shape.to_vec(),
            dtype,
            texture: None,
            texels: None,
        }
    }

    fn from_words(
        gpu: &Gpu,
        what: &str,
        shape: &[usize],
        dtype: DType,
        words: &[u32],
    ) -> GpuResult<Tensor> {
        Self::check_size(gpu, what, shape, dtype)?;
        let mut contents = words.to_vec();
        if contents.is_empty() {
            contents.push(0);
        }
        // The buffer is as long as the words (create_buffer_init's size), so a pooled one of
        // that size is overwritten whole.
        let bytes = contents.len() as u64 * 4;
        if let Some(buffer) = gpu.reuse_buffer(bytes, Self::USAGE) {
            gpu.queue
                .write_buffer(&buffer, 0, bytemuck::cast_slice(&contents));
            return Ok(Self::wrap(buffer, shape, dtype));
        }
        let label = format!("{what} {}", describe(shape, dtype));
        let buffer = gpu.new_buffer(&label, bytes, Self::USAGE, || {
            gpu.device
                .create_buffer_init(&wgpu::util::BufferInitDescriptor {
                    label: Some(what),
                    contents: bytemuck::cast_slice(&contents),
                    usage: Self::USAGE,
                })
        })?;
        Ok(Self::wrap(buffer, shape, dtype))
    }

    fn check_len(what: &str, shape: &[usize], len: usize) -> GpuResult<()> {
        let n: usize = shape.iter().product();
        if n != len {
            return Err(super::error::shape_error(
                "upload",
                format!("{what}: shape {shape:?} holds {n} elements but {len} were given"),
            ));
        }
        Ok(())
    }

    pub fn from_f32(gpu: &Gpu, shape: &[usize], data: &[f32]) -> GpuResult<Tensor> {
        Self::check_len("f32 upload", shape, data.len())?;
        Self::from_words(
            gpu,
            "f32 upload",
            shape,
            DType::F32,
            bytemuck::cast_slice(data),
        )
    }

    pub fn from_u32(gpu: &Gpu, shape: &[usize], data: &[u32]) -> GpuResult<Tensor> {
        Self::check_len("u32 upload", shape, data.len())?;
        Self::from_words(gpu, "u32 upload", shape, DType::U32, data)
    }

    /// f16 values packed two per u32.
    pub fn from_f16(gpu: &Gpu, shape: &[usize], data: &[half::f16]) -> GpuResult<Tensor> {
        Self::check_len("f16 upload", shape, data.len())?;
        Self::from_words(gpu, "f16 upload", shape, DType::F16, &pack_f16(data))
    }

    /// Rounds f32 to f16 on the host, then uploads packed.
    pub fn from_f32_as_f16(gpu: &Gpu, shape: &[usize], data: &[f32]) -> GpuResult<Tensor> {
        let h: Vec<half::f16> = data.iter().map(|&x| half::f16::from_f32(x)).collect();
        Self::from_f16(gpu, shape, &h)
    }

    /// Upload GGUF blocks (`dtype` quantized, `ggml` the tensor's bytes as in the file, rows of
    /// `shape`'s last dim, a multiple of 32) repacked into the device layout described at
    /// [`DType`]. Stays quantized on the device.
    pub fn from_ggml_blocks(
        gpu: &Gpu,
        shape: &[usize],
        dtype: DType,
        ggml: &[u8],
    ) -> GpuResult<Tensor> {
        let numel: usize = shape.iter().product();
        let row = shape.last().copied().unwrap_or(0);
        if !dtype.is_quantized()
            || row % QUANT_BLOCK != 0
            || ggml.len() != numel / QUANT_BLOCK * dtype.ggml_block_bytes()
        {
            return Err(super::error::shape_error(
                "upload",
                format!(
                    "{} blocks for shape {shape:?}: rows must be a multiple of {QUANT_BLOCK} and \
                     the data {} bytes ({} expected)",
                    dtype.name(),
                    ggml.len(),
                    numel / QUANT_BLOCK * dtype.ggml_block_bytes().max(1)
                ),
            ));
        }
        let words = repack_ggml_blocks(dtype, ggml, row);
        Self::from_words(gpu, "quantized upload", shape, dtype, &words)
    }

    /// Declare this tensor a weight. Where the registry wants texture-read weights (CPU
    /// adapters) it also gets a texture copy that qmatmul reads instead of the buffer, which
    /// costs the weight's size a second time in device memory; every write of the buffer
    /// (a kernel, a recorded copy, `write_f32`) refreshes the copy, so in-place updates work.
    pub fn into_weight(mut self, gpu: &Gpu) -> Tensor {
        if gpu.registry.texture_weights() && self.texture.is_none() {
            let bytes = self.dtype.storage_bytes(self.numel());
            self.texture = WeightTexture::copy_of(gpu, &self.buffer, bytes);
        }
        self
    }

    /// An f32 output tensor with a texel copy beside its buffer when the registry wants
    /// texel activations and the texture limit holds it (element count a multiple of 4);
    /// the kernel that writes it must write both (see [`Tensor::texels`]).
    pub fn empty_activation(gpu: &Gpu, shape: &[usize]) -> GpuResult<Tensor> {
        let mut t = Self::empty(gpu, shape, DType::F32)?;
        if gpu.registry.texel_activations() {
            t.texels = TexelTensor::zeros(gpu, shape).map(TexelMirror::new);
        }
        Ok(t)
    }

    /// An f32 upload with a texel copy, as [`Tensor::empty_activation`] decides.
    pub fn activation_from_f32(gpu: &Gpu, shape: &[usize], data: &[f32]) -> GpuResult<Tensor> {
        let mut t = Self::from_f32(gpu, shape, data)?;
        if gpu.registry.texel_activations() && TexelTensor::fits(gpu, shape) {
            t.texels = Some(TexelMirror::new(TexelTensor::from_f32(gpu, shape, data)?));
        }
        Ok(t)
    }

    /// The texel copy of an activation while it holds the same values as the buffer (None
    /// once something wrote only the buffer).
    pub fn texels(&self) -> Option<&TexelTensor> {
        self.texels
            .as_deref()
            .filter(|m| m.current.load(Ordering::Relaxed))
            .map(|m| &m.texels)
    }

    /// The texel copy whatever it holds: what a kernel writing this tensor may also write.
    pub(crate) fn texel_mirror(&self) -> Option<&TexelTensor> {
        self.texels.as_deref().map(|m| &m.texels)
    }

    /// Something just wrote this tensor's buffer (recorded or queued): its texel copy holds the
    /// same values from now on only when `texels_too` (the writer wrote it as well).
    pub(crate) fn note_buffer_write(&self, texels_too: bool) {
        if let Some(m) = &self.texels {
            m.current.store(texels_too, Ordering::Relaxed);
        }
    }

    /// The texture copy made by [`Tensor::into_weight`], if any.
    pub(crate) fn weight_texture(&self) -> Option<&wgpu::TextureView> {
        self.texture.as_ref().map(|t| &t.view)
    }

    /// The weight texture to refresh after a write of the buffer, if any.
    pub(crate) fn weight_texture_copy(&self) -> Option<&WeightTexture> {
        self.texture.as_deref()
    }

    /// Overwrite the first elements from the host (the queue orders it before later work).
    /// A weight's texture copy is refreshed; a texel copy is marked stale.
    pub fn write_f32(&self, gpu: &Gpu, offset_elems: usize, data: &[f32]) -> GpuResult<()> {
        if self.dtype != DType::F32 || offset_elems + data.len() > self.numel() {
            return Err(super::error::shape_error(
                "write_f32",
                format!(
                    "{} f32 values at {offset_elems} do not fit {self:?}",
                    data.len()
                ),
            ));
        }
        if self.buffer.clear_pending() {
            // The queued write runs before the next submission's commands, clear included.
            gpu.submit_clears();
        }
        gpu.queue.write_buffer(
            &self.buffer,
            (offset_elems * 4) as u64,
            bytemuck::cast_slice(data),
        );
        self.note_buffer_write(false);
        if let Some(texture) = &self.texture {
            let mut encoder = gpu.device.create_command_encoder(&Default::default());
            texture.record_refresh(&mut encoder, &self.buffer);
            gpu.submit([encoder.finish()]);
        }
        Ok(())
    }

    /// Copy to the host as raw words (submits and waits: call only for what you need).
    pub fn read_words(&self, gpu: &Gpu) -> GpuResult<Vec<u32>> {
        read_buffer_words(gpu, &self.buffer, &format!("{self:?}"))
    }

    /// Values as f32 whatever the float dtype.
    pub fn read_f32(&self, gpu: &Gpu) -> GpuResult<Vec<f32>> {
        let words = self.read_words(gpu)?;
        let n = self.numel();
        Ok(match self.dtype {
            DType::F32 => bytemuck::cast_slice(&words)[..n].to_vec(),
            DType::F16 => unpack_f16(&words, n).into_iter().map(f32::from).collect(),
            DType::U32 => words[..n].iter().map(|&w| w as f32).collect(),
            DType::Q8_0 | DType::Q4_0 | DType::Q4_1 => dequantize_words(
                self.dtype,
                &words,
                n,
                self.shape.last().copied().unwrap_or(n),
            ),
        })
    }

    pub fn read_u32(&self, gpu: &Gpu) -> GpuResult<Vec<u32>> {
        let mut words = self.read_words(gpu)?;
        words.truncate(self.numel());
        Ok(words)
    }
}
