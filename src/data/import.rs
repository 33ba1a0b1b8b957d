//! Readers for the dataset layouts needle can import: its own format, the authors'
//! preprocessed RoboCup@Work layout (RGBD PNG + coords `.npy`), and a plain folder of
//! images. Each reader yields one validated item per image, or a one-line problem for a
//! file it skips; it never stops the whole import for one bad file. Writing the items into
//! a workspace is the workspace's job, not this module's.

use std::path::{Path, PathBuf};

use image::{DynamicImage, ImageFormat};

use super::dataset::Dataset;
use super::image_io::{self, DecodeLimits};
use super::{npy, DataError, ObjectMeta};
use crate::domain::{Circle, ROBOCUP_CLASSES};

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    Needle,
    Robocup,
    Folder,
}

impl std::str::FromStr for Format {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "needle" => Ok(Self::Needle),
            "robocup" => Ok(Self::Robocup),
            "folder" => Ok(Self::Folder),
            o => Err(format!(
                "unknown format {o:?} (expected needle, robocup or folder)"
            )),
        }
    }
}

/// One image ready to be stored: its bytes as they will be kept (content-addressed),
/// optional 16-bit depth PNG bytes, and its labels in its own pixel coordinates.
#[derive(Debug, Clone)]
pub struct ImportItem {
    /// Where it came from, for messages.
    pub source: String,
    pub rgb: Vec<u8>,
    /// "png" or "jpg".
    pub ext: &'static str,
    pub width: u32,
    pub height: u32,
    pub depth_png: Option<Vec<u8>>,
    pub objects: Vec<ObjectMeta>,
}

/// A skipped file and why, as one line.
#[derive(Debug, Clone)]
pub struct Problem {
    pub path: String,
    pub reason: String,
}

impl std::fmt::Display for Problem {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "skipped {}: {}", self.path, self.reason)
    }
}

pub type ItemResult = Result<ImportItem, Problem>;

/// The items of `dir` in a stable order. Errors that make the whole folder unreadable
/// (no index, not a folder) are returned at once; per-file problems come as items.
pub fn read_dir(
    dir: &Path,
    format: Format,
    limits: &DecodeLimits,
) -> Result<Box<dyn Iterator<Item = ItemResult>>, DataError> {
    if !dir.is_dir() {
        return Err(DataError::Io(format!("{} is not a folder", dir.display())));
    }
    let limits = *limits;
    match format {
        Format::Needle => {
            let ds = Dataset::open(dir)?;
            Ok(Box::new(
                (0..ds.meta.scenes.len()).map(move |i| needle_item(&ds, i, &limits)),
            ))
        }
        Format::Folder => {
            let files = image_files(dir)?;
            Ok(Box::new(files.into_iter().map(move |p| {
                plain_item(&p, &limits).map_err(|e| problem(&p, e))
            })))
        }
        Format::Robocup => {
            let (images, coords) = robocup_dirs(dir);
            let files = image_files(&images)?;
            Ok(Box::new(files.into_iter().map(move |p| {
                robocup_item(&p, &coords, &limits).map_err(|e| problem(&p, e))
            })))
        }
    }
}

fn problem(p: &Path, e: DataError) -> Problem {
    let reason = e.to_string();
    // The error often repeats the path; keep the line short.
    let shown = p.display().to_string();
    let reason = reason
        .strip_prefix(&format!("{shown}: "))
        .unwrap_or(&reason)
        .to_string();
    Problem {
        path: shown,
        reason,
    }
}

/// PNG and JPEG files of a folder (not recursive), sorted by name. Other files are not
/// images and are ignored silently; symlinks are not followed out of the folder.
fn image_files(dir: &Path) -> Result<Vec<PathBuf>, DataError> {
    let rd = std::fs::read_dir(dir)
        .map_err(|e| DataError::Io(format!("cannot list {}: {e}", dir.display())))?;
    let mut out: Vec<PathBuf> = rd
        .filter_map(|e| e.ok())
        .filter(|e| e.file_type().map(|t| t.is_file()).unwrap_or(false))
        .map(|e| e.path())
        .filter(|p| {
            matches!(
                p.extension()
                    .and_then(|e| e.to_str())
                    .map(|e| e.to_ascii_lowercase())
                    .as_deref(),
                Some("png" | "jpg" | "jpeg")
            )
        })
        .collect();
    out.sort();
    Ok(out)
}

fn read_bytes(p: &Path, limits: &DecodeLimits) -> Result<Vec<u8>, DataError> {
    let len = std::fs::metadata(p)
        .map_err(|e| DataError::Io(format!("{e}")))?
        .len();
    if len > limits.max_file_bytes {
        return Err(DataError::TooLarge(format!(
            "the file is {len} bytes, more than the limit of {}",
            limits.max_file_bytes
        )));
    }
    std::fs::read(p).map_err(|e| DataError::Io(format!("{e}")))
}

