//! Device tensors: a storage buffer with a shape and a dtype. Upload, download, poisoning.
use std::sync::Arc;

use wgpu::util::DeviceExt;

use super::device::Gpu;
use super::error::{GpuError, GpuResult};

/// Element types on the device. F16 is stored two to a u32 (element `i` in word `i / 2`, low
/// half first) and read with `unpack2x16float`, so no `shader-f16` feature is needed.
/// Quantized block formats (GGUF) are added beside these by the LLM loaders.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum DType {
    F32,
    F16,
    U32,
}

impl DType {
    /// Bytes a buffer needs for `numel` elements (rounded up to whole u32 words).
    pub fn storage_bytes(self, numel: usize) -> u64 {
        let bytes = match self {
            DType::F32 | DType::U32 => numel * 4,
            DType::F16 => numel.div_ceil(2) * 4,
        };
        // wgpu refuses zero-sized bindings; keep one word.
        bytes.max(4) as u64
    }

    /// The word pattern of a quiet NaN (used to poison outputs).
    fn nan_word(self) -> u32 {
        match self {
            DType::F32 => 0x7fc0_0000,
            DType::F16 => 0x7e00_7e00,
            DType::U32 => 0xffff_ffff,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            DType::F32 => "f32",
            DType::F16 => "f16",
            DType::U32 => "u32",
        }
    }
}

#[derive(Clone)]
pub struct Tensor {
    pub(crate) buffer: Arc<wgpu::Buffer>,
    shape: Vec<usize>,
    dtype: DType,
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
        })
    }

    fn check_size(gpu: &Gpu, what: &str, shape: &[usize], dtype: DType) -> GpuResult<u64> {
        let bytes = dtype.storage_bytes(shape.iter().product());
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
    pub fn empty(gpu: &Gpu, shape: &[usize], dtype: DType) -> GpuResult<Tensor> {
        let bytes = Self::check_size(gpu, "output", shape, dtype)?;
        let buffer = if gpu.poison_new_tensors() {
            let words = vec![dtype.nan_word(); (bytes / 4) as usize];
            gpu.device
                .create_buffer_init(&wgpu::util::BufferInitDescriptor {
                    label: Some("tensor(poisoned)"),
                    contents: bytemuck::cast_slice(&words),
                    usage: Self::USAGE,
                })
        } else {
            gpu.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("tensor"),
                size: bytes,
                usage: Self::USAGE,
                mapped_at_creation: false,
            })
        };
        Ok(Tensor {
            buffer: Arc::new(buffer),
            shape: shape.to_vec(),
            dtype,
        })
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
        let buffer = gpu
            .device
            .create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some(what),
                contents: bytemuck::cast_slice(&contents),
                usage: Self::USAGE,
            });
        Ok(Tensor {
            buffer: Arc::new(buffer),
            shape: shape.to_vec(),
            dtype,
        })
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

    /// Overwrite the first elements from the host (the queue orders it before later work).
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
        gpu.queue.write_buffer(
            &self.buffer,
            (offset_elems * 4) as u64,
            bytemuck::cast_slice(data),
        );
        Ok(())
    }

    /// Copy to the host as raw words (submits and waits: call only for what you need).
    pub fn read_words(&self, gpu: &Gpu) -> GpuResult<Vec<u32>> {
        let bytes = self.buffer.size();
        let staging = gpu.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("readback"),
            size: bytes,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let mut encoder = gpu.device.create_command_encoder(&Default::default());
        encoder.copy_buffer_to_buffer(&self.buffer, 0, &staging, 0, bytes);
        gpu.queue.submit([encoder.finish()]);
        let (tx, rx) = std::sync::mpsc::channel();
        staging.map_async(wgpu::MapMode::Read, .., move |r| {
            let _ = tx.send(r);
        });
        gpu.wait_idle()?;
        let what = format!("{self:?}");
        rx.recv()
            .map_err(|e| GpuError::Readback {
                what: what.clone(),
                message: e.to_string(),
            })?
            .map_err(|e| GpuError::Readback {
                what: what.clone(),
                message: e.to_string(),
            })?;
        let view = staging
            .get_mapped_range(..)
            .map_err(|e| GpuError::Readback {
                what,
                message: e.to_string(),
            })?;
        let words: Vec<u32> = bytemuck::cast_slice(&view).to_vec();
        drop(view);
        staging.unmap();
        Ok(words)
    }

    /// Values as f32 whatever the float dtype.
    pub fn read_f32(&self, gpu: &Gpu) -> GpuResult<Vec<f32>> {
        let words = self.read_words(gpu)?;
        let n = self.numel();
        Ok(match self.dtype {
            DType::F32 => bytemuck::cast_slice(&words)[..n].to_vec(),
            DType::F16 => unpack_f16(&words, n).into_iter().map(f32::from).collect(),
            DType::U32 => words[..n].iter().map(|&w| w as f32).collect(),
        })
    }

    pub fn read_u32(&self, gpu: &Gpu) -> GpuResult<Vec<u32>> {
        let mut words = self.read_words(gpu)?;
        words.truncate(self.numel());
        Ok(words)
    }
}

pub fn pack_f16(data: &[half::f16]) -> Vec<u32> {
    data.chunks(2)
        .map(|p| {
            let lo = p[0].to_bits() as u32;
            let hi = p.get(1).map_or(0, |h| h.to_bits() as u32);
            lo | (hi << 16)
        })
        .collect()
}

pub fn unpack_f16(words: &[u32], n: usize) -> Vec<half::f16> {
    (0..n)
        .map(|i| half::f16::from_bits((words[i / 2] >> (16 * (i % 2))) as u16))
        .collect()
}
