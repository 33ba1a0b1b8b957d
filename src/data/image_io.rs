//! Image decoding that a hostile or broken file cannot crash: the format is sniffed (PNG
//! and JPEG only), the dimensions are read and checked before any pixel is decoded (a
//! decompression bomb is `TooLarge`, a broken file `Invalid`), a JPEG without its end
//! marker is refused as truncated, the decoder gets an allocation limit, and a decoder
//! panic becomes an error. [`decode_rgb_within`] downscales while it decodes, so a large
//! upload costs memory for its small copy, not for its full frame (PNG row by row; JPEG
//! frees the full frame as soon as it is reduced).

use std::io::Cursor;
use std::path::Path;

use image::{DynamicImage, ImageFormat, ImageReader, RgbImage};

use super::DataError;

/// The longest side an uploaded image is reduced to while it is decoded (the networks
/// take a few hundred pixels; pickup points are mapped back to the full image).
pub const REDUCE_SIDE: u32 = 2048;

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
            DataError::Invalid(format!(
                "the image is corrupt or truncated (header: {})",
                one_line(&e)
            ))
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
    decode_checks(bytes, limits, w, h)?;
    if fmt == ImageFormat::Jpeg && !jpeg_is_complete(bytes) {
        // The decoder would fill the missing part with grey and call it a frame.
        return Err(DataError::Invalid(
            "the JPEG is truncated (its end-of-image marker is missing)".into(),
        ));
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
        e => DataError::Invalid(format!(
            "the image is corrupt or truncated: {}",
            one_line(&e)
        )),
    })
}

/// Whether a JPEG's last scan is followed by its end-of-image marker (`FF D9`). Inside
/// entropy-coded data an `FF` byte is always stuffed (`FF 00`) or a restart marker, so an
/// `FF D9` after the last start-of-scan (`FF DA`) is the real end.
fn jpeg_is_complete(bytes: &[u8]) -> bool {
    let last_sos = bytes.windows(2).rposition(|w| w == [0xFF, 0xDA]);
    match last_sos {
        Some(i) => bytes[i..].windows(2).any(|w| w == [0xFF, 0xD9]),
        None => false,
    }
}

/// An RGB image no larger than `max_side` on either side (an image within it as it is,
/// a larger one reduced by the smallest whole factor that fits, each pixel the mean of its
/// block), with the size of the full image. The same checks as [`decode`].
pub fn decode_rgb_within(
    bytes: &[u8],
    limits: &DecodeLimits,
    max_side: u32,
) -> Result<(RgbImage, (u32, u32)), DataError> {
    let fmt = sniff(bytes)?;
    let (w, h) = dimensions(bytes)?;
    let k = w.max(h).div_ceil(max_side.max(1)).max(1);
    if k == 1 || fmt == ImageFormat::Jpeg || png_is_interlaced(bytes) {
        let full = decode(bytes, limits)?.into_rgb8();
        let small = if k == 1 { full } else { box_reduce(&full, k) };
        return Ok((small, (w, h)));
    }
    // Everything `decode` checks before decoding, then the rows one at a time.
    decode_checks(bytes, limits, w, h)?;
    let small = guarded(|| png_reduced(bytes, limits, k))??;
    Ok((small, (w, h)))
}

fn png_is_interlaced(bytes: &[u8]) -> bool {
    // IHDR is the first chunk: 8 signature + 8 length/type + 13 data; interlace is last.
    bytes.len() > 28 && bytes[28] != 0
}

fn decode_checks(bytes: &[u8], limits: &DecodeLimits, w: u32, h: u32) -> Result<(), DataError> {
    if bytes.len() as u64 > limits.max_file_bytes {
        return Err(DataError::TooLarge(format!(
            "the file is {} bytes, more than the limit of {}",
            bytes.len(),
            limits.max_file_bytes
        )));
    }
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
    Ok(())
}

