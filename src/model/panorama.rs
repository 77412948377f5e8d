//! Touchdown panoramas (`<panoid>.jpg`, equirectangular, 2:1) and the three 60-degree
//! perspective views the agent sees: left, front and right of its heading.
//!
//! Orientation: the panorama's centre column faces its yaw (`pano_yaw_angle` in Touchdown's
//! nodes.txt, degrees clockwise from north), columns to the right face further clockwise
//! (Touchdown's own slicing rolls the image by `(yaw - heading) / 360` of its width).
use std::path::{Path, PathBuf};

use crate::gpu::kernels::panorama::{gnomonic_views, pack_rgb8, GnomonicOptions};
use crate::gpu::{Gpu, GpuError, Recorder, Tensor};
use crate::model::error::{ModelError, ModelResult};
use crate::model::image_file::read_image;

/// Horizontal field of view of each view (the NavAgent paper: three 60-degree views).
pub const VIEW_FOV_DEG: f64 = 60.0;

/// The agent's three views, in output order.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum View {
    Left,
    Front,
    Right,
}

impl View {
    pub const ALL: [View; 3] = [View::Left, View::Front, View::Right];

    /// Heading of the view's centre relative to the agent's heading, degrees clockwise.
    pub fn offset_deg(self) -> f64 {
        match self {
            View::Left => -VIEW_FOV_DEG,
            View::Front => 0.0,
            View::Right => VIEW_FOV_DEG,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            View::Left => "left",
            View::Front => "front",
            View::Right => "right",
        }
    }
}

/// A decoded panorama, pixels packed for the gnomonic kernel.
pub struct Panorama {
    pub panoid: String,
    /// The file it came from (names it in errors).
    pub path: PathBuf,
    pub width: usize,
    pub height: usize,
    packed: Vec<u32>,
}

impl Panorama {
    /// Load `<dir>/<panoid>.jpg`. A missing, unreadable or non-2:1 file is an error naming it.
    pub fn load(dir: &Path, panoid: &str) -> ModelResult<Panorama> {
        let path = dir.join(format!("{panoid}.jpg"));
        let img = read_image(&path, "equirectangular panorama")?;
        Self::from_rgb(panoid, &path, img.to_rgb8())
    }

    /// Wrap decoded pixels; `path` only names the source in errors.
    pub fn from_rgb(panoid: &str, path: &Path, rgb: image::RgbImage) -> ModelResult<Panorama> {
        let (w, h) = (rgb.width() as usize, rgb.height() as usize);
        if h == 0 || w != 2 * h {
            return Err(ModelError::Format {
                path: PathBuf::from(path),
                format: "equirectangular panorama",
                message: format!(
                    "{w}x{h} is not 2:1 (an equirectangular panorama spans 360 x 180 degrees)"
                ),
            });
        }
        Ok(Panorama {
            panoid: panoid.to_string(),
            path: PathBuf::from(path),
            width: w,
            height: h,
            packed: pack_rgb8(rgb.as_raw()),
        })
    }

    /// To the device as one u32 per pixel; a panorama over the adapter's binding limit is an
    /// error naming its file and the largest 2:1 size that fits.
    pub fn upload(&self, gpu: &Gpu) -> ModelResult<Tensor> {
        Tensor::from_u32(gpu, &[self.height, self.width], &self.packed).map_err(|e| match e {
            GpuError::TensorTooLarge {
                bytes,
                limit,
                adapter,
                ..
            } => {
                // 4 bytes a pixel, width = 2 * height.
                let fit_h = ((limit / 8) as f64).sqrt() as u64;
                ModelError::Format {
                    path: self.path.clone(),
                    format: "equirectangular panorama",
                    message: format!(
                        "{}x{} needs {bytes} bytes on the device but {adapter:?} binds at most \
                         {limit} (max_storage_buffer_binding_size); downscale it to {}x{fit_h} \
                         or less",
                        self.width,
                        self.height,
                        2 * fit_h
                    ),
                }
            }
            other => other.into(),
        })
    }
}

/// Record the left, front and right views of an uploaded panorama for an agent at
/// `heading_deg` (clockwise from north) in a panorama of yaw `pano_yaw_deg`:
/// f32 [3, size, size, 3], scaled as `opts` says (default: 0..255).
pub fn agent_views(
    rec: &mut Recorder,
    pano: &Tensor,
    heading_deg: f64,
    pano_yaw_deg: f64,
    opts: GnomonicOptions,
) -> Result<Tensor, GpuError> {
    let headings: Vec<f64> = View::ALL
        .iter()
        .map(|v| heading_deg + v.offset_deg() - pano_yaw_deg)
        .collect();
    gnomonic_views(
        rec,
        pano,
        &headings,
        GnomonicOptions {
            fov_deg: VIEW_FOV_DEG,
            ..opts
        },
    )
}

/// Options that make [`agent_views`] produce EfficientNet-Lite0 input directly: 224x224,
/// (x - 127) / 128.
pub fn encoder_view_options() -> GnomonicOptions {
    GnomonicOptions {
        out_w: 224,
        out_h: 224,
        fov_deg: VIEW_FOV_DEG,
        scale: 255.0 / 128.0,
        offset: -127.0 / 128.0,
    }
}
