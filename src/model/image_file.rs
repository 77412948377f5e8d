//! Reading an image file (PNG or JPEG, guessed from its bytes) with errors that name it. The
//! JPEG decoder fills a missing tail with grey without a word, so a JPEG must also end with
//! its end-of-image marker: a photo cut in half is refused, not classified. The header's size
//! is checked against the file's before any pixel is allocated: a corrupt kilobyte must not
//! make the decoder reserve half a gigabyte.
use std::io::Cursor;
use std::path::Path;

use image::ImageDecoder;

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

/// The most decoded bytes (as decoded, or as RGB8, whichever is more) a file may stand for,
/// per byte of file. Photos and Street View panoramas decode to 10-50x their JPEG or PNG
/// size; deflate cannot compress beyond about 1032:1 and a Huffman JPEG spends at least a
/// bit per 8x8 block and component, so a file that claims more is corrupt (or a flat colour
/// no camera takes).
pub const MAX_DECODED_BYTES_PER_FILE_BYTE: u64 = 1024;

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
    let cannot =
        |e: image::ImageError| fail(format!("cannot decode (truncated or not an image?): {e}"));
    let decoder = image::ImageReader::new(Cursor::new(&bytes))
        .with_guessed_format()
        .map_err(|e| fail(format!("cannot read: {e}")))?
        .into_decoder()
        .map_err(cannot)?;
    let (w, h) = decoder.dimensions();
    let decoded = decoder.total_bytes().max(w as u64 * h as u64 * 3);
    // image's own default cap (512 MiB) stays for large files.
    let allowed = MAX_DECODED_BYTES_PER_FILE_BYTE
        .saturating_mul(bytes.len() as u64)
        .min(512 << 20);
    if decoded > allowed {
        return Err(fail(format!(
            "its header says {w}x{h} pixels ({decoded} bytes decoded) but the file holds only {} \
             bytes, more than {MAX_DECODED_BYTES_PER_FILE_BYTE}x; the header is corrupt \
             (download the file again)",
            bytes.len()
        )));
    }
    image::DynamicImage::from_decoder(decoder).map_err(cannot)
}
