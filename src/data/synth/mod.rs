//! Synthetic RoboCup@Work scenes: top-down RGB-D frames of the 13 parts as a wrist camera
//! 40 to 60 cm above a table sees them, with instance masks and pickup points, and their
//! writing as a needle dataset. Stands in for the real data, which cannot be downloaded
//! here. Owns the look of the scenes and their determinism; knows nothing of tensors, SQL
//! or the UI.
//!
//! Every scene is a pure function of (config, seed, index): the demo camera can stream any
//! scene alone, and a dataset written twice with one seed is byte-identical.
//!
//! Beside the 13 RoboCup@Work parts (`parts`, `render`: the paper's protocol, unchanged),
//! thousands of procedural kinds (`procedural`, `kinds`), randomised scenes (`scene`,
//! `surface`) and one-shot episodes over them (`episode`), streamed for training
//! (`stream`) or written as a dataset with an episode index (`write_episodes`).

mod episode;
mod jpeg;
mod kinds;
mod noise;
mod parts;
pub mod procedural;
mod render;
mod scene;
mod stream;
mod surface;

pub use episode::{
    parse_parts, render_episode, render_needle, Episode, EpisodeConfig, EpisodeOptions, Role,
    MAX_PARTS,
};
pub use kinds::{KindRef, KindSet, KindSpec, Pool, DEFAULT_PROCEDURAL_KINDS, MAX_PROCEDURAL_KINDS};
pub use stream::EpisodeStream;

use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

use image::codecs::png::PngEncoder;
use image::{ExtendedColorType, ImageEncoder};

use super::dataset::{FORMAT_NAME, FORMAT_VERSION};
use super::{DataError, Dataset, DatasetMeta, EpisodeMeta, ObjectMeta, SceneMeta};
use crate::domain::camera::Calibration;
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
    /// The scene's own camera (each scene has its own distance, focal length and tilt),
    /// with the robot frame on the table: origin under the optical axis, z up.
    pub calibration: Option<Calibration>,
}

/// The truth of a pickup point in the robot frame: the point its pixel shows at its true
/// depth (what a perfect depth reading gives through the scene's camera), to 0.1 mm.
pub(crate) fn truth_mm(c: &Calibration, x: f32, y: f32, depth_mm: f32) -> Option<[f32; 3]> {
    let p = c.point_at_depth(x as f64, y as f64, depth_mm as f64)?;
    Some([mm(p.x), mm(p.y), mm(p.z)])
}

/// Millimetres to 0.1 mm, as `dataset.json` keeps them.
pub(crate) fn mm(v: f64) -> f32 {
    ((v * 10.0).round() / 10.0) as f32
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
    let metas = in_parallel(scenes, progress, |i| write_scene(out, &cfg, seed, i))?;
    let meta = DatasetMeta {
        format: FORMAT_NAME.to_string(),
        version: FORMAT_VERSION,
        classes: ROBOCUP_CLASSES.iter().map(|s| s.to_string()).collect(),
        source: format!("needle synth --seed {seed} --scenes {scenes}"),
        scenes: metas,
        episodes: Vec::new(),
    };
    Dataset::write_meta(out, &meta)?;
    Ok(meta)
}

fn write_scene(out: &Path, cfg: &SynthConfig, seed: u64, i: usize) -> Result<SceneMeta, DataError> {
    let scene = render_scene(cfg, seed, i as u64);
    save_scene(out, &format!("{i:06}"), scene)
}

/// Writes one scene's images under `out` as rgb/ID.png, mask/ID.png and depth/ID.png.
fn save_scene(out: &Path, id: &str, scene: SynthScene) -> Result<SceneMeta, DataError> {
    let (w, h) = scene.rgb.dimensions();
    let id = id.to_string();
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
        calibration: scene
            .calibration
            .as_ref()
            .map(|c| super::calibration::CalibrationFile::from_calibration(c, None)),
    })
}

