//! NavAgent's visual recognizer for landmarks (paper, eqs. 4–10): is the phrase l_n visible in
//! the left, front or right view, and the verbalizer that turns scores above τ into prompt text.
//!
//! - [`fusion`]: the GLIP-style deep-fusion module (regions × phrase tokens, R rounds of
//!   bidirectional cross-attention and transformer layers, max-over-regions score). Its weights
//!   are not trained yet (the paper fine-tunes GLIP-T on NavAgent-Landmark2K, which is not
//!   public): it runs with whatever weights a user has.
//! - [`zero_shot`]: what the agent uses until then: EfficientNet-Lite0's ImageNet classifier on
//!   each view and its crops, matched to the phrase through MiniLM similarities to the class
//!   names. See [`ZERO_SHOT_README`] for what it can and cannot recognise.
use std::path::Path;

use image::imageops::{self, FilterType};

use crate::model::efficientnet::INPUT_SIZE;
use crate::model::error::ModelResult;
pub use crate::model::image_file::check_jpeg_complete;
use crate::model::image_file::read_image;
use crate::model::panorama::View;

pub mod fusion;
pub mod zero_shot;

pub use fusion::{FusionConfig, FusionHostWeights, FusionOutput, GlipFusion};
pub use zero_shot::{Calibration, PhraseWeights, ZeroShotScorer};

/// Score a landmark must pass to be verbalized (paper, section Experiments: τ = 0.8, swept
/// 0.6–0.9).
pub const TAU_DEFAULT: f32 = 0.8;

/// The paper's verbalizer template: "There is [l_n] on your [d_i]".
pub fn verbalize(landmark: &str, view: View) -> String {
    format!("There is {} on your {}.", landmark.trim(), view.name())
}

/// For each landmark (in order) whose best view scores above `tau`, the verbalized line for
/// that view. `scores[l][v]` is landmark l's score in `views[v]`; ties go to the first view.
pub fn verbalize_scores(
    landmarks: &[&str],
    views: &[View],
    scores: &[Vec<f32>],
    tau: f32,
) -> Vec<String> {
    landmarks
        .iter()
        .zip(scores)
        .filter_map(|(l, s)| {
            let (v, best) =
                s.iter().enumerate().fold(
                    (0, f32::NEG_INFINITY),
                    |b, (i, &x)| if x > b.1 { (i, x) } else { b },
                );
            (best > tau).then(|| verbalize(l, views[v]))
        })
        .collect()
}

/// Side of the square crops [`image_regions`] takes, as a fraction of the shorter side.
pub const CROP_FRACTION: f64 = 2.0 / 3.0;

/// The regions of a photo the zero-shot scorer classifies, each preprocessed for
/// EfficientNet-Lite0 ([224, 224, 3], (x − 127)/128): region 0 is the whole frame resized
/// (bicubic, aspect not kept: a panorama view is square and whole too), region 1 the
/// classifier's own input (centre crop of 224/256 of the shorter side), then a 3x3 grid of
/// overlapping squares of [`CROP_FRACTION`] of the shorter side (left to right, top to
/// bottom), so an object away from the centre or small in the frame fills a crop.
/// (On bus.jpg, 810x1080, the whole frame gives the bus classes 0.925, the centre crop 0.69:
/// the crop cuts the bus's ends.)
pub fn image_regions(img: &image::DynamicImage) -> Result<Vec<Vec<f32>>, String> {
    let rgb = img.to_rgb8();
    let (w, h) = rgb.dimensions();
    let s = INPUT_SIZE as u32;
    let scaled = |im: &image::RgbImage| -> Vec<f32> {
        imageops::resize(im, s, s, FilterType::CatmullRom)
            .as_raw()
            .iter()
            .map(|&v| (v as f32 - 127.0) / 128.0)
            .collect()
    };
    if w == 0 || h == 0 {
        return Err(format!("{w}x{h} is empty"));
    }
    let mut regions = vec![scaled(&rgb), crate::model::efficientnet::preprocess(img)?];
    let side = (w.min(h) as f64 * CROP_FRACTION) as u32;
    if side == 0 {
        return Err(format!("{w}x{h} is too small to crop"));
    }
    for gy in 0..3u32 {
        for gx in 0..3u32 {
            let x = (w - side) * gx / 2;
            let y = (h - side) * gy / 2;
            regions.push(scaled(
                &imageops::crop_imm(&rgb, x, y, side, side).to_image(),
            ));
        }
    }
    Ok(regions)
}

/// Decode a photo (JPEG or PNG, guessed from its bytes). Errors name the file: unreadable,
/// undecodable, or a JPEG without its end-of-image marker (the `image` crate decodes a
/// truncated JPEG without complaint, filling the missing rows with grey, which would be
/// scored as if it were the photo).
pub fn load_photo(path: &Path) -> ModelResult<image::DynamicImage> {
    read_image(path, "image")
}

/// README text: what the zero-shot scorer can and cannot recognise.
pub const ZERO_SHOT_README: &str = include_str!("ZERO_SHOT.md");
