//! Gnomonic views from equirectangular panoramas against an f64 reference of the same
//! projection written independently (a rotated 3-D ray instead of the kernel's heading sum),
//! on synthetic panoramas: smooth colours for the resampling, compass sectors for the
//! orientation (left/front/right, yaw, wrap across the seam), and the 2:1 check.
mod common;

use std::path::Path;

use common::*;
use navagent_gpu::gpu::kernels::panorama::{gnomonic_views, GnomonicOptions};
use navagent_gpu::gpu::Variant;
use navagent_gpu::model::panorama::{agent_views, Panorama, View};

/// Sample positions in f32 are off by ~1e-5 pixel for these sizes; times the steepest colour
/// slope (~6 levels per pixel) that is ~1e-4 levels of values ~128: relative ~1e-6.
const TOL: f64 = 2e-5;

/// A smooth, seamless synthetic panorama: colours are periodic in the column.
fn smooth_pano(h: usize) -> image::RgbImage {
    let w = 2 * h;
    image::RgbImage::from_fn(w as u32, h as u32, |x, y| {
        let lon = (x as f64 + 0.5) / w as f64 * std::f64::consts::TAU;
        let lat = (0.5 - (y as f64 + 0.5) / h as f64) * std::f64::consts::PI;
        let r = 127.5 + 127.0 * lon.sin();
        let g = 127.5 + 120.0 * (2.0 * lon).cos() * lat.cos();
        let b = 127.5 + 120.0 * (3.0 * lat).sin() * (lon + 1.0).cos();
        image::Rgb([r as u8, g as u8, b as u8])
    })
}

/// The reference: output pixel (row, col) of a view at `heading_rel_deg` (relative to the
/// panorama's centre column) as a unit ray in (east, up, north) world coordinates, then its
/// compass angles, then bilinear sampling of pixel centres with wrap / clamp.
fn reference(pano: &image::RgbImage, heading_rel_deg: f64, opts: &GnomonicOptions) -> Vec<f64> {
    let (w, h) = (pano.width() as i64, pano.height() as i64);
    let theta = heading_rel_deg.to_radians();
    let forward = [theta.sin(), 0.0, theta.cos()];
    let right = [theta.cos(), 0.0, -theta.sin()];
    let tw = (opts.fov_deg.to_radians() / 2.0).tan();
    let th = tw * opts.out_h as f64 / opts.out_w as f64;
    let px = |x: i64, y: i64, c: usize| -> f64 {
        let xi = x.rem_euclid(w);
        let yi = y.clamp(0, h - 1);
        pano.get_pixel(xi as u32, yi as u32)[c] as f64
    };
    let mut out = Vec::new();
    for row in 0..opts.out_h {
        for col in 0..opts.out_w {
            let xc = (2.0 * (col as f64 + 0.5) / opts.out_w as f64 - 1.0) * tw;
            let yc = (1.0 - 2.0 * (row as f64 + 0.5) / opts.out_h as f64) * th;
            let ray: Vec<f64> = (0..3)
                .map(|k| forward[k] + xc * right[k] + if k == 1 { yc } else { 0.0 })
                .collect();
            let compass = ray[0].atan2(ray[2]); // clockwise from the centre column
            let pitch = ray[1].atan2(ray[0].hypot(ray[2]));
            // Column i's centre faces (i + 0.5) / w * 360 - 180 degrees.
            let u = (compass.to_degrees() + 180.0) / 360.0 * w as f64 - 0.5;
            let t = (90.0 - pitch.to_degrees()) / 180.0 * h as f64 - 0.5;
            let (x0, y0) = (u.floor() as i64, t.floor() as i64);
            let (fx, fy) = (u - u.floor(), t - t.floor());
            for c in 0..3 {
                let top = px(x0, y0, c) * (1.0 - fx) + px(x0 + 1, y0, c) * fx;
                let bottom = px(x0, y0 + 1, c) * (1.0 - fx) + px(x0 + 1, y0 + 1, c) * fx;
                out.push(top * (1.0 - fy) + bottom * fy);
            }
        }
    }
    out
}

#[test]
fn views_match_the_f64_projection() {
    let gpu = gpu_with(Variant::Register);
    for (h, out_w, out_h) in [(75, 48, 48), (128, 61, 37)] {
        let img = smooth_pano(h);
        let pano =
            Panorama::from_rgb("synthetic", Path::new("synthetic.jpg"), img.clone()).unwrap();
        let t = pano.upload(&gpu).unwrap();
        // Includes the seam (+-180) and headings outside [-180, 180).
        let headings = [0.0, 37.5, -100.0, 180.0, 179.0, -181.0, 725.0];
        let opts = GnomonicOptions {
            out_w,
            out_h,
            fov_deg: 60.0,
            scale: 255.0,
            offset: 0.0,
        };
        let out = gpu
            .record(|rec| gnomonic_views(rec, &t, &headings, opts))
            .unwrap();
        assert_eq!(out.shape(), &[headings.len(), out_h, out_w, 3]);
        let got = out.read_f32(&gpu).unwrap();
        let per_view = out_h * out_w * 3;
        for (v, &hd) in headings.iter().enumerate() {
            let want = reference(&img, hd, &opts);
            let label = format!("pano {}x{h} view {out_w}x{out_h} heading {hd}", 2 * h);
            assert_close(&label, &got[v * per_view..(v + 1) * per_view], &want, TOL);
        }
    }
}