/// Validates by decoding fully (a truncated file fails here, not later in training).
fn validated(
    bytes: Vec<u8>,
    limits: &DecodeLimits,
) -> Result<(Vec<u8>, &'static str, DynamicImage), DataError> {
    let fmt = image_io::sniff(&bytes)?;
    let img = image_io::decode(&bytes, limits)?;
    let ext = if fmt == ImageFormat::Png {
        "png"
    } else {
        "jpg"
    };
    Ok((bytes, ext, img))
}

fn plain_item(p: &Path, limits: &DecodeLimits) -> Result<ImportItem, DataError> {
    let (rgb, ext, img) = validated(read_bytes(p, limits)?, limits)?;
    Ok(ImportItem {
        source: p.display().to_string(),
        rgb,
        ext,
        width: img.width(),
        height: img.height(),
        depth_png: None,
        objects: Vec::new(),
    })
}

fn needle_item(ds: &Dataset, i: usize, limits: &DecodeLimits) -> ItemResult {
    let scene = &ds.meta.scenes[i];
    let rgb_path = ds.path(&scene.rgb);
    let (rgb, ext, img) = read_bytes(&rgb_path, limits)
        .and_then(|b| validated(b, limits))
        .map_err(|e| problem(&rgb_path, e))?;
    if (img.width(), img.height()) != (scene.width, scene.height) {
        return Err(Problem {
            path: rgb_path.display().to_string(),
            reason: format!(
                "the image is {}x{} but the index says {}x{}",
                img.width(),
                img.height(),
                scene.width,
                scene.height
            ),
        });
    }
    let depth_png = match &scene.depth {
        None => None,
        Some(d) => {
            let dp = ds.path(d);
            let bytes = read_bytes(&dp, limits).map_err(|e| problem(&dp, e))?;
            let (w, h, _) = image_io::read_depth(&dp, limits).map_err(|e| problem(&dp, e))?;
            if (w, h) != (scene.width, scene.height) {
                return Err(Problem {
                    path: dp.display().to_string(),
                    reason: "the depth image's size differs from the colour image's".into(),
                });
            }
            Some(bytes)
        }
    };
    Ok(ImportItem {
        source: rgb_path.display().to_string(),
        rgb,
        ext,
        width: scene.width,
        height: scene.height,
        depth_png,
        objects: scene.objects.clone(),
    })
}

/// The authors' layout: images in `merged_out/` (or the folder itself) and `coords/` with a
/// `.npy` of the same stem beside them.
fn robocup_dirs(dir: &Path) -> (PathBuf, PathBuf) {
    let images = if dir.join("merged_out").is_dir() {
        dir.join("merged_out")
    } else {
        dir.to_path_buf()
    };
    let coords = if dir.join("coords").is_dir() {
        dir.join("coords")
    } else {
        dir.to_path_buf()
    };
    (images, coords)
}

/// One RGBD PNG (alpha = the per-image stretched depth) and its coords rows
/// (class, y, x, depth_cm) in the image's own pixels. Class 13 ("nothing") and 255
/// ("unspecified") are not parts and are skipped.
fn robocup_item(
    p: &Path,
    coords_dir: &Path,
    limits: &DecodeLimits,
) -> Result<ImportItem, DataError> {
    let bytes = read_bytes(p, limits)?;
    let img = image_io::decode(&bytes, limits)?;
    let (w, h) = (img.width(), img.height());
    let stem = p
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    let npy_path = coords_dir.join(format!("{stem}.npy"));
    let arr = std::fs::read(&npy_path)
        .map_err(|e| DataError::Io(format!("no coords file {}: {e}", npy_path.display())))
        .and_then(|b| npy::parse(&b))?;
    if arr.cols < 3 {
        return Err(DataError::Invalid(format!(
            "{} has {} columns, expected rows of (class, y, x, depth_cm)",
            npy_path.display(),
            arr.cols
        )));
    }
    let radius = Circle::default_radius(w);
    let mut objects = Vec::new();
    for r in 0..arr.rows {
        let row = arr.row(r);
        let class = row[0];
        if !(0.0..13.0).contains(&class) || class.fract() != 0.0 {
            continue;
        }
        let (y, x) = (row[1] as f32, row[2] as f32);
        if !(x.is_finite() && y.is_finite()) || x < 0.0 || y < 0.0 || x >= w as f32 || y >= h as f32
        {
            return Err(DataError::Invalid(format!(
                "{} row {r} puts a point at ({x}, {y}), outside the {w}x{h} image",
                npy_path.display()
            )));
        }
        let depth_mm = row.get(3).map(|d| (*d * 10.0) as f32).filter(|d| *d > 0.0);
        objects.push(ObjectMeta {
            class: ROBOCUP_CLASSES[class as usize].to_string(),
            x,
            y,
            radius,
            depth_mm,
            robot_mm: None,
            table_mm: None,
        });
    }
    let (rgb, depth_png) = split_rgbd(&img)?;
    Ok(ImportItem {
        source: p.display().to_string(),
        rgb,
        ext: "png",
        width: w,
        height: h,
        depth_png,
        objects,
    })
}

