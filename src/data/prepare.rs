//! Turning a frame of any size into the network's input size: colour resized with a
//! triangle filter, depth resized and stretched per image to 0..255 (what the authors'
//! preprocessing effectively did), and the scale factors to map labels and answers
//! between the frame's pixels and the network's.

use image::imageops::{self, FilterType};
use image::RgbImage;

use super::Frame;
use crate::domain::Circle;

/// A frame at network resolution.
#[derive(Debug, Clone)]
pub struct Prepared {
    pub width: usize,
    pub height: usize,
    /// HWC u8, `width * height * 3`.
    pub rgb: Vec<u8>,
    /// HW, stretched to 0..255 over the valid (non-zero) readings; holes become 0.
    pub depth: Option<Vec<f32>>,
    /// Network pixels per frame pixel, x and y.
    pub sx: f32,
    pub sy: f32,
}

impl Prepared {
    /// A circle from frame pixels to network pixels.
    pub fn to_net(&self, c: &Circle) -> Circle {
        c.scaled(self.sx, self.sy)
    }

    /// A point from network pixels back to frame pixels.
    pub fn to_frame(&self, x: f32, y: f32) -> (f32, f32) {
        (x / self.sx, y / self.sy)
    }
}

pub fn prepare(frame: &Frame, width: usize, height: usize) -> Prepared {
    let (fw, fh) = (frame.width(), frame.height());
    let rgb: RgbImage = if (fw as usize, fh as usize) == (width, height) {
        frame.rgb.clone()
    } else {
        imageops::resize(
            &frame.rgb,
            width as u32,
            height as u32,
            FilterType::Triangle,
        )
    };
    let depth = frame
        .depth
        .as_ref()
        .filter(|d| d.len() == (fw * fh) as usize)
        .map(|d| stretch(&resize_depth(d, fw as usize, fh as usize, width, height)));
    Prepared {
        width,
        height,
        rgb: rgb.into_raw(),
        depth,
        sx: width as f32 / fw as f32,
        sy: height as f32 / fh as f32,
    }
}

/// The frame resized as [`prepare`] resizes it (colour by the same filter, depth by the same
/// hole-aware rule), still a frame: [`prepare`] of the result at the same size gives exactly
/// what it gives of the original. What the engine keeps of a needle image: its copy at the
/// model's input size, not the full frame.
pub fn resize_frame(frame: &Frame, width: usize, height: usize) -> Frame {
    let (fw, fh) = (frame.width(), frame.height());
    if (fw as usize, fh as usize) == (width, height) {
        return frame.clone();
    }
    let rgb = imageops::resize(
        &frame.rgb,
        width as u32,
        height as u32,
        FilterType::Triangle,
    );
    let depth = frame
        .depth
        .as_ref()
        .filter(|d| d.len() == (fw * fh) as usize)
        .map(|d| resize_depth(d, fw as usize, fh as usize, width, height));
    Frame { rgb, depth }
}

/// Nearest-neighbour resize that prefers a valid reading: averaging across a hole (0)
/// would invent depths that no surface has.
fn resize_depth(d: &[u16], fw: usize, fh: usize, w: usize, h: usize) -> Vec<u16> {
    let mut out = vec![0u16; w * h];
    for y in 0..h {
        let y0 = y * fh / h;
        let y1 = (((y + 1) * fh).div_ceil(h)).clamp(y0 + 1, fh);
        for x in 0..w {
            let x0 = x * fw / w;
            let x1 = (((x + 1) * fw).div_ceil(w)).clamp(x0 + 1, fw);
            let (mut sum, mut n) = (0u64, 0u64);
            for yy in y0..y1 {
                for &v in &d[yy * fw + x0..yy * fw + x1] {
                    if v > 0 {
                        sum += v as u64;
                        n += 1;
                    }
                }
            }
            out[y * w + x] = sum.checked_div(n).unwrap_or(0) as u16;
        }
    }
    out
}

