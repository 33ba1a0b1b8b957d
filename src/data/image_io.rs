//! Image decoding that a hostile or broken file cannot crash: the format is sniffed (PNG
//! and JPEG only), the dimensions are read and checked before any pixel is decoded, the
//! decoder gets an allocation limit, and a decoder panic becomes an error.

use std::io::Cursor;
use std::path::Path;

use image::{DynamicImage, ImageFormat, ImageReader, RgbImage};

use super::DataError;

/// Limits applied to every decode.
#[derive(Debug, Clone, Copy)]
pub struct DecodeLimits {
    pub max_side: u32,
    pub max_pixels: u64,
    pub max_alloc: u64,
    pub max_file_bytes: u64,
}

impl Default for DecodeLimits {
    fn default() -> Self {
        Self {
            max_side: 8192,
            max_pixels: 40_000_000,
            max_alloc: 256 * 1024 * 1024,
            max_file_bytes: 64 * 1024 * 1024,
        }
    }
}

/// A camera frame: 8-bit RGB, and depth in millimetres (0 = no reading) when the sensor
/// gives one.
#[derive(Debug, Clone)]
pub struct Frame {
    pub rgb: RgbImage,
    pub depth: Option<Vec<u16>>,
}

impl Frame {
    pub fn width(&self) -> u32 {
        self.rgb.width()
    }
    pub fn height(&self) -> u32 {
        self.rgb.height()
    }
}

/// PNG or JPEG from the first bytes; anything else is unsupported.
pub fn sniff(bytes: &[u8]) -> Result<ImageFormat, DataError> {
    if bytes.starts_with(b"\x89PNG\r\n\x1a\n") {
        Ok(ImageFormat::Png)
    } else if bytes.starts_with(&[0xFF, 0xD8, 0xFF]) {
        Ok(ImageFormat::Jpeg)
    } else if bytes.is_empty() {
        Err(DataError::Invalid("the file is empty".into()))
    } else {
        Err(DataError::Unsupported("not a PNG or JPEG image".into()))
    }
}

/// Width and height from the header alone.
pub fn dimensions(bytes: &[u8]) -> Result<(u32, u32), DataError> {
    let fmt = sniff(bytes)?;
    let reader = ImageReader::with_format(Cursor::new(bytes), fmt);
    guarded(|| reader.into_dimensions()).and_then(|r| {
        r.map_err(|e| {
            DataError::Invalid(format!("the image is corrupt or truncated (header: {e})"))
        })
    })
}

/// Decodes with `limits`: sizes are checked before pixels are decoded.
pub fn decode(bytes: &[u8], limits: &DecodeLimits) -> Result<DynamicImage, DataError> {
    if bytes.len() as u64 > limits.max_file_bytes {
        return Err(DataError::TooLarge(format!(
            "the file is {} bytes, more than the limit of {}",
            bytes.len(),
            limits.max_file_bytes
        )));
    }
    let fmt = sniff(bytes)?;
    let (w, h) = dimensions(bytes)?;
    if w == 0 || h == 0 {
        return Err(DataError::Invalid("the image has a zero size".into()));
    }
    if w > limits.max_side || h > limits.max_side || (w as u64 * h as u64) > limits.max_pixels {
        return Err(DataError::TooLarge(format!(
            "the image is {w}x{h}, larger than the limit of {} px per side and {} MP",
            limits.max_side,
            limits.max_pixels / 1_000_000
        )));
    }
    let mut reader = ImageReader::with_format(Cursor::new(bytes), fmt);
    let mut l = image::Limits::default();
    l.max_image_width = Some(limits.max_side);
    l.max_image_height = Some(limits.max_side);
    l.max_alloc = Some(limits.max_alloc);
    reader.limits(l);
    guarded(|| reader.decode())?.map_err(|e| match e {
        image::ImageError::Limits(e) => {
            DataError::TooLarge(format!("the image exceeds a limit: {e}"))
        }
        e => DataError::Invalid(format!("the image is corrupt or truncated: {e}")),
    })
}

/// Reads a file and decodes it; errors name the file.
pub fn read_image(path: &Path, limits: &DecodeLimits) -> Result<DynamicImage, DataError> {
    let bytes = read_limited(path, limits)?;
    decode(&bytes, limits).map_err(|e| prefix(path, e))
}

/// An RGB image from a file (grey and RGBA are converted; alpha is dropped).
pub fn read_rgb(path: &Path, limits: &DecodeLimits) -> Result<RgbImage, DataError> {
    Ok(read_image(path, limits)?.to_rgb8())
}

