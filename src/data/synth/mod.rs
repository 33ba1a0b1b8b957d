//! Synthetic RoboCup@Work scenes: top-down RGB-D frames of the 13 parts as a wrist camera
//! 40 to 60 cm above a table sees them, with instance masks and pickup points, and their
//! writing as a needle dataset. Stands in for the real data, which cannot be downloaded
//! here. Owns the look of the scenes and their determinism; knows nothing of tensors, SQL
//! or the UI.
//!
//! Every scene is a pure function of (config, seed, index): the demo camera can stream any
//! scene alone, and a dataset written twice with one seed is byte-identical.

mod noise;
mod parts;
mod render;

use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

use image::codecs::png::PngEncoder;
use image::{ExtendedColorType, ImageEncoder};

use super::dataset::{FORMAT_NAME, FORMAT_VERSION};
use super::{DataError, Dataset, DatasetMeta, ObjectMeta, SceneMeta};
use crate::domain::ROBOCUP_CLASSES;

/// What `needle synth` renders.
#[derive(Debug, Clone, PartialEq)]
pub struct SynthConfig {
    /// Image width in pixels (clamped to 32..=4096); part sizes scale with it.
    pub width: u32,
    /// Image height in pixels (clamped to 32..=4096).
    pub height: u32,
    /// Share of single-part scenes (needles), clamped to 0..=1.
    pub needle_share: f32,
    /// Whether to produce the depth image.
    pub depth: bool,
}

impl Default for SynthConfig {
    fn default() -> Self {
        Self {
            width: 640,
            height: 480,
            needle_share: 0.5,
            depth: true,
        }
    }
}

impl SynthConfig {
    fn sanitized(&self) -> SynthConfig {
        SynthConfig {
            width: self.width.clamp(32, 4096),
            height: self.height.clamp(32, 4096),
            needle_share: if self.needle_share.is_finite() {
                self.needle_share.clamp(0.0, 1.0)
            } else {
                0.5
            },
            depth: self.depth,
        }
    }
}

/// One rendered scene with its ground truth.
#[derive(Debug, Clone)]
pub struct SynthScene {
    pub rgb: image::RgbImage,
    /// Millimetres from the camera, row-major, 0 = no reading.
    pub depth: Option<Vec<u16>>,
    /// 0 = table, k = the visible pixels of `objects[k - 1]`.
    pub mask: image::GrayImage,
    /// In painting order: later objects occlude earlier ones.
    pub objects: Vec<ObjectMeta>,
}

/// Scene `index` of the dataset with `seed`: a pure function of (cfg, seed, index), so any
/// scene can be rendered alone (the live demo camera streams them) and output is
/// byte-identical for a seed.
pub fn render_scene(cfg: &SynthConfig, seed: u64, index: u64) -> SynthScene {
    render::render(&cfg.sanitized(), seed, index).scene
}

/// Writes `scenes` scenes into `out` (rgb/NNNNNN.png, depth/NNNNNN.png, mask/NNNNNN.png,
/// dataset.json written last via Dataset::write_meta), rendering on all cores with
/// std::thread::scope while keeping output identical; calls progress(done, total).
///
/// Each scene's files depend only on its index and go to their own paths, so the order in
/// which threads finish changes nothing; `dataset.json` lists scenes by index.
pub fn write_dataset(
    out: &Path,
    cfg: &SynthConfig,
    seed: u64,
    scenes: usize,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<DatasetMeta, DataError> {
    let cfg = cfg.sanitized();
    let mut dirs = vec!["rgb", "mask"];
    if cfg.depth {
        dirs.push("depth");
    }
    for d in dirs {
        let p = out.join(d);
        std::fs::create_dir_all(&p)
            .map_err(|e| DataError::Io(format!("cannot create {}: {e}", p.display())))?;
    }
    let threads = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1)
        .clamp(1, scenes.max(1));
    let next = AtomicUsize::new(0);
    let stop = AtomicBool::new(false);
    let mut metas: Vec<Option<SceneMeta>> = vec![None; scenes];
    let mut first_err: Option<DataError> = None;
    progress(0, scenes);
    std::thread::scope(|s| {
        let (tx, rx) = std::sync::mpsc::channel::<(usize, Result<SceneMeta, DataError>)>();
        for _ in 0..threads {
            let tx = tx.clone();
            let (next, stop, cfg) = (&next, &stop, &cfg);
            s.spawn(move || loop {
                if stop.load(Ordering::Relaxed) {
                    break;
                }
                let i = next.fetch_add(1, Ordering::Relaxed);
                if i >= scenes {
                    break;
                }
                if tx.send((i, write_scene(out, cfg, seed, i))).is_err() {
                    break;
                }
            });
        }
        drop(tx);
        let mut done = 0;
        for (i, r) in rx {
            match r {
                Ok(m) => {
                    metas[i] = Some(m);
                    done += 1;
                    progress(done, scenes);
                }
                Err(e) => {
                    stop.store(true, Ordering::Relaxed);
                    first_err.get_or_insert(e);
                }
            }
        }
    });
    if let Some(e) = first_err {
        return Err(e);
    }
    let meta = DatasetMeta {
        format: FORMAT_NAME.to_string(),
        version: FORMAT_VERSION,
        classes: ROBOCUP_CLASSES.iter().map(|s| s.to_string()).collect(),
        source: format!("needle synth --seed {seed} --scenes {scenes}"),
        scenes: metas.into_iter().flatten().collect(),
    };
    Dataset::write_meta(out, &meta)?;
    Ok(meta)
}

fn write_scene(out: &Path, cfg: &SynthConfig, seed: u64, i: usize) -> Result<SceneMeta, DataError> {
    let scene = render_scene(cfg, seed, i as u64);
    let (w, h) = scene.rgb.dimensions();
    let id = format!("{i:06}");
    let rgb = format!("rgb/{id}.png");
    let mask = format!("mask/{id}.png");
    write_png(
        &out.join(&rgb),
        scene.rgb.as_raw(),
        w,
        h,
        ExtendedColorType::Rgb8,
    )?;
    write_png(
        &out.join(&mask),
        scene.mask.as_raw(),
        w,
        h,
        ExtendedColorType::L8,
    )?;
    let depth = match &scene.depth {
        Some(d) => {
            let rel = format!("depth/{id}.png");
            super::image_io::write_depth(&out.join(&rel), w, h, d)?;
            Some(rel)
        }
        None => None,
    };
    Ok(SceneMeta {
        id,
        rgb,
        depth,
        mask: Some(mask),
        width: w,
        height: h,
        objects: scene.objects,
    })
}

/// Plain writes for the images: `dataset.json`, written last and atomically, is what
/// makes a dataset exist, so a crash leaves at worst unreferenced files.
fn write_png(
    path: &Path,
    raw: &[u8],
    w: u32,
    h: u32,
    ty: ExtendedColorType,
) -> Result<(), DataError> {
    let mut buf = Vec::with_capacity(raw.len() / 2);
    PngEncoder::new(&mut buf)
        .write_image(raw, w, h, ty)
        .map_err(|e| DataError::Io(format!("cannot encode {}: {e}", path.display())))?;
    std::fs::write(path, &buf)
        .map_err(|e| DataError::Io(format!("cannot write {}: {e}", path.display())))
}

#[cfg(test)]
mod tests;
