//! `loss.png`: the loss per logged step as a line over a light grid (one horizontal line per
//! tenth of the range, one vertical per tenth of the steps). The figures themselves are in
//! log.csv; the picture is for seeing at a glance whether the loss falls.
use std::path::Path;

use image::{Rgb, RgbImage};

use crate::model::error::{ModelError, ModelResult};
use crate::nav::plot::line;

const WIDTH: u32 = 800;
const HEIGHT: u32 = 400;
const MARGIN: f64 = 30.0;

pub fn plot_loss(losses: &[f64], path: &Path) -> ModelResult<()> {
    let mut img = RgbImage::from_pixel(WIDTH, HEIGHT, Rgb([255, 255, 255]));
    let (w, h) = (WIDTH as f64 - 2.0 * MARGIN, HEIGHT as f64 - 2.0 * MARGIN);
    let grid = Rgb([225, 225, 225]);
    for i in 0..=10 {
        let f = i as f64 / 10.0;
        line(
            &mut img,
            (MARGIN, MARGIN + f * h),
            (MARGIN + w, MARGIN + f * h),
            1,
            grid,
        );
        line(
            &mut img,
            (MARGIN + f * w, MARGIN),
            (MARGIN + f * w, MARGIN + h),
            1,
            grid,
        );
    }
    let finite: Vec<f64> = losses.iter().copied().filter(|v| v.is_finite()).collect();
    if finite.len() >= 2 {
        let lo = finite
            .iter()
            .copied()
            .fold(f64::INFINITY, f64::min)
            .min(0.0);
        let hi = finite
            .iter()
            .copied()
            .fold(f64::NEG_INFINITY, f64::max)
            .max(lo + 1e-9);
        let at = |i: usize, v: f64| {
            (
                MARGIN + w * i as f64 / (finite.len() - 1) as f64,
                MARGIN + h * (1.0 - (v - lo) / (hi - lo)),
            )
        };
        for i in 1..finite.len() {
            line(
                &mut img,
                at(i - 1, finite[i - 1]),
                at(i, finite[i]),
                3,
                Rgb([31, 119, 180]),
            );
        }
    }
    let axis = Rgb([60, 60, 60]);
    line(
        &mut img,
        (MARGIN, MARGIN + h),
        (MARGIN + w, MARGIN + h),
        2,
        axis,
    );
    line(&mut img, (MARGIN, MARGIN), (MARGIN, MARGIN + h), 2, axis);
    img.save(path).map_err(|e| ModelError::Format {
        path: path.to_path_buf(),
        format: "PNG",
        message: e.to_string(),
    })
}
