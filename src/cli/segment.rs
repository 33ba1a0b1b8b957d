//! `needle segment`: one-shot segmentation of two files through `infer` (the model from
//! `infer::resolve`): pickup points and scores, in millimetres in the robot's frame with a
//! calibration (`engine::locate`), optionally the belief map and an overlay.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::Args;

use needle::data::draw::{draw_points, tint};
use needle::data::image_io::DecodeLimits;
use needle::infer::{self, BundledModel};
use serde::Serialize;

use super::{check_threshold, device, infer_err, load_calibration, runtime, BadInput, Home};

#[derive(Args, Debug)]
pub struct SegmentArgs {
    #[command(flatten)]
    pub place: super::HomeArgs,
    /// The example image of the part (PNG or JPEG, any size).
    #[arg(long)]
    pub needle: PathBuf,
    /// The image to search (PNG or JPEG, any size).
    #[arg(long)]
    pub haystack: PathBuf,
    /// 16-bit depth PNG (mm) of the needle, for RGB-D models.
    #[arg(long)]
    pub needle_depth: Option<PathBuf>,
    /// 16-bit depth PNG (mm) of the haystack, for RGB-D models.
    #[arg(long)]
    pub haystack_depth: Option<PathBuf>,
    /// A model: a store id or a model file; default the active model, then the bundled one.
    #[arg(long)]
    pub model: Option<String>,
    /// One JSON object on stdout (instances with pickup point, area, score and peak) instead of text.
    #[arg(long)]
    pub json: bool,
    /// Write the belief map at the haystack's size as an 8-bit grey PNG.
    #[arg(long)]
    pub mask_out: Option<PathBuf>,
    /// Write the haystack with the map tinted on it and the pickup points.
    #[arg(long)]
    pub overlay_out: Option<PathBuf>,
    /// Belief above which a pixel belongs to an instance.
    #[arg(long, default_value_t = 0.5)]
    pub threshold: f32,
    /// The haystack camera's calibration (ROS camera_info YAML plus camera_to_robot): each
    /// instance then gets x_mm, y_mm, z_mm in the robot's frame, from --haystack-depth or
    /// on the table plane. Default: the home's calibration.yaml.
    #[arg(long, value_name = "FILE")]
    pub calibration: Option<PathBuf>,
}

/// A frame from a colour file and an optional 16-bit depth file of the same size.
fn read_frame_files(
    rgb: &std::path::Path,
    depth: Option<&std::path::Path>,
) -> Result<needle::data::Frame> {
    use needle::data::image_io;
    let limits = DecodeLimits::default();
    let img = image_io::read_rgb(rgb, &limits).map_err(|e| BadInput(e.to_string()))?;
    let depth = match depth {
        Some(p) => {
            let (w, h, d) =
                image_io::read_depth(p, &limits).map_err(|e| BadInput(e.to_string()))?;
            if (w, h) != img.dimensions() {
                bail!(BadInput(format!(
                    "{} is {w}x{h} but {} is {}x{}: depth and colour must be the same size",
                    p.display(),
                    rgb.display(),
                    img.width(),
                    img.height()
                )));
            }
            Some(d)
        }
        None => None,
    };
    Ok(needle::data::Frame { rgb: img, depth })
}

fn png_bytes(img: &image::DynamicImage) -> Result<Vec<u8>> {
    let mut out = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut out), image::ImageFormat::Png)
        .context("cannot encode the PNG")?;
    Ok(out)
}

/// An f32 as the nearest f64 with a few decimals (0.3, not 0.30000001192092896).
fn round_to(v: f32, per_unit: f64) -> f64 {
    (v as f64 * per_unit).round() / per_unit
}