/// A non-interlaced PNG decoded row by row into `k`x`k` block means: memory for one row
/// and the reduced image only. 16-bit samples are cut to 8, palettes and grey expanded.
fn png_reduced(bytes: &[u8], limits: &DecodeLimits, k: u32) -> Result<RgbImage, DataError> {
    let bad = |e: png::DecodingError| match e {
        png::DecodingError::LimitsExceeded => {
            DataError::TooLarge("the image exceeds the decoder's memory limit".into())
        }
        e => DataError::Invalid(format!(
            "the image is corrupt or truncated: {}",
            one_line(&e)
        )),
    };
    let mut dec = png::Decoder::new_with_limits(
        Cursor::new(bytes),
        png::Limits {
            bytes: limits.max_alloc as usize,
        },
    );
    dec.set_transformations(png::Transformations::normalize_to_color8());
    let mut reader = dec.read_info().map_err(bad)?;
    let (w, h) = (reader.info().width, reader.info().height);
    let channels = match reader.output_color_type().0 {
        png::ColorType::Grayscale => 1,
        png::ColorType::GrayscaleAlpha => 2,
        png::ColorType::Rgb => 3,
        png::ColorType::Rgba => 4,
        png::ColorType::Indexed => {
            return Err(DataError::Invalid(
                "the PNG's palette could not be expanded".into(),
            ))
        }
    };
    let (ow, oh) = (w.div_ceil(k), h.div_ceil(k));
    let mut out = RgbImage::new(ow, oh);
    let mut sums = vec![0u32; ow as usize * 3];
    let mut counts = vec![0u32; ow as usize];
    let mut y = 0u32;
    let flush = |sums: &mut Vec<u32>, counts: &mut Vec<u32>, out: &mut RgbImage, oy: u32| {
        for ox in 0..ow as usize {
            let n = counts[ox].max(1);
            let px = [
                ((sums[ox * 3] + n / 2) / n) as u8,
                ((sums[ox * 3 + 1] + n / 2) / n) as u8,
                ((sums[ox * 3 + 2] + n / 2) / n) as u8,
            ];
            out.put_pixel(ox as u32, oy, image::Rgb(px));
        }
        sums.iter_mut().for_each(|v| *v = 0);
        counts.iter_mut().for_each(|v| *v = 0);
    };
    while let Some(row) = reader.next_row().map_err(bad)? {
        let data = row.data();
        if data.len() < w as usize * channels {
            return Err(DataError::Invalid(
                "a PNG row is shorter than the image".into(),
            ));
        }
        for x in 0..w as usize {
            let p = &data[x * channels..];
            let (r, g, b) = match channels {
                1 | 2 => (p[0], p[0], p[0]),
                _ => (p[0], p[1], p[2]),
            };
            let ox = x / k as usize;
            sums[ox * 3] += r as u32;
            sums[ox * 3 + 1] += g as u32;
            sums[ox * 3 + 2] += b as u32;
            counts[ox] += 1;
        }
        y += 1;
        if y > h {
            return Err(DataError::Invalid(
                "the PNG has more rows than it says".into(),
            ));
        }
        if y.is_multiple_of(k) || y == h {
            flush(&mut sums, &mut counts, &mut out, (y - 1) / k);
        }
    }
    if y != h {
        return Err(DataError::Invalid(
            "the image is corrupt or truncated: rows are missing".into(),
        ));
    }
    Ok(out)
}

