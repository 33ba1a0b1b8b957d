//! Pickup points in millimetres in the robot's base frame: a segmentation's instances,
//! through the camera's calibration (`domain::camera`), with the frame's depth where it has
//! one (the median over the instance's own pixels, zeros ignored) and on the calibration's
//! table plane where it has none. Applies the geometry; owns none of it, and changes
//! nothing but the instances' `x_mm`, `y_mm`, `z_mm`.

use serde::Serialize;

use crate::data::Frame;
use crate::domain::camera::{median_depth, Calibration};
use crate::infer::Instance;

/// How a segmentation's millimetres were found (its `robot_frame` in JSON).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RobotFrame {
    /// `depth` (the frame's depth under each part) or `table_plane` (no depth: the ray
    /// through the pickup point meets the calibration's table).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub z_from: Option<&'static str>,
    /// Why there are no millimetres (the calibration does not fit this camera).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
}

/// The belief map an answer's instances were cut from (network resolution, covering the
/// whole frame) and the threshold that cut them.
#[derive(Debug, Clone, Copy)]
pub struct Belief<'a> {
    pub width: usize,
    pub height: usize,
    pub data: &'a [f32],
    pub threshold: f32,
    /// The method's instances are candidate points whose region in the map is only the
    /// label disc (compare, match): their own pixels are their extent in the frame
    /// (`infer::extent`), not the map's region.
    pub point_instances: bool,
}

/// The instance's own mask in the pixels of a `width` x `height` frame, row-major indices:
/// the connected region of belief above the threshold (8-connected, as
/// `domain::instances` cuts them) that holds the pickup point `(x, y)` (frame pixels).
/// The depth under a part must come from here, not from its circle, which takes in the
/// table beside a thin part. Empty when no region is at or right beside the pickup point
/// (the centroid of a ring-shaped part).
pub fn mask_pixels(b: &Belief, (x, y): (f32, f32), width: u32, height: u32) -> Vec<usize> {
    let (mw, mh) = (b.width, b.height);
    let (fw, fh) = (width as usize, height as usize);
    if mw == 0 || mh == 0 || fw == 0 || fh == 0 || b.data.len() != mw * mh {
        return Vec::new();
    }
    if !(x.is_finite() && y.is_finite()) {
        return Vec::new();
    }
    let on = |i: usize| b.data[i].is_finite() && b.data[i] > b.threshold;
    let (sx, sy) = (mw as f32 / fw as f32, mh as f32 / fh as f32);
    let (cx, cy) = (
        ((x * sx) as i64).clamp(0, mw as i64 - 1),
        ((y * sy) as i64).clamp(0, mh as i64 - 1),
    );
    // The pickup point's map pixel, or the nearest on pixel within two of it.
    let mut seed = None;
    let mut best = i64::MAX;
    for dy in -2i64..=2 {
        for dx in -2i64..=2 {
            let (px, py) = (cx + dx, cy + dy);
            if px < 0 || py < 0 || px >= mw as i64 || py >= mh as i64 {
                continue;
            }
            let i = py as usize * mw + px as usize;
            let d = dx * dx + dy * dy;
            if on(i) && d < best {
                best = d;
                seed = Some(i);
            }
        }
    }
    let Some(seed) = seed else {
        return Vec::new();
    };
    let mut inside = vec![false; mw * mh];
    inside[seed] = true;
    let mut stack = vec![seed];
    // The region's box in map pixels: only the frame pixels under it are looked at.
    let (mut x0, mut y0, mut x1, mut y1) = (mw, mh, 0, 0);
    while let Some(i) = stack.pop() {
        let (px, py) = ((i % mw) as i64, (i / mw) as i64);
        x0 = x0.min(px as usize);
        y0 = y0.min(py as usize);
        x1 = x1.max(px as usize);
        y1 = y1.max(py as usize);
        for dy in -1i64..=1 {
            for dx in -1i64..=1 {
                let (nx, ny) = (px + dx, py + dy);
                if nx < 0 || ny < 0 || nx >= mw as i64 || ny >= mh as i64 {
                    continue;
                }
                let j = ny as usize * mw + nx as usize;
                if !inside[j] && on(j) {
                    inside[j] = true;
                    stack.push(j);
                }
            }
        }
    }
    let mut out = Vec::new();
    let span = |lo: usize, hi: usize, s: f32, n: usize| {
        (
            (lo as f32 / s).floor() as usize,
            (((hi + 1) as f32 / s).ceil() as usize).min(n),
        )
    };
    let (fx0, fx1) = span(x0, x1, sx, fw);
    let (fy0, fy1) = span(y0, y1, sy, fh);
    for fy in fy0..fy1 {
        let my = ((fy as f32 + 0.5) * sy) as usize;
        let row = my.min(mh - 1) * mw;
        for fx in fx0..fx1 {
            let mx = (((fx as f32 + 0.5) * sx) as usize).min(mw - 1);
            if inside[row + mx] {
                out.push(fy * fw + fx);
            }
        }
    }
    out
}

