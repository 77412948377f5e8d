//! f32 tensors that kernels write and read as rgba32float storage textures, four elements a
//! texel: the KV cache on CPU adapters. lavapipe runs a storage-buffer load as a loop over
//! the 8 SIMD lanes, a scalar load and a bounds check each, but a texel load as one vector
//! gather (see gpu::weight_texture), and attention streams the whole cache every step.
//!
//! Layout: the elements in row-major order, as a buffer would hold them, vec4 `i` at texel
//! `(i & (WIDTH - 1), i >> WIDTH_SHIFT)` (the `wload` layout of gpu::weight_texture), so a
//! kernel swaps `kv4[i]` for `kv_load(i)`. wgpu zero-fills a new texture.
use super::device::{read_buffer_words, Gpu};
use super::error::{guard, shape_error, GpuResult};
use super::weight_texture::{texture_2d, WIDTH_SHIFT};

const WIDTH: u32 = 1 << WIDTH_SHIFT;
/// A texture-to-buffer copy needs rows of a multiple of 256 bytes: 16 texels.
const ROW_ALIGN_TEXELS: u32 = 16;

pub struct TexelTensor {
    texture: wgpu::Texture,
    view: wgpu::TextureView,
    shape: Vec<usize>,
    width: u32,
}

impl std::fmt::Debug for TexelTensor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "TexelTensor(f32 {:?})", self.shape)
    }
}

impl TexelTensor {
    /// A zeroed texture for an f32 tensor of `shape`. None when the element count is not a
    /// multiple of 4 or the adapter's 2D texture limit cannot hold it: the caller keeps a
    /// storage buffer then.
    pub fn zeros(gpu: &Gpu, shape: &[usize]) -> Option<TexelTensor> {
        let (width, height) = geometry(gpu, shape)?;
        let texture = texture_2d(
            gpu,
            "texel tensor",
            [width, height],
            wgpu::TextureFormat::Rgba32Float,
            wgpu::TextureUsages::STORAGE_BINDING
                | wgpu::TextureUsages::COPY_SRC
                | wgpu::TextureUsages::COPY_DST,
        )
        // Out of memory: the caller keeps a storage buffer, whose allocation then reports it.
        .ok()?;
        let view = texture.create_view(&Default::default());
        Some(TexelTensor {
            texture,
            view,
            shape: shape.to_vec(),
            width,
        })
    }

    /// A texel tensor holding `data`; an error names what does not fit (a length that is
    /// not the shape's, or a tensor this layout or the adapter's texture limit cannot hold).
    pub fn from_f32(gpu: &Gpu, shape: &[usize], data: &[f32]) -> GpuResult<TexelTensor> {
        let numel: usize = shape.iter().product();
        guard(data.len() == numel, "texel upload", || {
            format!(
                "{} values for shape {shape:?} ({numel} elements)",
                data.len()
            )
        })?;
        let t = Self::zeros(gpu, shape).ok_or_else(|| {
            shape_error(
                "texel upload",
                format!(
                    "f32 {shape:?} does not fit a texel tensor: the element count must be a \
                     multiple of 4 and at most {} rows of {WIDTH} texels \
                     (max_texture_dimension_2d); keep it in a buffer",
                    gpu.limits.max_texture_dimension_2d
                ),
            )
        })?;
        let (width, rows) = (t.width, t.texture.height());
        let mut padded = data.to_vec();
        padded.resize((width * rows * 4) as usize, 0.0);
        gpu.queue.write_texture(
            texel_origin(&t.texture, 0, width as usize),
            bytemuck::cast_slice(&padded),
            wgpu::TexelCopyBufferLayout {
                offset: 0,
                bytes_per_row: Some(width * 16),
                rows_per_image: None,
            },
            wgpu::Extent3d {
                width,
                height: rows,
                depth_or_array_layers: 1,
            },
        );
        Ok(t)
    }

    /// Whether a texel tensor can hold an f32 tensor of `shape` on this adapter.
    pub fn fits(gpu: &Gpu, shape: &[usize]) -> bool {
        geometry(gpu, shape).is_some()
    }