pub(super) fn run(home: &Home, a: SegmentArgs) -> Result<()> {
    check_threshold(a.threshold)?;
    // Inputs first: a bad file is reported before a model is looked for.
    let needle_frame = read_frame_files(&a.needle, a.needle_depth.as_deref())?;
    let hay_frame = read_frame_files(&a.haystack, a.haystack_depth.as_deref())?;
    let dev = device()?;
    let model = runtime()?
        .block_on(infer::resolve_in(
            &home.dir,
            home.store.as_deref(),
            a.model.as_deref(),
            &BundledModel::Embedded,
            &dev,
        ))
        .map_err(infer_err)?;
    if model.needs_depth() && (needle_frame.depth.is_none() || hay_frame.depth.is_none()) {
        bail!(BadInput(
            "this model needs depth: pass --needle-depth and --haystack-depth (16-bit PNG, mm)"
                .into()
        ));
    }
    let calibration = load_calibration(home, a.calibration.as_deref())?;
    if let (Some(c), Some(path)) = (&calibration, &a.calibration) {
        // Given for this image: it must be this camera's.
        c.check_size(hay_frame.width(), hay_frame.height())
            .map_err(|e| BadInput(format!("{}: {e}", path.display())))?;
    }
    let prototype = model.prototype(&needle_frame, None).map_err(infer_err)?;
    let input = model.input(&hay_frame).map_err(infer_err)?;
    let mut answer = model
        .answer_in(&hay_frame, &input, &[&prototype], a.threshold)
        .map_err(infer_err)?
        .pop()
        .context("the model gave no answer")?;
    let (fw, fh) = (hay_frame.width(), hay_frame.height());
    let robot_frame = calibration.as_ref().map(|c| {
        let belief = needle::engine::locate::Belief {
            width: answer.belief.width,
            height: answer.belief.height,
            data: &answer.belief.data,
            threshold: a.threshold,
            point_instances: model.method().point_instances,
        };
        needle::engine::locate::locate(
            c,
            &hay_frame,
            (fw, fh),
            &mut answer.instances,
            Some(&belief),
        )
    });
    if let Some(e) = robot_frame.as_ref().and_then(|r| r.error.as_ref()) {
        // The home's calibration is another camera's: no millimetres, and why.
        eprintln!("needle: no millimetres: {e}");
    }
    let out = Output {
        height: fh,
        instances: answer.instances.iter().map(Shown::of).collect(),
        model: model.label(),
        robot_frame,
        threshold: round_to(a.threshold, 1000.0),
        width: fw,
    };
    let belief = infer::instances::belief_image(&answer.belief, (fw, fh));
    if let Some(p) = &a.mask_out {
        needle::data::write_atomic(
            p,
            &png_bytes(&image::DynamicImage::ImageLuma8(belief.clone()))?,
        )?;
    }
    if let Some(p) = &a.overlay_out {
        let b: Vec<f32> = belief.as_raw().iter().map(|&v| v as f32 / 255.0).collect();
        let mut img = tint(&hay_frame.rgb, &b, (fw as usize, fh as usize), [255, 0, 0]);
        let pts: Vec<(f32, f32)> = answer.instances.iter().map(|i| (i.x, i.y)).collect();
        let size = ((fw.max(fh) as f32 / 60.0).round() as i32).clamp(4, 40);
        draw_points(&mut img, &pts, size).map_err(|e| anyhow::anyhow!("{e}"))?;
        needle::data::write_atomic(p, &png_bytes(&image::DynamicImage::ImageRgb8(img))?)?;
    }
    if a.json {
        println!("{}", serde_json::to_string(&out)?);
    } else if out.instances.is_empty() {
        println!(
            "no instance of the part found in {} ({fw}x{fh})",
            a.haystack.display()
        );
    } else {
        println!(
            "{} instance(s) in {} ({fw}x{fh}), best first:",
            out.instances.len(),
            a.haystack.display()
        );
        for (k, i) in out.instances.iter().enumerate() {
            let mm = match (i.x_mm, i.y_mm, i.z_mm) {
                (Some(x), Some(y), Some(z)) => format!(", robot ({x}, {y}, {z}) mm"),
                _ => String::new(),
            };
            println!(
                "  {:>2}. pickup at ({}, {}){mm}, area {} px, score {}",
                k + 1,
                i.x,
                i.y,
                i.area,
                i.score
            );
        }
    }
    Ok(())
}

/// What `needle segment --json` prints (fields in the order scripts have always seen).
#[derive(Serialize)]
struct Output {
    height: u32,
    instances: Vec<Shown>,
    model: String,
    /// With a calibration: how the millimetres were found, or why there are none.
    #[serde(skip_serializing_if = "Option::is_none")]
    robot_frame: Option<needle::engine::locate::RobotFrame>,
    threshold: f64,
    width: u32,
}

/// One instance as printed: the pickup point to 0.01 px, the area to whole pixels, the
/// score and peak to 0.001.
#[derive(Serialize)]
struct Shown {
    area: f64,
    peak: f64,
    score: f64,
    x: f64,
    /// The pickup point in the robot's frame, mm (with a calibration).
    #[serde(skip_serializing_if = "Option::is_none")]
    x_mm: Option<f64>,
    y: f64,
    #[serde(skip_serializing_if = "Option::is_none")]
    y_mm: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    z_mm: Option<f64>,
}

impl Shown {
    fn of(i: &infer::Instance) -> Self {
        Self {
            area: (i.area as f64).round(),
            peak: round_to(i.peak, 1000.0),
            score: round_to(i.score, 1000.0),
            x: round_to(i.x, 100.0),
            x_mm: i.x_mm.map(|v| round_to(v, 10.0)),
            y: round_to(i.y, 100.0),
            y_mm: i.y_mm.map(|v| round_to(v, 10.0)),
            z_mm: i.z_mm.map(|v| round_to(v, 10.0)),
        }
    }
}
