//! Drawing labels onto images for people to look at: a stable colour per class, and the
//! label circles with a cross at each pickup point. Pixels only; no file IO.

use image::RgbImage;

use crate::domain::{Circle, ClassId};

/// Hand-picked for the 13 RoboCup@Work classes (ids in the paper's order), readable on
/// wood, grey and white tables; further classes get golden-angle hues.
const PALETTE: [[u8; 3]; 13] = [
    [230, 25, 75],   // Axis
    [60, 180, 75],   // Bearing
    [255, 225, 25],  // Bearing_Box
    [0, 130, 200],   // Distance_Tube
    [245, 130, 48],  // F20_20_B
    [145, 30, 180],  // F20_20_G
    [70, 240, 240],  // M20
    [240, 50, 230],  // M20_100
    [210, 245, 60],  // M30
    [250, 190, 212], // Motor
    [0, 128, 128],   // R20
    [170, 110, 40],  // S40_40_B
    [128, 0, 0],     // S40_40_G
];

/// A distinct colour per class, the same for a class every time.
pub fn class_color(class: ClassId) -> [u8; 3] {
    let i = class.index();
    if let Some(c) = PALETTE.get(i) {
        return *c;
    }
    let hue = (i as f32 * 0.618_034).fract() * 6.0;
    let (s, v) = (0.75, 0.95);
    let f = hue.fract();
    let (p, q, t) = (v * (1.0 - s), v * (1.0 - s * f), v * (1.0 - s * (1.0 - f)));
    let (r, g, b) = match hue as u32 {
        0 => (v, t, p),
        1 => (q, v, p),
        2 => (p, v, t),
        3 => (p, q, v),
        4 => (t, p, v),
        _ => (v, p, q),
    };
    [(r * 255.0) as u8, (g * 255.0) as u8, (b * 255.0) as u8]
}

/// A class's colour by its store id (store ids count from 1, the palette from 0): the one
/// mapping the terminal app, the web page and the pictures share.
pub fn store_class_color(class_id: i64) -> [u8; 3] {
    class_color(ClassId(
        class_id.saturating_sub(1).clamp(0, u32::MAX as i64) as u32,
    ))
}

/// `rgb` with a belief map (`size` = (w, h), row-major, 0..1) blended in `color`: alpha is
/// the belief times 0.6, so the image stays readable under a sure answer. A map of another
/// size than the image is sampled at the nearest cell; a malformed map (its length is not
/// w · h) leaves the image as it is; NaN counts as 0.
pub fn tint(rgb: &RgbImage, belief: &[f32], size: (usize, usize), color: [u8; 3]) -> RgbImage {
    let mut out = rgb.clone();
    let (mw, mh) = size;
    let (w, h) = rgb.dimensions();
    if mw == 0 || mh == 0 || belief.len() != mw * mh || w == 0 || h == 0 {
        return out;
    }
    for (x, y, p) in out.enumerate_pixels_mut() {
        let bx = ((x as usize * mw) / w as usize).min(mw - 1);
        let by = ((y as usize * mh) / h as usize).min(mh - 1);
        let a = belief[by * mw + bx];
        let a = if a.is_finite() {
            a.clamp(0.0, 1.0) * 0.6
        } else {
            0.0
        };
        if a > 0.0 {
            for (v, &c) in p.0.iter_mut().zip(&color) {
                *v = (*v as f32 * (1.0 - a) + c as f32 * a).round() as u8;
            }
        }
    }
    out
}

/// Each circle's outline in its class colour over a thin dark halo (readable on any
/// table), and a cross at the pickup point. Circles partly or wholly outside the image are
/// clipped; circles with non-finite values are skipped.
pub fn draw_circles(img: &mut RgbImage, circles: &[Circle]) {
    let (w, h) = img.dimensions();
    if w == 0 || h == 0 {
        return;
    }
    let t = (w as f32 / 320.0).clamp(1.0, 4.0);
    for c in circles {
        if !(c.x.is_finite() && c.y.is_finite() && c.radius.is_finite()) || c.radius <= 0.0 {
            continue;
        }
        let col = class_color(c.class);
        let r = c.radius.min(4.0 * (w + h) as f32);
        let arm = (r * 0.3).max(3.0);
        let reach = r + t + 2.0;
        let x0 = (c.x - reach).floor().max(0.0);
        let y0 = (c.y - reach).floor().max(0.0);
        let x1 = (c.x + reach).ceil().min(w as f32 - 1.0);
        let y1 = (c.y + reach).ceil().min(h as f32 - 1.0);
        if x1 < x0 || y1 < y0 {
            continue;
        }
        for y in y0 as u32..=y1 as u32 {
            for x in x0 as u32..=x1 as u32 {
                let (dx, dy) = (x as f32 - c.x, y as f32 - c.y);
                let ring = ((dx * dx + dy * dy).sqrt() - r).abs();
                let cross = if dx.abs() <= arm && dy.abs() <= arm {
                    dx.abs().min(dy.abs())
                } else {
                    f32::INFINITY
                };
                let d = ring.min(cross);
                let px = img.get_pixel_mut(x, y);
                // Coverage of the coloured stroke and of the halo around it.
                let core = (t * 0.5 + 0.5 - d).clamp(0.0, 1.0);
                let halo = (t * 0.5 + 1.5 - d).clamp(0.0, 1.0) * 0.6;
                for (o, &c) in px.0.iter_mut().zip(col.iter()) {
                    let v = *o as f32 * (1.0 - halo);
                    *o = (v + (c as f32 - v) * core).round().clamp(0.0, 255.0) as u8;
                }
            }
        }
    }
}

