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