/// The frame pixels of the disc of an instance's area (radius `sqrt(area / pi)`) around
/// its pickup point, row-major indices into a `width` x `height` frame: where the depth is
/// read when there is no belief map to cut the instance's own mask from.
pub fn instance_pixels(inst: &Instance, width: u32, height: u32) -> Vec<usize> {
    let (w, h) = (width as i64, height as i64);
    let r = (inst.area.max(1.0) as f64 / std::f64::consts::PI).sqrt();
    let (cx, cy) = (inst.x as f64, inst.y as f64);
    if !(cx.is_finite() && cy.is_finite() && r.is_finite()) {
        return Vec::new();
    }
    let (x0, x1) = (
        (cx - r).floor().max(0.0) as i64,
        ((cx + r).ceil() as i64).min(w - 1),
    );
    let (y0, y1) = (
        (cy - r).floor().max(0.0) as i64,
        ((cy + r).ceil() as i64).min(h - 1),
    );
    let mut out = Vec::new();
    for y in y0..=y1 {
        for x in x0..=x1 {
            let (dx, dy) = (x as f64 - cx, y as f64 - cy);
            if dx * dx + dy * dy <= r * r {
                out.push((y * w + x) as usize);
            }
        }
    }
    out
}

/// The robot-frame point of a pickup pixel: with `depth` (a frame's 16-bit millimetres,
/// `width` wide), the median of the readings at `pixels`; without, the table plane.
/// `None` when the depth has no reading there or the ray misses the table.
pub fn pickup_point(
    cal: &Calibration,
    (u, v): (f64, f64),
    depth: Option<&[u16]>,
    pixels: &[usize],
) -> Option<nalgebra::Point3<f64>> {
    match depth {
        Some(d) => {
            let z = median_depth(pixels.iter().filter_map(|&p| d.get(p).copied()))?;
            cal.point_at_depth(u, v, z)
        }
        None => cal.point_on_table(u, v),
    }
}