/// Crosses at the points (and a ring around the first one, the best), yellow for the best
/// and cyan for the rest, over a black core: pickup points for people. `size` is the
/// cross's half-width in pixels. Points off the image are clipped.
pub fn draw_points(img: &mut RgbImage, points: &[(f32, f32)], size: i32) -> Result<(), String> {
    use plotters::prelude::*;
    let (w, h) = img.dimensions();
    let buf: &mut [u8] = img.as_mut();
    let root = BitMapBackend::with_buffer(buf, (w, h)).into_drawing_area();
    let err = |e: DrawingAreaErrorKind<_>| e.to_string();
    for (k, &(x, y)) in points.iter().enumerate() {
        if !(x.is_finite() && y.is_finite()) {
            continue;
        }
        let p = (x.round() as i32, y.round() as i32);
        let color = if k == 0 {
            RGBColor(255, 255, 0)
        } else {
            RGBColor(0, 255, 255)
        };
        root.draw(&Cross::new(p, size, color.stroke_width(3)))
            .map_err(err)?;
        root.draw(&Cross::new(p, size, BLACK.stroke_width(1)))
            .map_err(err)?;
        if k == 0 {
            root.draw(&plotters::element::Circle::new(
                p,
                size + 4,
                color.stroke_width(2),
            ))
            .map_err(err)?;
        }
    }
    root.present().map_err(err)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tint_blends_where_the_belief_is() {
        let img = RgbImage::from_pixel(4, 2, image::Rgb([0, 0, 0]));
        let out = tint(&img, &[1.0, 0.0], (2, 1), [100, 200, 250]);
        assert_eq!(out.get_pixel(0, 0).0, [60, 120, 150]);
        assert_eq!(out.get_pixel(3, 1).0, [0, 0, 0]);
        // A map of the wrong size changes nothing.
        assert_eq!(tint(&img, &[1.0], (2, 1), [9, 9, 9]), img);
    }

    #[test]
    fn store_ids_count_from_one() {
        assert_eq!(store_class_color(1), class_color(ClassId(0)));
        assert_eq!(store_class_color(14), class_color(ClassId(13)));
        // Ids that no store gives (0, negative) take the first colour rather than panic.
        assert_eq!(store_class_color(0), class_color(ClassId(0)));
        assert_eq!(store_class_color(-5), class_color(ClassId(0)));
    }

    #[test]
    fn colours_are_distinct_and_stable() {
        let cols: Vec<[u8; 3]> = (0..40).map(|i| class_color(ClassId(i))).collect();
        for i in 0..13 {
            for j in 0..i {
                let d: i32 = (0..3)
                    .map(|c| (cols[i][c] as i32 - cols[j][c] as i32).abs())
                    .sum();
                assert!(d > 60, "{i} {j}");
            }
        }
        assert_eq!(class_color(ClassId(20)), cols[20]);
    }

    #[test]
    fn circles_draw_their_outline_and_cross_and_clip_safely() {
        let mut img = RgbImage::from_pixel(64, 48, image::Rgb([128, 128, 128]));
        let c = Circle {
            class: ClassId(3),
            x: 30.0,
            y: 20.0,
            radius: 10.0,
        };
        draw_circles(&mut img, &[c]);
        assert_eq!(img.get_pixel(40, 20).0, class_color(ClassId(3)));
        assert_eq!(img.get_pixel(30, 20).0, class_color(ClassId(3)));
        assert_eq!(img.get_pixel(35, 23).0, [128, 128, 128]);
        let odd = [
            Circle { x: -50.0, ..c },
            Circle {
                radius: f32::NAN,
                ..c
            },
            Circle { radius: 1e30, ..c },
            Circle {
                x: 1e9,
                y: -1e9,
                ..c
            },
        ];
        draw_circles(&mut img, &odd);
        draw_circles(&mut RgbImage::new(0, 0), &[c]);
    }
}