fn stretch(d: &[u16]) -> Vec<f32> {
    let valid = d.iter().copied().filter(|&v| v > 0);
    let (lo, hi) = valid.fold((u16::MAX, 0u16), |(lo, hi), v| (lo.min(v), hi.max(v)));
    if lo > hi {
        return vec![0.0; d.len()];
    }
    let span = (hi - lo).max(1) as f32;
    // Near is bright: the table is the farthest surface, so parts stand out above it.
    d.iter()
        .map(|&v| {
            if v == 0 {
                0.0
            } else {
                255.0 * (hi - v) as f32 / span
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_frame_kept_at_the_network_size_prepares_exactly_as_the_original() {
        let rgb = RgbImage::from_fn(641, 479, |x, y| {
            image::Rgb([
                (x * 7 % 256) as u8,
                (y * 3 % 256) as u8,
                ((x ^ y) % 256) as u8,
            ])
        });
        let depth: Vec<u16> = (0..641 * 479)
            .map(|i| {
                if i % 11 == 0 {
                    0
                } else {
                    500 + (i % 300) as u16
                }
            })
            .collect();
        let frame = Frame {
            rgb,
            depth: Some(depth),
        };
        for (w, h) in [(256, 192), (128, 96), (700, 500)] {
            let kept = resize_frame(&frame, w, h);
            assert_eq!((kept.width() as usize, kept.height() as usize), (w, h));
            let (a, b) = (prepare(&frame, w, h), prepare(&kept, w, h));
            assert_eq!(a.rgb, b.rgb, "{w}x{h}");
            assert_eq!(a.depth, b.depth, "{w}x{h}");
        }
    }

    #[test]
    fn resizes_and_maps_points_both_ways() {
        let frame = Frame {
            rgb: RgbImage::from_pixel(640, 480, image::Rgb([1, 2, 3])),
            depth: Some(vec![600; 640 * 480]),
        };
        let p = prepare(&frame, 256, 192);
        assert_eq!(p.rgb.len(), 256 * 192 * 3);
        assert_eq!((p.sx, p.sy), (0.4, 0.4));
        let (x, y) = p.to_frame(100.0, 50.0);
        assert!((x - 250.0).abs() < 1e-4 && (y - 125.0).abs() < 1e-4);
        let c = p.to_net(&Circle {
            class: crate::domain::ClassId(0),
            x: 320.0,
            y: 240.0,
            radius: 37.5,
        });
        assert!((c.x - 128.0).abs() < 1e-4 && (c.radius - 15.0).abs() < 1e-4);
    }

    #[test]
    fn depth_stretch_ignores_holes_and_puts_near_high() {
        let mut d = vec![600u16; 16];
        d[0] = 0;
        d[5] = 560;
        let s = stretch(&d);
        assert_eq!(s[0], 0.0);
        assert_eq!(s[5], 255.0);
        assert_eq!(s[1], 0.0);
        let r = resize_depth(&[0, 10, 0, 30], 2, 2, 1, 1);
        assert_eq!(r, vec![20]);
    }
}

/// The part of `frame` inside the box (x, y, width, height), which must lie inside it:
/// colour and, where present, depth.
pub fn crop(frame: &Frame, x: u32, y: u32, width: u32, height: u32) -> Frame {
    let rgb = imageops::crop_imm(&frame.rgb, x, y, width, height).to_image();
    let full = (frame.width() * frame.height()) as usize;
    let depth = frame.depth.as_ref().filter(|d| d.len() == full).map(|d| {
        let w = frame.width() as usize;
        let mut out = Vec::with_capacity((width * height) as usize);
        for row in y..y + height {
            let r = row as usize * w;
            out.extend_from_slice(&d[r + x as usize..r + (x + width) as usize]);
        }
        out
    });
    Frame { rgb, depth }
}

/// A needle cropped around its part, as an operator draws a box around the part when they
/// capture a prototype: a box of `factor` circle diameters in height (at most the frame's),
/// of the network's aspect ratio (`aspect` = width / height), centred on the circle. Where
/// the box leaves the frame the nearest edge pixel is repeated: the part stays at the
/// crop's centre, which the similarity gate's prototype pooling relies on. Returns the crop
/// and the circle in the crop's pixels.
pub fn crop_around(frame: &Frame, circle: &Circle, factor: f32, aspect: f32) -> (Frame, Circle) {
    let (fw, fh) = (frame.width() as f32, frame.height() as f32);
    let aspect = if aspect.is_finite() && aspect > 0.0 {
        aspect
    } else {
        4.0 / 3.0
    };
    let mut h = (factor.max(0.5) * 2.0 * circle.radius).max(8.0).min(fh);
    let mut w = h * aspect;
    if w > fw {
        w = fw;
        h = (w / aspect).min(fh);
    }
    let (w, h) = (w.round().max(1.0), h.round().max(1.0));
    let x0 = (circle.x - w / 2.0).round();
    let y0 = (circle.y - h / 2.0).round();
    let inside = x0 >= 0.0 && y0 >= 0.0 && x0 + w <= fw && y0 + h <= fh;
    let out = if inside {
        crop(frame, x0 as u32, y0 as u32, w as u32, h as u32)
    } else {
        let (xi, yi, w, h) = (x0 as i64, y0 as i64, w as u32, h as u32);
        let (fwi, fhi) = (frame.width() as i64, frame.height() as i64);
        let at = |i: u32, j: u32| {
            (
                (xi + i as i64).clamp(0, fwi - 1) as u32,
                (yi + j as i64).clamp(0, fhi - 1) as u32,
            )
        };
        let rgb = RgbImage::from_fn(w, h, |i, j| {
            let (x, y) = at(i, j);
            *frame.rgb.get_pixel(x, y)
        });
        let full = (frame.width() * frame.height()) as usize;
        let depth = frame.depth.as_ref().filter(|d| d.len() == full).map(|d| {
            let mut out = Vec::with_capacity((w * h) as usize);
            for j in 0..h {
                for i in 0..w {
                    let (x, y) = at(i, j);
                    out.push(d[(y * frame.width() + x) as usize]);
                }
            }
            out
        });
        Frame { rgb, depth }
    };
    let c = Circle {
        x: circle.x - x0,
        y: circle.y - y0,
        ..*circle
    };
    (out, c)
}

#[cfg(test)]
mod crop_tests {
    use super::*;
    use crate::domain::ClassId;

    fn frame(w: u32, h: u32) -> Frame {
        Frame {
            rgb: RgbImage::from_fn(w, h, |x, y| image::Rgb([x as u8, y as u8, 0])),
            depth: Some((0..w * h).map(|i| i as u16).collect()),
        }
    }

    #[test]
    fn crops_keep_the_aspect_and_stay_inside() {
        let f = frame(640, 480);
        let c = Circle {
            class: ClassId(2),
            x: 320.0,
            y: 240.0,
            radius: 20.0,
        };
        let (out, cc) = crop_around(&f, &c, 3.0, 4.0 / 3.0);
        assert_eq!(out.rgb.dimensions(), (160, 120));
        assert_eq!(
            (cc.x, cc.y, cc.radius, cc.class),
            (80.0, 60.0, 20.0, ClassId(2))
        );
        // The crop's pixels are the frame's.
        assert_eq!(out.rgb.get_pixel(0, 0).0, [240, 180, 0]);
        assert_eq!(out.depth.as_ref().unwrap()[0], (180 * 640 + 240) as u16);
        // Near a corner the box stays centred on the circle; outside the frame the nearest
        // edge pixel repeats (colour and depth).
        let corner = Circle {
            x: 5.0,
            y: 470.0,
            ..c
        };
        let (out, cc) = crop_around(&f, &corner, 3.0, 4.0 / 3.0);
        assert_eq!(out.rgb.dimensions(), (160, 120));
        assert_eq!((cc.x, cc.y), (80.0, 60.0));
        // Box origin (-75, 410): column 0 repeats x = 0; rows past 479 repeat row 479.
        assert_eq!(out.rgb.get_pixel(0, 0).0, [0, (410 % 256) as u8, 0]);
        assert_eq!(out.rgb.get_pixel(159, 119).0, [84, (479 % 256) as u8, 0]);
        let d = out.depth.as_ref().unwrap();
        assert_eq!(d[0], (410 * 640) as u16);
        assert_eq!(d[119 * 160 + 159], (479 * 640 + 84) as u16);
        // A box bigger than the frame is the whole frame.
        let (out, _) = crop_around(&frame(64, 48), &c, 50.0, 4.0 / 3.0);
        assert_eq!(out.rgb.dimensions(), (64, 48));
    }
}
