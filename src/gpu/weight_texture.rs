//! Read-only texture copies of weight tensors. lavapipe runs a storage-buffer load as a loop
//! over the 8 SIMD lanes (one scalar load and a bounds check each) but a texel fetch as one
//! vector gather, so kernels that stream weights (qmatmul) read them from a texture there.
//! The copy is bound as a read-only *storage* texture (`texture_storage_2d<rgba32uint, read>`,
//! core WebGPU for this format), not a sampled one: lavapipe's sampled fetch is an out-of-line
//! call that also looks up the mip level per lane, and the image load costs 1.2x less CPU in a
//! 576x3072 Q4_1 GEMV and half the time in the 576x49152 Q8_0 LM head.
//!
//! The buffer's bytes are laid out unchanged, 16 per rgba32uint texel, in rows of
//! `1 << WIDTH_SHIFT` texels: the vec4<u32> at index `i` of the buffer is texel
//! `(i & (width - 1), i >> WIDTH_SHIFT)`, so a kernel swaps `w[i]` for [`WGSL_LOAD`]'s `wload(i)`.
use std::sync::Arc;

use super::device::Gpu;
use super::error::GpuResult;

/// log2 of the texture width in texels: 4096 texels, 64 KiB a row (the 256-byte row pitch
/// a buffer-to-texture copy needs), so 16384 rows hold 1 GiB.
pub const WIDTH_SHIFT: u32 = 12;
const WIDTH: u32 = 1 << WIDTH_SHIFT;
const TEXEL_BYTES: u64 = 16;

/// WGSL for a kernel whose weights are bound at `binding` as a texture: `wload(i)`.
pub fn wgsl_texture_load(binding: u32, name: &str) -> String {
    wgsl_texture_fn(binding, name, "wload")
}

/// The same `wload(i)` over a storage buffer of vec4<u32>.
pub fn wgsl_buffer_load(binding: u32, name: &str) -> String {
    wgsl_buffer_fn(binding, name, "wload")
}

/// `func(i: u32) -> vec4<u32>`: vec4 `i` of the texture copy bound at `binding`.
pub fn wgsl_texture_fn(binding: u32, name: &str, func: &str) -> String {
    format!(
        "@group(0) @binding({binding}) var {name}_tex: texture_storage_2d<rgba32uint, read>;\n\
         fn {func}(i: u32) -> vec4<u32> {{\n    \
         return textureLoad({name}_tex, vec2<u32>(i & {}u, i >> {WIDTH_SHIFT}u));\n}}",
        WIDTH - 1
    )
}

/// `func(i: u32) -> vec4<u32>` over the storage buffer bound at `binding`.
pub fn wgsl_buffer_fn(binding: u32, name: &str, func: &str) -> String {
    format!(
        "@group(0) @binding({binding}) var<storage, read> {name}: array<vec4<u32>>;\n\
         fn {func}(i: u32) -> vec4<u32> {{\n    return {name}[i];\n}}"
    )
}

/// A weight's texture copy.
pub struct WeightTexture {
    texture: wgpu::Texture,
    pub(crate) view: wgpu::TextureView,
    bytes: u64,
}

impl WeightTexture {
    /// Copy `buffer` (`bytes` long) into a new texture; None when its size is not whole
    /// texels or the adapter's texture limit cannot hold it (the caller keeps reading the buffer).
    pub(crate) fn copy_of(gpu: &Gpu, buffer: &wgpu::Buffer, bytes: u64) -> Option<Arc<Self>> {
        let mut encoder = gpu.device.create_command_encoder(&Default::default());
        let (texture, view) =
            record_texture_copy(gpu, &mut encoder, buffer, bytes, "weight texture")?;
        gpu.submit([encoder.finish()]);
        Some(Arc::new(Self {
            texture,
            view,
            bytes,
        }))
    }

    /// Record a copy of the buffer (written since) into this texture again.
    pub(crate) fn record_refresh(&self, encoder: &mut wgpu::CommandEncoder, buffer: &wgpu::Buffer) {
        record_copy_into(encoder, buffer, &self.texture, self.bytes / TEXEL_BYTES);
    }
}