/// Fills the instances' millimetres from the calibration, the depth under each read over
/// its own mask in `belief` (the disc of its area where it has none there). `full` is the size the
/// instances' pixels are in (the camera's: it must be the calibration's); the frame may be
/// a reduction of it (an upload decoded smaller), its depth then read at the scaled place.
pub fn locate(
    cal: &Calibration,
    frame: &Frame,
    full: (u32, u32),
    instances: &mut [Instance],
    belief: Option<&Belief>,
) -> RobotFrame {
    if let Err(e) = cal.check_size(full.0, full.1) {
        return RobotFrame {
            z_from: None,
            error: Some(e.to_string()),
        };
    }
    let (w, h) = (frame.width(), frame.height());
    let depth = frame
        .depth
        .as_deref()
        .filter(|d| d.len() == (w as usize) * (h as usize));
    let (sx, sy) = (w as f32 / full.0 as f32, h as f32 / full.1 as f32);
    for inst in instances.iter_mut() {
        let scaled = Instance {
            x: inst.x * sx,
            y: inst.y * sy,
            area: inst.area * sx * sy,
            ..*inst
        };
        let pixels = match depth {
            Some(_) => {
                let own = match belief {
                    Some(b) if b.point_instances => crate::infer::extent::extent(
                        &frame.rgb,
                        (scaled.x, scaled.y),
                        crate::domain::Circle::default_radius(w),
                    )
                    .map(|e| e.pixels(w, h))
                    .unwrap_or_default(),
                    Some(b) => mask_pixels(b, (scaled.x, scaled.y), w, h),
                    None => Vec::new(),
                };
                if own.is_empty() {
                    instance_pixels(&scaled, w, h)
                } else {
                    own
                }
            }
            None => Vec::new(),
        };
        let p = pickup_point(cal, (inst.x as f64, inst.y as f64), depth, &pixels);
        let mm = |v: f64| ((v * 10.0).round() / 10.0) as f32;
        inst.x_mm = p.map(|p| mm(p.x));
        inst.y_mm = p.map(|p| mm(p.y));
        inst.z_mm = p.map(|p| mm(p.z));
    }
    RobotFrame {
        z_from: Some(if depth.is_some() {
            "depth"
        } else {
            "table_plane"
        }),
        error: None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::domain::camera::Intrinsics;

    fn inst(x: f32, y: f32, area: f32) -> Instance {
        Instance {
            x,
            y,
            area,
            score: 0.9,
            peak: 0.9,
            x_mm: None,
            y_mm: None,
            z_mm: None,
        }
    }

    #[test]
    fn instances_get_millimetres_from_depth_or_the_table() {
        let (w, h) = (160u32, 120u32);
        let cam = Intrinsics::ideal(w, h, 200.0, 80.0, 60.0).unwrap();
        let cal = Calibration::over_table(cam, nalgebra::Vector3::z(), 500.0).unwrap();
        // The table at 500 mm, a 30 mm block around (100, 40) with a hole in its readings.
        let mut depth = vec![500u16; (w * h) as usize];
        for y in 30..51 {
            for x in 90..111 {
                depth[y * w as usize + x] = if x == 100 { 0 } else { 470 };
            }
        }
        let rgb = image::RgbImage::new(w, h);
        let frame = Frame {
            rgb: rgb.clone(),
            depth: Some(depth),
        };
        let mut v = vec![inst(100.0, 40.0, 200.0), inst(20.0, 100.0, 50.0)];
        let rf = locate(&cal, &frame, (w, h), &mut v, None);
        assert_eq!(rf.z_from, Some("depth"));
        // 20 px right of the axis at 470 mm: 47 mm; 20 px up: +47 mm; 30 mm above.
        assert_eq!(
            (v[0].x_mm, v[0].y_mm, v[0].z_mm),
            (Some(47.0), Some(47.0), Some(30.0))
        );
        assert_eq!(v[1].z_mm, Some(0.0));
        // Without depth the table: the block's pixel lands on it, farther out.
        let flat = Frame { rgb, depth: None };
        let rf = locate(&cal, &flat, (w, h), &mut v, None);
        assert_eq!(rf.z_from, Some("table_plane"));
        assert_eq!((v[0].x_mm, v[0].z_mm), (Some(50.0), Some(0.0)));
        // Another camera size: no millimetres, and why.
        let rf = locate(&cal, &flat, (320, 240), &mut v, None);
        assert!(rf.error.unwrap().contains("for 160x120 images"));
    }

    #[test]
    fn no_depth_reading_gives_no_point() {
        let cam = Intrinsics::ideal(40, 30, 50.0, 20.0, 15.0).unwrap();
        let cal = Calibration::over_table(cam, nalgebra::Vector3::z(), 400.0).unwrap();
        let frame = Frame {
            rgb: image::RgbImage::new(40, 30),
            depth: Some(vec![0; 1200]),
        };
        let mut v = vec![inst(10.0, 10.0, 30.0)];
        locate(&cal, &frame, (40, 30), &mut v, None);
        assert_eq!(v[0].x_mm, None);
        // The disc of radius 2 at the corner: the quarter inside the frame.
        assert_eq!(instance_pixels(&inst(0.0, 0.0, 12.57), 40, 30).len(), 6);
    }

    /// A thin part (a bar 4 px wide, 40 mm above the table): its disc takes in mostly
    /// table, so the disc's median is the table's; its own mask gives the part's height.
    #[test]
    fn depth_comes_from_the_instances_own_mask_not_its_disc() {
        let (w, h) = (160u32, 120u32);
        let cam = Intrinsics::ideal(w, h, 200.0, 80.0, 60.0).unwrap();
        let cal = Calibration::over_table(cam, nalgebra::Vector3::z(), 500.0).unwrap();
        let mut depth = vec![500u16; (w * h) as usize];
        // The belief map at half the frame's resolution, the bar on in it.
        let (mw, mh) = (80usize, 60usize);
        let mut belief = vec![0.0f32; mw * mh];
        for y in 20..80usize {
            for x in 58..62usize {
                depth[y * w as usize + x] = 460;
                belief[(y / 2) * mw + x / 2] = 0.9;
            }
        }
        // Another part elsewhere, not connected: not part of this mask.
        belief[5 * mw + 5] = 0.9;
        let frame = Frame {
            rgb: image::RgbImage::new(w, h),
            depth: Some(depth),
        };
        let b = Belief {
            width: mw,
            height: mh,
            data: &belief,
            threshold: 0.5,
            point_instances: false,
        };
        let own = mask_pixels(&b, (60.0, 50.0), w, h);
        assert_eq!(own.len(), 4 * 60);
        assert!(own.iter().all(|p| (58..62).contains(&(p % w as usize))));
        let mut v = vec![inst(60.0, 50.0, 240.0)];
        locate(&cal, &frame, (w, h), &mut v, Some(&b));
        assert_eq!(v[0].z_mm, Some(40.0));
        // The disc of the same area: the table's height.
        locate(&cal, &frame, (w, h), &mut v, None);
        assert_eq!(v[0].z_mm, Some(0.0));
        // A pickup point off every region: no mask (the disc is used).
        assert!(mask_pixels(&b, (150.0, 110.0), w, h).is_empty());

        // A point method (compare, match): the map holds only label discs, so the bar's
        // own pixels come from the frame (the dark bar on the grey table), and its height
        // is still the bar's.
        let mut rgb = image::RgbImage::from_pixel(w, h, image::Rgb([128, 128, 128]));
        for y in 20..80u32 {
            for x in 58..62u32 {
                rgb.put_pixel(x, y, image::Rgb([30, 30, 30]));
            }
        }
        let frame = Frame { rgb, ..frame };
        let disc = crate::infer::compare::paint(&[(30.0, 25.0, 0.9)], 5.0, mw, mh);
        let discs = Belief {
            data: &disc.data,
            point_instances: true,
            ..b
        };
        let mut v = vec![inst(60.0, 50.0, 240.0)];
        locate(&cal, &frame, (w, h), &mut v, Some(&discs));
        assert_eq!(v[0].z_mm, Some(40.0));
        // Read from the disc instead, the table's height.
        let as_region = Belief {
            point_instances: false,
            ..discs
        };
        locate(&cal, &frame, (w, h), &mut v, Some(&as_region));
        assert_eq!(v[0].z_mm, Some(0.0));
    }
}
