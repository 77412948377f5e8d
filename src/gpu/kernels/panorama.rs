//! Launcher for shaders/panorama.wgsl: perspective (gnomonic) views cut from an
//! equirectangular panorama, bilinear with horizontal wrap, written NHWC so the views are
//! directly a batch for the image encoder.
use super::u32_of;
use crate::gpu::error::{guard, GpuResult};
use crate::gpu::{grid_1d, DType, Defines, EntryPoint, KernelSpec, Recorder, Slot, Tensor};

const SOURCE: &str = include_str!("../../../shaders/panorama.wgsl");
const KERNEL: &str = "panorama";

const GNOMONIC: EntryPoint = EntryPoint::new(
    "gnomonic",
    &[
        Slot::read("pano"),
        Slot::read("headings"),
        Slot::read_write("out"),
    ],
);
/// Every entry point this launcher dispatches, for the WGSL variants test.
#[cfg(test)]
pub(super) const ENTRY_POINTS: &[EntryPoint] = &[GNOMONIC];

#[derive(Clone, Copy, Debug)]
pub struct GnomonicOptions {
    pub out_w: usize,
    pub out_h: usize,
    /// Horizontal field of view in degrees (the vertical one follows from out_h / out_w).
    pub fov_deg: f64,
    /// Output = scale * (channel / 255) + offset: (255, 0) gives 0..255 values,
    /// (255/128, -127/128) the EfficientNet-Lite input scaling.
    pub scale: f32,
    pub offset: f32,
}

impl Default for GnomonicOptions {
    fn default() -> Self {
        Self {
            out_w: 224,
            out_h: 224,
            fov_deg: 60.0,
            scale: 255.0,
            offset: 0.0,
        }
    }
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct GnomonicParams {
    pano_w: u32,
    pano_h: u32,
    out_w: u32,
    out_h: u32,
    views: u32,
    _pad: [u32; 3],
    tan_half_w: f32,
    tan_half_h: f32,
    scale: f32,
    offset: f32,
}

/// Pack RGB8 pixels (row-major [h, w, 3]) as one u32 per pixel, R in the low byte, for
/// [`gnomonic_views`].
pub fn pack_rgb8(rgb: &[u8]) -> Vec<u32> {
    rgb.chunks_exact(3)
        .map(|p| p[0] as u32 | (p[1] as u32) << 8 | (p[2] as u32) << 16 | 0xff00_0000)
        .collect()
}

/// Views of `pano` (u32 [h, w], packed by [`pack_rgb8`]) looking level at each heading of
/// `headings_deg`, in degrees clockwise *relative to the panorama's centre column* (the agent's
/// heading minus the panorama's yaw). Returns f32 [views, out_h, out_w, 3].
#[track_caller]
pub fn gnomonic_views(
    rec: &mut Recorder,
    pano: &Tensor,
    headings_deg: &[f64],
    opts: GnomonicOptions,
) -> GpuResult<Tensor> {
    guard(
        pano.dtype() == DType::U32 && pano.rank() == 2,
        KERNEL,
        || format!("panorama must be u32 [h, w] packed RGBA8, got {pano:?}"),
    )?;
    guard(!headings_deg.is_empty(), KERNEL, || {
        "no view headings given".into()
    })?;
    guard(
        opts.fov_deg > 0.0 && opts.fov_deg < 180.0 && opts.out_w > 0 && opts.out_h > 0,
        KERNEL,
        || format!("a view needs 0 < fov < 180 degrees and a non-empty size, got {opts:?}"),
    )?;
    let (h, w) = (pano.dim(0), pano.dim(1));
    let views = headings_deg.len();
    let gpu = rec.gpu();
    let out = Tensor::empty(gpu, &[views, opts.out_h, opts.out_w, 3], DType::F32)?;
    u32_of(out.numel(), KERNEL, "views*out_h*out_w*3")?;
    // Reduce on the host in f64 to (-180, 180] so the shader's f32 angles stay small.
    let rad: Vec<f32> = headings_deg
        .iter()
        .map(|d| {
            let r = d.rem_euclid(360.0);
            (if r > 180.0 { r - 360.0 } else { r }).to_radians() as f32
        })
        .collect();
    let headings = Tensor::from_f32(gpu, &[views], &rad)?;
    let tan_half_w = (opts.fov_deg.to_radians() / 2.0).tan();
    let params = GnomonicParams {
        pano_w: u32_of(w, KERNEL, "panorama width")?,
        pano_h: u32_of(h, KERNEL, "panorama height")?,
        out_w: opts.out_w as u32,
        out_h: opts.out_h as u32,
        views: views as u32,
        _pad: [0; 3],
        tan_half_w: tan_half_w as f32,
        tan_half_h: (tan_half_w * opts.out_h as f64 / opts.out_w as f64) as f32,
        scale: opts.scale,
        offset: opts.offset,
    };
    let spec = KernelSpec {
        family: KERNEL,
        source: SOURCE,
        entry: GNOMONIC.name,
        defines: Defines::Given(&[]),
        bindings: GNOMONIC.bindings,
    };
    let groups = grid_1d(gpu, (views * opts.out_h * opts.out_w).div_ceil(64) as u32);
    rec.dispatch(&spec, &params, &[pano, &headings, &out], groups)?;
    Ok(out)
}