/// RGB PNG bytes, and the alpha channel (when there is one) as a 16-bit PNG. Its units are
/// the authors' per-image stretch, not millimetres; the network stretches depth per image
/// anyway, so only the order of values matters.
fn split_rgbd(img: &DynamicImage) -> Result<(Vec<u8>, Option<Vec<u8>>), DataError> {
    let enc = |img: DynamicImage| -> Result<Vec<u8>, DataError> {
        let mut out = Vec::new();
        img.write_to(&mut std::io::Cursor::new(&mut out), ImageFormat::Png)
            .map_err(|e| DataError::Invalid(format!("cannot re-encode: {e}")))?;
        Ok(out)
    };
    let rgb = enc(DynamicImage::ImageRgb8(img.to_rgb8()))?;
    let depth = if img.color().has_alpha() {
        let rgba = img.to_rgba8();
        let (w, h) = rgba.dimensions();
        let d: Vec<u16> = rgba.pixels().map(|p| p.0[3] as u16).collect();
        let buf = image::ImageBuffer::<image::Luma<u16>, _>::from_raw(w, h, d)
            .ok_or_else(|| DataError::Invalid("depth size mismatch".into()))?;
        Some(enc(DynamicImage::ImageLuma16(buf))?)
    } else {
        None
    };
    Ok((rgb, depth))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write_png(path: &Path, img: DynamicImage) {
        img.save_with_format(path, ImageFormat::Png).unwrap();
    }

    #[test]
    fn robocup_layout_reads_points_and_depth() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::create_dir_all(dir.path().join("merged_out")).unwrap();
        std::fs::create_dir_all(dir.path().join("coords")).unwrap();
        let img = image::RgbaImage::from_fn(256, 192, |x, _| image::Rgba([x as u8, 10, 20, 200]));
        write_png(
            &dir.path().join("merged_out/a.png"),
            DynamicImage::ImageRgba8(img),
        );
        let rows = [
            3.0, 50.0, 60.0, 45.0, 13.0, 1.0, 1.0, 200.0, 9.0, 100.5, 200.25, 40.0,
        ];
        std::fs::write(dir.path().join("coords/a.npy"), npy::write_f64(3, 4, &rows)).unwrap();
        // A second image without coords, and a corrupt one.
        write_png(
            &dir.path().join("merged_out/b.png"),
            DynamicImage::ImageRgb8(image::RgbImage::new(8, 8)),
        );
        std::fs::write(
            dir.path().join("merged_out/c.png"),
            b"\x89PNG\r\n\x1a\nbroken",
        )
        .unwrap();
        let items: Vec<_> = read_dir(dir.path(), Format::Robocup, &DecodeLimits::default())
            .unwrap()
            .collect();
        assert_eq!(items.len(), 3);
        let a = items[0].as_ref().unwrap();
        assert_eq!(a.objects.len(), 2, "class 13 is skipped");
        assert_eq!(a.objects[0].class, "Distance_Tube");
        assert_eq!((a.objects[0].x, a.objects[0].y), (60.0, 50.0));
        assert_eq!(a.objects[1].class, "Motor");
        assert_eq!(a.objects[0].radius, 15.0);
        assert_eq!(a.objects[0].depth_mm, Some(450.0));
        assert!(a.depth_png.is_some());
        let b = items[1].as_ref().unwrap_err();
        assert!(b.reason.contains("no coords file"), "{}", b.reason);
        let c = items[2].as_ref().unwrap_err();
        assert!(c.reason.contains("corrupt or truncated"), "{}", c.reason);
    }

    #[test]
    fn folder_import_skips_bad_files_with_a_reason() {
        let dir = tempfile::tempdir().unwrap();
        write_png(
            &dir.path().join("ok.png"),
            DynamicImage::ImageRgb8(image::RgbImage::new(32, 24)),
        );
        std::fs::write(dir.path().join("fake.jpg"), b"not a jpeg at all").unwrap();
        std::fs::write(dir.path().join("notes.txt"), b"ignored").unwrap();
        let items: Vec<_> = read_dir(dir.path(), Format::Folder, &DecodeLimits::default())
            .unwrap()
            .collect();
        assert_eq!(items.len(), 2);
        let bad = items[0].as_ref().unwrap_err();
        assert!(bad.path.ends_with("fake.jpg"));
        assert!(bad.reason.contains("not a PNG or JPEG"), "{}", bad.reason);
        let ok = items[1].as_ref().unwrap();
        assert_eq!((ok.width, ok.height, ok.ext), (32, 24, "png"));
        assert!(read_dir(
            &dir.path().join("missing"),
            Format::Folder,
            &DecodeLimits::default()
        )
        .is_err());
    }
}
