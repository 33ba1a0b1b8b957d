//! `needle segment`: one-shot segmentation of two files through `infer` (the model from
//! `infer::resolve`): pickup points and scores, in millimetres in the robot's frame with a
//! calibration (`engine::locate`), optionally the belief map and an overlay.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::Args;

use needle::data::draw::tint;
use needle::data::image_io::DecodeLimits;
use needle::infer::{self, BundledModel};

use super::{check_threshold, device, infer_err, load_calibration, runtime, BadInput, Home};

#[derive(Args, Debug)]
pub struct SegmentArgs {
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
    if let (Some(c), Some(_)) = (&calibration, &a.calibration) {
        // Given for this image: it must be this camera's.
        c.check_size(hay_frame.width(), hay_frame.height())
            .map_err(|e| {
                BadInput(format!(
                    "{}: {e}",
                    a.calibration
                        .as_ref()
                        .map(|p| p.display().to_string())
                        .unwrap_or_default()
                ))
            })?;
    }
    let prototype = model.prototype(&needle_frame, None).map_err(infer_err)?;
    let input = model.input(&hay_frame).map_err(infer_err)?;
    let mut answer = model
        .answer(&input, &[&prototype], a.threshold)
        .map_err(infer_err)?
        .pop()
        .context("the model gave no answer")?;
    let robot_frame = calibration.as_ref().map(|c| {
        let full = (hay_frame.width(), hay_frame.height());
        let belief = needle::engine::locate::Belief {
            width: answer.belief.width,
            height: answer.belief.height,
            data: &answer.belief.data,
            threshold: a.threshold,
        };
        needle::engine::locate::locate(c, &hay_frame, full, &mut answer.instances, Some(&belief))
    });
    if let Some(e) = robot_frame.as_ref().and_then(|r| r.error.as_ref()) {
        // The home's calibration is another camera's: no millimetres, and why.
        eprintln!("needle: no millimetres: {e}");
    }
    let map = &answer.belief;
    let (w, h) = (map.width, map.height);
    let (fw, fh) = (hay_frame.width(), hay_frame.height());
    let instances: Vec<serde_json::Value> = answer
        .instances
        .iter()
        .map(|i| {
            let mut v = serde_json::json!({
                "x": round_to(i.x.clamp(0.0, fw as f32 - 1.0), 100.0),
                "y": round_to(i.y.clamp(0.0, fh as f32 - 1.0), 100.0),
                "area": (i.area as f64).round(),
                "score": round_to(i.score, 1000.0),
                "peak": round_to(i.peak, 1000.0),
            });
            if let (Some(x), Some(y), Some(z)) = (i.x_mm, i.y_mm, i.z_mm) {
                v["x_mm"] = serde_json::json!(round_to(x, 10.0));
                v["y_mm"] = serde_json::json!(round_to(y, 10.0));
                v["z_mm"] = serde_json::json!(round_to(z, 10.0));
            }
            v
        })
        .collect();
    // The belief map at the haystack's size.
    let small = image::GrayImage::from_raw(
        w as u32,
        h as u32,
        map.data
            .iter()
            .map(|v| (v.clamp(0.0, 1.0) * 255.0).round() as u8)
            .collect(),
    )
    .context("belief map buffer")?;
    let big = image::imageops::resize(&small, fw, fh, image::imageops::FilterType::Triangle);
    if let Some(p) = &a.mask_out {
        needle::data::write_atomic(
            p,
            &png_bytes(&image::DynamicImage::ImageLuma8(big.clone()))?,
        )?;
    }
    if let Some(p) = &a.overlay_out {
        let belief: Vec<f32> = big.as_raw().iter().map(|&v| v as f32 / 255.0).collect();
        let mut img = tint(
            &hay_frame.rgb,
            &belief,
            (fw as usize, fh as usize),
            [255, 0, 0],
        );
        let pts: Vec<(f32, f32)> = instances
            .iter()
            .filter_map(|i| Some((i["x"].as_f64()? as f32, i["y"].as_f64()? as f32)))
            .collect();
        let size = ((fw.max(fh) as f32 / 60.0).round() as i32).clamp(4, 40);
        needle::eval::report::draw_points(&mut img, &pts, size)
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        needle::data::write_atomic(p, &png_bytes(&image::DynamicImage::ImageRgb8(img))?)?;
    }
    if a.json {
        let mut out = serde_json::json!({
            "model": model.label(),
            "width": fw,
            "height": fh,
            "threshold": round_to(a.threshold, 1000.0),
            "instances": instances,
        });
        if let Some(rf) = &robot_frame {
            out["robot_frame"] = serde_json::to_value(rf)?;
        }
        println!("{out}");
    } else if instances.is_empty() {
        println!(
            "no instance of the part found in {} ({fw}x{fh})",
            a.haystack.display()
        );
    } else {
        println!(
            "{} instance(s) in {} ({fw}x{fh}), best first:",
            instances.len(),
            a.haystack.display()
        );
        for (k, i) in instances.iter().enumerate() {
            let mm = match (i.get("x_mm"), i.get("y_mm"), i.get("z_mm")) {
                (Some(x), Some(y), Some(z)) => format!(", robot ({x}, {y}, {z}) mm"),
                _ => String::new(),
            };
            println!(
                "  {:>2}. pickup at ({}, {}){mm}, area {} px, score {}",
                k + 1,
                i["x"],
                i["y"],
                i["area"],
                i["score"]
            );
        }
    }
    Ok(())
}