    pub fn shape(&self) -> &[usize] {
        &self.shape
    }

    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }

    pub fn view(&self) -> &wgpu::TextureView {
        &self.view
    }

    /// Record a copy of a buffer's first `numel` f32s (the buffer of an f32 tensor of this
    /// shape) into this tensor: whole rows at once, then the part of the last row.
    pub(crate) fn record_fill(&self, encoder: &mut wgpu::CommandEncoder, buffer: &wgpu::Buffer) {
        let texels = self.numel() / 4;
        let width = self.width as usize;
        let (full_rows, rest) = (texels / width, texels % width);
        let mut copy = |first_row: usize, cols: usize, rows: usize| {
            encoder.copy_buffer_to_texture(
                wgpu::TexelCopyBufferInfo {
                    buffer,
                    layout: wgpu::TexelCopyBufferLayout {
                        offset: (first_row * width * 16) as u64,
                        bytes_per_row: Some(self.width * 16),
                        rows_per_image: None,
                    },
                },
                texel_origin(&self.texture, first_row * width, width),
                wgpu::Extent3d {
                    width: cols as u32,
                    height: rows as u32,
                    depth_or_array_layers: 1,
                },
            );
        };
        if full_rows > 0 {
            copy(0, width, full_rows);
        }
        if rest > 0 {
            copy(full_rows, rest, 1);
        }
    }

    /// Record a copy of `count` vec4s from vec4 `src_at` of `src` to vec4 `dst_at` of `dst`
    /// (rows of a KV cache, say), as rectangles that follow each texture's rows.
    pub(crate) fn record_copy(
        encoder: &mut wgpu::CommandEncoder,
        src: &TexelTensor,
        src_at: usize,
        dst: &TexelTensor,
        dst_at: usize,
        count: usize,
    ) -> GpuResult<()> {
        let fits = |t: &TexelTensor, at: usize| at + count <= t.numel() / 4;
        guard(fits(src, src_at) && fits(dst, dst_at), "texel copy", || {
            format!("{count} vec4s from {src_at} of {src:?} to {dst_at} of {dst:?} do not fit")
        })?;
        let (ws, wd) = (src.width as usize, dst.width as usize);
        let (mut s, mut d, mut left) = (src_at, dst_at, count);
        while left > 0 {
            // Whole rows at once where both sides are row-aligned and alike, else the longest
            // run inside one row of each.
            let (width, rows) = if ws == wd && s % ws == 0 && d % wd == 0 && left >= ws {
                (ws, left / ws)
            } else {
                (left.min(ws - s % ws).min(wd - d % wd), 1)
            };
            encoder.copy_texture_to_texture(
                texel_origin(&src.texture, s, ws),
                texel_origin(&dst.texture, d, wd),
                wgpu::Extent3d {
                    width: width as u32,
                    height: rows as u32,
                    depth_or_array_layers: 1,
                },
            );
            let moved = width * rows;
            s += moved;
            d += moved;
            left -= moved;
        }
        Ok(())
    }

    /// The elements, read back through a buffer (tests and debugging).
    pub fn read_f32(&self, gpu: &Gpu) -> GpuResult<Vec<f32>> {
        let rows = self.texture.height();
        let bytes = rows as u64 * self.width as u64 * 16;
        const USAGE: wgpu::BufferUsages =
            wgpu::BufferUsages::COPY_DST.union(wgpu::BufferUsages::COPY_SRC);
        let staging = match gpu.reuse_buffer(bytes, USAGE) {
            Some(b) => b,
            None => gpu.new_buffer("texel tensor readback", bytes, USAGE, || {
                gpu.device.create_buffer(&wgpu::BufferDescriptor {
                    label: Some("texel readback"),
                    size: bytes,
                    usage: USAGE,
                    mapped_at_creation: false,
                })
            })?,
        };
        let mut encoder = gpu.device.create_command_encoder(&Default::default());
        encoder.copy_texture_to_buffer(
            texel_origin(&self.texture, 0, self.width as usize),
            wgpu::TexelCopyBufferInfo {
                buffer: &staging,
                layout: wgpu::TexelCopyBufferLayout {
                    offset: 0,
                    bytes_per_row: Some(self.width * 16),
                    rows_per_image: None,
                },
            },
            wgpu::Extent3d {
                width: self.width,
                height: rows,
                depth_or_array_layers: 1,
            },
        );
        gpu.submit([encoder.finish()]);
        let words = read_buffer_words(gpu, &staging, &format!("{self:?}"))?;
        let mut all: Vec<f32> = bytemuck::cast_slice(&words).to_vec();
        all.truncate(self.numel());
        Ok(all)
    }
}

fn texel_origin(
    texture: &wgpu::Texture,
    at: usize,
    width: usize,
) -> wgpu::TexelCopyTextureInfo<'_> {
    wgpu::TexelCopyTextureInfo {
        texture,
        mip_level: 0,
        origin: wgpu::Origin3d {
            x: (at % width) as u32,
            y: (at / width) as u32,
            z: 0,
        },
        aspect: wgpu::TextureAspect::All,
    }
}

/// Texture width and height for `shape`: whole texels, rows of WIDTH texels (narrower for a
/// tensor shorter than one row), within the adapter's 2D texture limit.
fn geometry(gpu: &Gpu, shape: &[usize]) -> Option<(u32, u32)> {
    let numel: usize = shape.iter().product();
    let max_dim = gpu.limits.max_texture_dimension_2d;
    if numel == 0 || !numel.is_multiple_of(4) || max_dim < WIDTH {
        return None;
    }
    let texels = (numel / 4) as u64;
    let width = if texels < WIDTH as u64 {
        (texels as u32).next_multiple_of(ROW_ALIGN_TEXELS)
    } else {
        WIDTH
    };
    let height = texels.div_ceil(width as u64);
    (height <= max_dim as u64).then_some((width, height as u32))
}

/// WGSL: `func(i: u32) -> vec4<f32>`, vec4 `i` of the texel tensor bound read-only at `binding`.
pub fn wgsl_load(binding: u32, name: &str, func: &str) -> String {
    format!(
        "@group(0) @binding({binding}) var {name}: texture_storage_2d<rgba32float, read>;\n\
         fn {func}(i: u32) -> vec4<f32> {{\n    \
         return textureLoad({name}, vec2<u32>(i & {}u, i >> {WIDTH_SHIFT}u));\n}}\n",
        WIDTH - 1
    )
}

/// WGSL: `func(i: u32, value: vec4<f32>)`, writing vec4 `i` of the texel tensor bound
/// write-only at `binding`.
pub fn wgsl_store(binding: u32, name: &str, func: &str) -> String {
    format!(
        "@group(0) @binding({binding}) var {name}: texture_storage_2d<rgba32float, write>;\n\
         fn {func}(i: u32, value: vec4<f32>) {{\n    \
         textureStore({name}, vec2<u32>(i & {}u, i >> {WIDTH_SHIFT}u), value);\n}}\n",
        WIDTH - 1
    )
}
