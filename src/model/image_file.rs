//! Reading an image file (PNG or JPEG, guessed from its bytes) with errors that name it. The
//! JPEG decoder fills a missing tail with grey without a word, so a JPEG must also end with
//! its end-of-image marker: a photo cut in half is refused, not classified.
use std::path::Path;

use crate::model::error::{ModelError, ModelResult};

/// A JPEG (starting FF D8) must end with the end-of-image marker FF D9 (trailing zero
/// padding allowed); other formats pass (their decoders report truncation themselves).
pub fn check_jpeg_complete(bytes: &[u8]) -> Result<(), String> {
    if bytes.starts_with(&[0xFF, 0xD8]) {
        let end = bytes.iter().rposition(|&b| b != 0).map_or(0, |i| i + 1);
        if end < 4 || bytes[end - 2..end] != [0xFF, 0xD9] {
            return Err(format!(
                "truncated JPEG: {} bytes and no end-of-image marker (FF D9); download it again",
                bytes.len()
            ));
        }
    }
    Ok(())
}

/// Decode `path`; `format` names what it should be in errors ("image", "equirectangular
/// panorama").
pub fn read_image(path: &Path, format: &'static str) -> ModelResult<image::DynamicImage> {
    let fail = |message: String| ModelError::Format {
        path: path.to_path_buf(),
        format,
        message,
    };
    let bytes = std::fs::read(path).map_err(|e| fail(format!("cannot open: {e}")))?;
    check_jpeg_complete(&bytes).map_err(fail)?;
    image::load_from_memory(&bytes)
        .map_err(|e| fail(format!("cannot decode (truncated or not an image?): {e}")))
}
