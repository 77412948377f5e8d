//! Bad image input for the image encoder: a missing file, a truncated PNG and bytes that are
//! no image are errors that name the file, never a panic. Needs no weights.
use std::path::PathBuf;

use navagent_gpu::model::efficientnet::{load_image, preprocess, INPUT_SIZE};

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("navagent-efficientnet-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

fn png_bytes(w: u32, h: u32) -> Vec<u8> {
    let img = image::RgbImage::from_fn(w, h, |x, y| {
        image::Rgb([(x * 7) as u8, (y * 5) as u8, ((x ^ y) * 3) as u8])
    });
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png).unwrap();
    out.into_inner()
}

#[test]
fn missing_file_is_named() {
    let path = scratch("no-such-photo.png");
    let err = load_image(&path).unwrap_err().to_string();
    assert!(
        err.contains("no-such-photo.png") && err.contains("cannot open"),
        "{err}"
    );
}

#[test]
fn truncated_png_is_named() {
    let bytes = png_bytes(300, 260);
    let path = scratch("truncated.png");
    std::fs::write(&path, &bytes[..bytes.len() / 2]).unwrap();
    let err = load_image(&path).unwrap_err().to_string();
    assert!(
        err.contains("truncated.png") && err.contains("cannot decode"),
        "{err}"
    );
}

#[test]
fn non_image_bytes_are_named() {
    let path = scratch("notes.jpg");
    std::fs::write(&path, b"this is a text file, not a photograph\n").unwrap();
    let err = load_image(&path).unwrap_err().to_string();
    assert!(err.contains("notes.jpg") && err.contains("image"), "{err}");
}

#[test]
fn a_good_png_preprocesses_to_the_input_convention() {
    let path = scratch("good.png");
    std::fs::write(&path, png_bytes(256, 300)).unwrap();
    let x = load_image(&path).unwrap();
    assert_eq!(x.len(), INPUT_SIZE * INPUT_SIZE * 3);
    // 256 wide: crop 224 exactly, no resampling, so pixel (0, 0) of the crop is source pixel
    // (16, 38) and its red channel 16*7 = 112 maps to (112 - 127) / 128.
    assert_eq!(x[0], (112.0 - 127.0) / 128.0);
    assert!(x.iter().all(|v| (-127.0 / 128.0..=1.0).contains(v)));
    let tiny = image::DynamicImage::ImageRgb8(image::RgbImage::new(1, 1));
    assert!(preprocess(&tiny).unwrap_err().contains("too small"));
}

fn jpeg_bytes(w: u32, h: u32) -> Vec<u8> {
    let img = image::RgbImage::from_fn(w, h, |x, y| {
        image::Rgb([(x * 7) as u8, (y * 5) as u8, ((x ^ y) * 3) as u8])
    });
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Jpeg).unwrap();
    out.into_inner()
}

/// The JPEG decoder fills a missing second half with grey and says nothing, so `classify`
/// printed a top-5 for half a photo (issue 18, item 5); `recognize` refused the same file.
#[test]
fn a_jpeg_cut_in_half_is_refused_naming_the_file() {
    let bytes = jpeg_bytes(320, 240);
    let path = scratch("half.jpg");
    std::fs::write(&path, &bytes[..bytes.len() / 2]).unwrap();
    // Not expect_err: it would print the 150k decoded values.
    let Err(err) = load_image(&path) else {
        panic!("half a JPEG is no photo")
    };
    let err = err.to_string();
    assert!(
        err.contains("half.jpg") && err.contains("truncated JPEG"),
        "{err}"
    );
    let whole = scratch("whole.jpg");
    std::fs::write(&whole, &bytes).unwrap();
    assert_eq!(
        load_image(&whole).unwrap().len(),
        INPUT_SIZE * INPUT_SIZE * 3
    );
}

#[test]
fn a_panorama_jpeg_cut_in_half_is_refused_naming_the_file() {
    let bytes = jpeg_bytes(512, 256);
    let dir = scratch("panoramas");
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join("cut.jpg"), &bytes[..bytes.len() / 2]).unwrap();
    let err = navagent_gpu::model::panorama::Panorama::load(&dir, "cut")
        .err()
        .expect("half a panorama is no panorama")
        .to_string();
    assert!(
        err.contains("cut.jpg") && err.contains("truncated JPEG"),
        "{err}"
    );
}