/// Compass sectors of 60 degrees, each its own colour, in a panorama whose centre column
/// faces `yaw`: the left/front/right view centres must land in the sectors of heading - 60,
/// heading and heading + 60.
#[test]
fn left_front_right_follow_heading_and_yaw() {
    let gpu = gpu_with(Variant::Register);
    let colours = [
        [255u8, 0, 0],
        [0, 255, 0],
        [0, 0, 255],
        [255, 255, 0],
        [0, 255, 255],
        [255, 0, 255],
    ];
    let h = 90usize;
    for yaw in [0.0f64, 200.0, 313.0] {
        let img = image::RgbImage::from_fn(2 * h as u32, h as u32, |x, _| {
            let compass =
                (yaw + (x as f64 + 0.5) / (2 * h) as f64 * 360.0 - 180.0).rem_euclid(360.0);
            image::Rgb(colours[(compass / 60.0) as usize % 6])
        });
        let pano = Panorama::from_rgb("sectors", Path::new("sectors.jpg"), img).unwrap();
        let t = pano.upload(&gpu).unwrap();
        for sector in 0..6 {
            let heading = 30.0 + 60.0 * sector as f64; // mid-sector
            let opts = GnomonicOptions {
                out_w: 9,
                out_h: 9,
                ..Default::default()
            };
            let out = gpu
                .record(|rec| agent_views(rec, &t, heading, yaw, opts))
                .unwrap();
            let got = out.read_f32(&gpu).unwrap();
            for (v, view) in View::ALL.iter().enumerate() {
                let centre = &got[(v * 81 + 4 * 9 + 4) * 3..][..3];
                let want = colours
                    [(sector as i64 + (view.offset_deg() / 60.0) as i64).rem_euclid(6) as usize];
                let want: Vec<f32> = want.iter().map(|&c| c as f32).collect();
                assert!(
                    centre.iter().zip(&want).all(|(g, w)| (g - w).abs() < 1e-3),
                    "yaw {yaw} heading {heading}: {} view centre is {centre:?}, want {want:?}",
                    view.name()
                );
            }
        }
    }
}

#[test]
fn non_2_to_1_panoramas_are_refused_by_name() {
    let err = Panorama::from_rgb(
        "abc",
        Path::new("/data/abc.jpg"),
        image::RgbImage::new(300, 200),
    )
    .err()
    .unwrap()
    .to_string();
    assert!(
        err.contains("/data/abc.jpg") && err.contains("300x200") && err.contains("2:1"),
        "{err}"
    );
    let dir = std::env::temp_dir().join(format!("navagent-pano-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    image::RgbImage::new(64, 64)
        .save(dir.join("square.jpg"))
        .unwrap();
    let err = Panorama::load(&dir, "square").err().unwrap().to_string();
    assert!(
        err.contains("square.jpg") && err.contains("not 2:1"),
        "{err}"
    );
    let err = Panorama::load(&dir, "missing-panoid")
        .err()
        .unwrap()
        .to_string();
    assert!(
        err.contains("missing-panoid.jpg") && err.contains("cannot open"),
        "{err}"
    );
    image::RgbImage::new(64, 32)
        .save(dir.join("good.jpg"))
        .unwrap();
    let p = Panorama::load(&dir, "good").unwrap();
    assert_eq!((p.width, p.height, p.panoid.as_str()), (64, 32, "good"));
}

/// A panorama larger than one storage binding is refused naming its file and the size that
/// fits (issue 18, item 5: the error named only "input u32 [h, w]" and the adapter).
#[test]
fn a_panorama_over_the_binding_limit_names_the_file() {
    let gpu = gpu_with(Variant::Register);
    let limit = gpu.max_binding_bytes();
    if limit > (1 << 28) {
        eprintln!(
            "skipped: this adapter binds {limit} bytes, too many to build a panorama over it"
        );
        return;
    }
    // 4 bytes a pixel, 2:1: the smallest height whose panorama passes the limit.
    let h = ((limit / 8) as f64).sqrt() as u32 + 2;
    let path = Path::new("/data/panoramas/huge.jpg");
    let pano = Panorama::from_rgb("huge", path, image::RgbImage::new(2 * h, h)).unwrap();
    let Err(err) = pano.upload(&gpu) else {
        panic!("over the binding limit")
    };
    let err = err.to_string();
    assert!(err.contains("/data/panoramas/huge.jpg"), "{err}");
    assert!(err.contains(&format!("{}x{h}", 2 * h)), "{err}");
    assert!(err.contains("downscale"), "says what fits: {err}");
}