/// Record into `encoder` a copy of `buffer`'s first `bytes` into a new rgba32uint texture in
/// the `wload` layout. None when `bytes` is not whole texels or the adapter's texture limit
/// cannot hold it: the caller then reads the buffer.
pub(crate) fn record_texture_copy(
    gpu: &Gpu,
    encoder: &mut wgpu::CommandEncoder,
    buffer: &wgpu::Buffer,
    bytes: u64,
    label: &str,
) -> Option<(wgpu::Texture, wgpu::TextureView)> {
    let max_dim = gpu.limits.max_texture_dimension_2d;
    let texels = bytes / TEXEL_BYTES;
    if bytes == 0 || !bytes.is_multiple_of(TEXEL_BYTES) || max_dim < WIDTH {
        return None;
    }
    let full_rows = texels / WIDTH as u64;
    let rest = (texels % WIDTH as u64) as u32;
    let height = full_rows + (rest > 0) as u64;
    if height > max_dim as u64 {
        return None;
    }
    // A copy within one row is as wide as the data, so small tensors make small textures.
    let width = if full_rows == 0 { rest } else { WIDTH };
    let texture = texture_2d(
        gpu,
        label,
        [width, height as u32],
        wgpu::TextureFormat::Rgba32Uint,
        wgpu::TextureUsages::COPY_DST | wgpu::TextureUsages::STORAGE_BINDING,
    )
    // Out of memory: the weight stays readable from its buffer.
    .ok()?;
    record_copy_into(encoder, buffer, &texture, texels);
    let view = texture.create_view(&Default::default());
    Some((texture, view))
}

/// The buffer's first `texels` vec4s into `texture`, in the `wload` layout.
fn record_copy_into(
    encoder: &mut wgpu::CommandEncoder,
    buffer: &wgpu::Buffer,
    texture: &wgpu::Texture,
    texels: u64,
) {
    let full_rows = texels / WIDTH as u64;
    let rest = (texels % WIDTH as u64) as u32;
    let mut copy = |first_row: u32, width: u32, rows: u32| {
        encoder.copy_buffer_to_texture(
            wgpu::TexelCopyBufferInfo {
                buffer,
                layout: wgpu::TexelCopyBufferLayout {
                    offset: first_row as u64 * WIDTH as u64 * TEXEL_BYTES,
                    bytes_per_row: Some(WIDTH * TEXEL_BYTES as u32),
                    rows_per_image: None,
                },
            },
            wgpu::TexelCopyTextureInfo {
                texture,
                mip_level: 0,
                origin: wgpu::Origin3d {
                    x: 0,
                    y: first_row,
                    z: 0,
                },
                aspect: wgpu::TextureAspect::All,
            },
            wgpu::Extent3d {
                width,
                height: rows,
                depth_or_array_layers: 1,
            },
        );
    };
    if full_rows > 0 {
        copy(0, WIDTH, full_rows as u32);
    }
    if rest > 0 {
        copy(full_rows as u32, rest, 1);
    }
}

/// A plain 2D texture (one mip level, one sample) of `size` texels; a failed allocation is
/// an error (see `Gpu::allocate`).
pub(crate) fn texture_2d(
    gpu: &Gpu,
    label: &str,
    size: [u32; 2],
    format: wgpu::TextureFormat,
    usage: wgpu::TextureUsages,
) -> GpuResult<wgpu::Texture> {
    let bytes = size[0] as u64 * size[1] as u64 * format.block_copy_size(None).unwrap_or(16) as u64;
    let what = format!("texture {label} {}x{} {format:?}", size[0], size[1]);
    gpu.pool.note_texture_created(bytes);
    gpu.allocate(&what, bytes, || {
        gpu.device.create_texture(&wgpu::TextureDescriptor {
            label: Some(label),
            size: wgpu::Extent3d {
                width: size[0],
                height: size[1],
                depth_or_array_layers: 1,
            },
            mip_level_count: 1,
            sample_count: 1,
            dimension: wgpu::TextureDimension::D2,
            format,
            usage,
            view_formats: &[],
        })
    })
}
