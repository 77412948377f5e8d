//! Image decoding and the input convention EfficientNet-Lite was trained with: centre crop of
//! 224/256 of the shorter side, bicubic (Catmull-Rom) resize to 224x224, (x - 127) / 128.
use std::path::Path;

use image::imageops::{self, FilterType};

use crate::model::error::{ModelError, ModelResult};
use crate::model::image_file::read_image;

/// Side of the square input the classifier was trained on.
pub const INPUT_SIZE: usize = 224;

/// Decode an image file (PNG or JPEG, guessed from its bytes) and preprocess it. Unreadable,
/// truncated or undecodable files are errors that name the file.
pub fn load_image(path: &Path) -> ModelResult<Vec<f32>> {
    let img = read_image(path, "image")?;
    preprocess(&img).map_err(|message| ModelError::Format {
        path: path.to_path_buf(),
        format: "image",
        message,
    })
}

/// Centre crop, resize and scale a decoded image to NHWC [224, 224, 3] f32 values.
pub fn preprocess(img: &image::DynamicImage) -> Result<Vec<f32>, String> {
    let rgb = img.to_rgb8();
    let (w, h) = rgb.dimensions();
    // 224/256 of the shorter side, integer-truncated (as the reference script does).
    let crop = (w.min(h) as u64 * INPUT_SIZE as u64 / 256) as u32;
    if crop == 0 {
        return Err(format!("{w}x{h} is too small to crop"));
    }
    let square = imageops::crop_imm(&rgb, (w - crop) / 2, (h - crop) / 2, crop, crop).to_image();
    let s = INPUT_SIZE as u32;
    // resize copies when the size already matches, as the reference skips resampling then.
    let resized = imageops::resize(&square, s, s, FilterType::CatmullRom);
    Ok(resized
        .as_raw()
        .iter()
        .map(|&v| (v as f32 - 127.0) / 128.0)
        .collect())
}