/// Each `k`x`k` block's mean (partial blocks at the right and bottom edges).
fn box_reduce(img: &RgbImage, k: u32) -> RgbImage {
    let (w, h) = img.dimensions();
    let (ow, oh) = (w.div_ceil(k), h.div_ceil(k));
    RgbImage::from_fn(ow, oh, |ox, oy| {
        let (x0, y0) = (ox * k, oy * k);
        let (x1, y1) = ((x0 + k).min(w), (y0 + k).min(h));
        let mut s = [0u32; 3];
        for y in y0..y1 {
            for x in x0..x1 {
                let p = img.get_pixel(x, y).0;
                s[0] += p[0] as u32;
                s[1] += p[1] as u32;
                s[2] += p[2] as u32;
            }
        }
        let n = (x1 - x0) * (y1 - y0);
        image::Rgb([
            ((s[0] + n / 2) / n) as u8,
            ((s[1] + n / 2) / n) as u8,
            ((s[2] + n / 2) / n) as u8,
        ])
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
        DataError::DiskFull(m) => DataError::DiskFull(m),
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

/// A decoder's message on one line (some end theirs with a newline, or hold several).
fn one_line(e: &dyn std::fmt::Display) -> String {
    e.to_string()
        .split_whitespace()
        .collect::<Vec<_>>()
        .join(" ")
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

    fn encode(img: DynamicImage, fmt: ImageFormat) -> Vec<u8> {
        let mut out = Vec::new();
        img.write_to(&mut Cursor::new(&mut out), fmt).unwrap();
        out
    }

    fn noise(w: u32, h: u32) -> RgbImage {
        let mut s = 0x9e3779b9u32;
        RgbImage::from_fn(w, h, |x, y| {
            s ^= s << 13;
            s ^= s >> 17;
            s ^= s << 5;
            image::Rgb([(s & 0xff) as u8, (x % 256) as u8, (y % 256) as u8])
        })
    }

    #[test]
    fn a_reduced_decode_is_the_block_mean_of_the_full_one() {
        let l = DecodeLimits::default();
        let rgb = noise(301, 203);
        let cases = [
            DynamicImage::ImageRgb8(rgb.clone()),
            DynamicImage::ImageRgba8(DynamicImage::ImageRgb8(rgb.clone()).to_rgba8()),
            DynamicImage::ImageLuma8(DynamicImage::ImageRgb8(rgb.clone()).to_luma8()),
            DynamicImage::ImageRgb16(DynamicImage::ImageRgb8(rgb.clone()).to_rgb16()),
        ];
        for img in cases {
            let png = encode(img, ImageFormat::Png);
            let full = decode(&png, &l).unwrap().to_rgb8();
            for max_side in [301, 150, 100, 64] {
                let (small, size) = decode_rgb_within(&png, &l, max_side).unwrap();
                assert_eq!(size, (301, 203));
                let k = 301u32.div_ceil(max_side);
                let want = if k == 1 {
                    full.clone()
                } else {
                    box_reduce(&full, k)
                };
                assert_eq!(small.dimensions(), want.dimensions(), "{max_side}");
                assert!(
                    small == want,
                    "row-by-row differs from decode+reduce at {max_side}"
                );
                assert!(small.width().max(small.height()) <= max_side);
            }
        }
        let jpeg = encode(DynamicImage::ImageRgb8(rgb), ImageFormat::Jpeg);
        let full = decode(&jpeg, &l).unwrap().to_rgb8();
        let (small, size) = decode_rgb_within(&jpeg, &l, 100).unwrap();
        assert_eq!(size, (301, 203));
        assert!(small == box_reduce(&full, 4));
    }

    #[test]
    fn a_truncated_jpeg_is_refused_and_a_whole_one_is_not() {
        let l = DecodeLimits::default();
        let jpeg = encode(DynamicImage::ImageRgb8(noise(64, 48)), ImageFormat::Jpeg);
        assert!(decode(&jpeg, &l).is_ok());
        // Trailing bytes after the end marker are harmless.
        let mut padded = jpeg.clone();
        padded.extend_from_slice(&[0, 0, 0]);
        assert!(decode(&padded, &l).is_ok());
        for cut in [jpeg.len() - 2, jpeg.len() * 3 / 4, jpeg.len() / 2] {
            match decode(&jpeg[..cut], &l) {
                Err(DataError::Invalid(m)) => assert!(m.contains("truncated"), "{m}"),
                other => panic!("a JPEG cut at {cut} of {}: {other:?}", jpeg.len()),
            }
        }
    }

    #[test]
    fn a_decompression_bomb_is_too_large_and_a_broken_file_is_invalid() {
        let l = DecodeLimits::default();
        // A complete, valid 8192x6000 grey PNG (49 MP, 48 MB decoded: within the
        // decoder's allocation limit, so only the 40 MP check refuses it) of a few kB.
        let bomb = encode(
            DynamicImage::ImageLuma8(image::GrayImage::new(8192, 6000)),
            ImageFormat::Png,
        );
        assert!(bomb.len() < 300_000, "{}", bomb.len());
        for r in [
            decode(&bomb, &l).map(|_| ()),
            decode_rgb_within(&bomb, &l, 512).map(|_| ()),
        ] {
            match r {
                Err(DataError::TooLarge(m)) => assert!(m.contains("40 MP"), "{m}"),
                other => panic!("the bomb: {other:?}"),
            }
        }
        // The same header with its pixels cut off is broken, not large.
        let small = encode(DynamicImage::ImageRgb8(noise(64, 48)), ImageFormat::Png);
        for r in [
            decode(&small[..small.len() / 2], &l).map(|_| ()),
            decode_rgb_within(&small[..small.len() / 2], &l, 16).map(|_| ()),
        ] {
            assert!(matches!(r, Err(DataError::Invalid(_))), "{r:?}");
        }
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
        // With the IHDR chunk's CRC made right again, so that only the size is wrong.
        let crc = crc32(&bomb[12..29]);
        bomb[29..33].copy_from_slice(&crc.to_be_bytes());
        let e = decode(&bomb, &DecodeLimits::default());
        assert!(matches!(e, Err(DataError::TooLarge(_))), "{e:?}");
    }

    /// PNG's CRC-32 (ISO 3309), bit by bit.
    fn crc32(bytes: &[u8]) -> u32 {
        let mut c = 0xFFFF_FFFFu32;
        for &b in bytes {
            c ^= b as u32;
            for _ in 0..8 {
                c = if c & 1 != 0 {
                    0xEDB8_8320 ^ (c >> 1)
                } else {
                    c >> 1
                };
            }
        }
        !c
    }
}