/// Writes `episodes` episodes into `out` in needle's dataset format: per episode the
/// haystack (scene `NNNNNN-h`), the needle (`NNNNNN-n`) and, when the config asks, a
/// switch needle per other class (`NNNNNN-s1`, ...), with `dataset.json` (written last)
/// listing them under `episodes` and every class name used under `classes`. Renders on all
/// cores; each episode's files depend on its index only, so output is byte-identical for
/// a seed. Calls progress(done, total).
pub fn write_episodes(
    out: &Path,
    cfg: &EpisodeConfig,
    seed: u64,
    episodes: usize,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<DatasetMeta, DataError> {
    cfg.validate()?;
    let mut dirs = vec!["rgb", "mask"];
    if cfg.depth {
        dirs.push("depth");
    }
    for d in dirs {
        let p = out.join(d);
        std::fs::create_dir_all(&p)
            .map_err(|e| DataError::Io(format!("cannot create {}: {e}", p.display())))?;
    }
    let done_eps = in_parallel(episodes, progress, |i| write_episode(out, cfg, seed, i))?;
    let mut scenes = Vec::new();
    let mut eps = Vec::new();
    for (s, e) in done_eps {
        scenes.extend(s);
        eps.push(e);
    }
    let meta = DatasetMeta {
        format: FORMAT_NAME.to_string(),
        version: FORMAT_VERSION,
        classes: class_list(&scenes),
        source: format!(
            "needle synth --episodes {episodes} --seed {seed} --width {} --height {} {} --parts {}-{} \
             --absent-share {} --random-colour-share {} --hard-share {}{}{}",
            cfg.width,
            cfg.height,
            cfg.pool.about(),
            cfg.parts.0,
            cfg.parts.1,
            cfg.absent_share,
            cfg.random_colour_share,
            cfg.hard_share,
            if cfg.switch_needles { "" } else { " --no-switch-needles" },
            if cfg.depth { "" } else { " --no-depth" },
        ),
        scenes,
        episodes: eps,
    };
    Dataset::write_meta(out, &meta)?;
    Ok(meta)
}

/// Every class name the scenes use, RoboCup@Work kinds first in the authors' order, then
/// procedural kinds by id, each kind's colour variants right after it.
fn class_list(scenes: &[SceneMeta]) -> Vec<String> {
    let mut names: Vec<&str> = scenes
        .iter()
        .flat_map(|s| s.objects.iter().map(|o| o.class.as_str()))
        .collect();
    names.sort_by_key(|n| {
        (
            KindRef::parse_class(n).is_none(),
            KindRef::parse_class(n),
            *n,
        )
    });
    names.dedup();
    names.into_iter().map(str::to_string).collect()
}

fn write_episode(
    out: &Path,
    cfg: &EpisodeConfig,
    seed: u64,
    i: usize,
) -> Result<(Vec<SceneMeta>, EpisodeMeta), DataError> {
    let e = render_episode(cfg, seed, i as u64);
    let id = format!("{i:06}");
    let mut scenes = vec![
        save_scene(out, &format!("{id}-h"), e.haystack)?,
        save_scene(out, &format!("{id}-n"), e.needle)?,
    ];
    let mut switch = std::collections::BTreeMap::new();
    for (k, (class, s)) in e.switch_needles.into_iter().enumerate() {
        let sid = format!("{id}-s{}", k + 1);
        scenes.push(save_scene(out, &sid, s)?);
        switch.insert(class, sid);
    }
    let roles = e
        .roles
        .iter()
        .map(|r| {
            serde_json::to_value(r)
                .ok()
                .and_then(|v| v.as_str().map(str::to_string))
                .unwrap_or_default()
        })
        .collect();
    let meta = EpisodeMeta {
        id: id.clone(),
        target: e.target,
        haystack: format!("{id}-h"),
        needle: format!("{id}-n"),
        switch_needles: switch,
        absent: e.absent,
        random_colour: e.random_colour,
        roles,
    };
    Ok((scenes, meta))
}

/// How fast episodes render on this machine.
#[derive(Debug, Clone, serde::Serialize)]
pub struct EpisodeRate {
    pub width: u32,
    pub height: u32,
    pub depth: bool,
    /// Episodes per second from `render_episode` on one thread.
    pub one_thread: f64,
    /// Episodes per second from an [`EpisodeStream`] with `threads` renderers.
    pub stream: f64,
    pub threads: usize,
}

/// Times `episodes` episodes (needle + haystack, procedural kinds, no switch needles) at
/// `width` x `height`, on one thread and through the stream on all cores. The figures
/// belong in a benchmark, never in a timed test.
pub fn episode_rate(width: u32, height: u32, depth: bool, episodes: usize) -> EpisodeRate {
    let cfg = EpisodeConfig {
        width,
        height,
        depth,
        ..EpisodeConfig::default()
    };
    let n = episodes.max(1) as u64;
    // A few episodes first, so that page faults of fresh buffers are not timed.
    for i in 0..2 {
        std::hint::black_box(render_episode(&cfg, 1, 10_000 + i));
    }
    let t = std::time::Instant::now();
    for i in 0..n {
        std::hint::black_box(render_episode(&cfg, 1, i));
    }
    let one = n as f64 / t.elapsed().as_secs_f64();
    let threads = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1);
    let t = std::time::Instant::now();
    let mut s = EpisodeStream::start(cfg, 2, threads);
    for _ in 0..n {
        std::hint::black_box(s.next_episode());
    }
    let stream = n as f64 / t.elapsed().as_secs_f64();
    EpisodeRate {
        width,
        height,
        depth,
        one_thread: one,
        stream,
        threads,
    }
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
mod episode_tests;
#[cfg(test)]
mod tests;

/// `f(0..n)` on every core, in index order, with `progress(done, n)` as they finish; the
/// first error stops the others and is returned.
fn in_parallel<T: Send>(
    n: usize,
    progress: &mut dyn FnMut(usize, usize),
    f: impl Fn(usize) -> Result<T, DataError> + Sync,
) -> Result<Vec<T>, DataError> {
    let threads = std::thread::available_parallelism()
        .map(|t| t.get())
        .unwrap_or(1)
        .clamp(1, n.max(1));
    let next = AtomicUsize::new(0);
    let stop = AtomicBool::new(false);
    let mut out: Vec<Option<T>> = (0..n).map(|_| None).collect();
    let mut first_err: Option<DataError> = None;
    progress(0, n);
    std::thread::scope(|s| {
        let (tx, rx) = std::sync::mpsc::channel::<(usize, Result<T, DataError>)>();
        for _ in 0..threads {
            let tx = tx.clone();
            let (next, stop, f) = (&next, &stop, &f);
            s.spawn(move || loop {
                if stop.load(Ordering::Relaxed) {
                    break;
                }
                let i = next.fetch_add(1, Ordering::Relaxed);
                if i >= n || tx.send((i, f(i))).is_err() {
                    break;
                }
            });
        }
        drop(tx);
        let mut done = 0;
        for (i, r) in rx {
            match r {
                Ok(v) => {
                    out[i] = Some(v);
                    done += 1;
                    progress(done, n);
                }
                Err(e) => {
                    stop.store(true, Ordering::Relaxed);
                    first_err.get_or_insert(e);
                }
            }
        }
    });
    match first_err {
        Some(e) => Err(e),
        None => Ok(out.into_iter().flatten().collect()),
    }
}