/// A 16-bit depth PNG in millimetres. An 8-bit grey image is refused: its units are unknown.
pub fn read_depth(path: &Path, limits: &DecodeLimits) -> Result<(u32, u32, Vec<u16>), DataError> {
    let img = read_image(path, limits)?;
    match img {
        DynamicImage::ImageLuma16(g) => {
            let (w, h) = g.dimensions();
            Ok((w, h, g.into_raw()))
        }
        _ => Err(prefix(
            path,
            DataError::Invalid("a depth image must be a 16-bit grey PNG in millimetres".into()),
        )),
    }
}

/// Writes a 16-bit grey PNG.
pub fn write_depth(path: &Path, width: u32, height: u32, mm: &[u16]) -> Result<(), DataError> {
    let img = image::ImageBuffer::<image::Luma<u16>, _>::from_raw(width, height, mm.to_vec())
        .ok_or_else(|| DataError::Invalid("depth buffer has the wrong length".into()))?;
    img.save_with_format(path, ImageFormat::Png)
        .map_err(|e| DataError::Io(format!("cannot write {}: {e}", path.display())))
}

fn read_limited(path: &Path, limits: &DecodeLimits) -> Result<Vec<u8>, DataError> {
    let meta =
        std::fs::metadata(path).map_err(|e| DataError::Io(format!("{}: {e}", path.display())))?;
    if meta.len() > limits.max_file_bytes {
        return Err(DataError::TooLarge(format!(
            "{}: the file is {} bytes, more than the limit of {}",
            path.display(),
            meta.len(),
            limits.max_file_bytes
        )));
    }
    std::fs::read(path).map_err(|e| DataError::Io(format!("{}: {e}", path.display())))
}

fn prefix(path: &Path, e: DataError) -> DataError {
    let p = path.display();
    match e {
        DataError::Io(m) => DataError::Io(m),
        DataError::Invalid(m) => DataError::Invalid(format!("{p}: {m}")),
        DataError::Unsupported(m) => DataError::Unsupported(format!("{p}: {m}")),
        DataError::TooLarge(m) => DataError::TooLarge(format!("{p}: {m}")),
    }
}

/// Runs a decoder step, turning a panic inside a third-party decoder into an error.
fn guarded<T>(f: impl FnOnce() -> T) -> Result<T, DataError> {
    std::panic::catch_unwind(std::panic::AssertUnwindSafe(f))
        .map_err(|_| DataError::Invalid("the image decoder failed on this file".into()))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn png(w: u32, h: u32) -> Vec<u8> {
        let img = RgbImage::from_pixel(w, h, image::Rgb([10, 20, 30]));
        let mut out = Vec::new();
        DynamicImage::ImageRgb8(img)
            .write_to(&mut Cursor::new(&mut out), ImageFormat::Png)
            .unwrap();
        out
    }

    #[test]
    fn decodes_a_small_png() {
        let img = decode(&png(5, 3), &DecodeLimits::default()).unwrap();
        assert_eq!((img.width(), img.height()), (5, 3));
    }

    #[test]
    fn truncated_empty_and_foreign_files_are_clean_errors() {
        let l = DecodeLimits::default();
        let full = png(40, 30);
        for cut in [8, 20, 40, full.len() - 10] {
            assert!(decode(&full[..cut], &l).is_err(), "cut {cut}");
        }
        assert!(matches!(decode(b"", &l), Err(DataError::Invalid(_))));
        assert!(matches!(
            decode(b"GIF89a....", &l),
            Err(DataError::Unsupported(_))
        ));
        assert!(decode(&[0xFF, 0xD8, 0xFF, 0xE0], &l).is_err());
    }

    #[test]
    fn oversized_dimensions_are_refused_before_decoding() {
        let l = DecodeLimits {
            max_side: 16,
            ..DecodeLimits::default()
        };
        assert!(matches!(
            decode(&png(17, 4), &l),
            Err(DataError::TooLarge(_))
        ));
        // A header that claims 100000x100000 with no pixel data behind it.
        let mut bomb = png(1, 1);
        bomb[16..20].copy_from_slice(&100_000u32.to_be_bytes());
        bomb[20..24].copy_from_slice(&100_000u32.to_be_bytes());
        let e = decode(&bomb, &DecodeLimits::default());
        assert!(e.is_err());
    }
}
