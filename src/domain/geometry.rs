//! Masks from circles: the paper's approximate segmentation targets, rasterised on a grid.

use super::{Circle, ClassId};

/// A single-channel f32 map, row-major, `data.len() == width * height`.
#[derive(Debug, Clone, PartialEq)]
pub struct Map {
    pub width: usize,
    pub height: usize,
    pub data: Vec<f32>,
}

impl Map {
    pub fn zeros(width: usize, height: usize) -> Self {
        Self {
            width,
            height,
            data: vec![0.0; width * height],
        }
    }

    pub fn get(&self, x: usize, y: usize) -> f32 {
        self.data[y * self.width + x]
    }

    pub fn sum(&self) -> f32 {
        self.data.iter().sum()
    }
}

/// Class of every pixel after drawing the circles in order (later ones overwrite earlier
/// ones, as in the original labels), `None` where no circle covers the pixel.
pub fn class_map(circles: &[Circle], width: usize, height: usize) -> Vec<Option<ClassId>> {
    let mut out = vec![None; width * height];
    for c in circles {
        let (x0, x1, y0, y1) = bounds(c, width, height);
        for y in y0..y1 {
            for x in x0..x1 {
                if c.contains(x as f32, y as f32) {
                    out[y * width + x] = Some(c.class);
                }
            }
        }
    }
    out
}

/// 1 where the final class map shows a class accepted by `want`, else 0.
pub fn target_mask(
    circles: &[Circle],
    width: usize,
    height: usize,
    want: impl Fn(ClassId) -> bool,
) -> Map {
    let cm = class_map(circles, width, height);
    Map {
        width,
        height,
        data: cm
            .into_iter()
            .map(|c| match c {
                Some(c) if want(c) => 1.0,
                _ => 0.0,
            })
            .collect(),
    }
}

/// The mask of one circle alone (an "object mask" for the paper's accuracy).
pub fn disk_mask(circle: &Circle, width: usize, height: usize) -> Map {
    let mut m = Map::zeros(width, height);
    let (x0, x1, y0, y1) = bounds(circle, width, height);
    for y in y0..y1 {
        for x in x0..x1 {
            if circle.contains(x as f32, y as f32) {
                m.data[y * width + x] = 1.0;
            }
        }
    }
    m
}

fn bounds(c: &Circle, width: usize, height: usize) -> (usize, usize, usize, usize) {
    let clamp = |v: f32, hi: usize| v.max(0.0).min(hi as f32) as usize;
    (
        clamp((c.x - c.radius).floor(), width),
        clamp((c.x + c.radius).ceil() + 1.0, width),
        clamp((c.y - c.radius).floor(), height),
        clamp((c.y + c.radius).ceil() + 1.0, height),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn circle(class: u32, x: f32, y: f32, r: f32) -> Circle {
        Circle {
            class: ClassId(class),
            x,
            y,
            radius: r,
        }
    }

    #[test]
    fn radius_15_disk_has_the_codes_area() {
        // The original code's strict `< 15` disk on integer pixels covers about 700 pixels.
        let m = disk_mask(&circle(0, 100.0, 90.0, 15.0), 256, 192);
        let area = m.sum();
        assert!((690.0..=710.0).contains(&area), "area {area}");
    }

    #[test]
    fn later_circles_overwrite_earlier_ones() {
        let cs = [circle(1, 10.0, 10.0, 5.0), circle(2, 12.0, 10.0, 5.0)];
        let cm = class_map(&cs, 32, 32);
        assert_eq!(cm[10 * 32 + 12], Some(ClassId(2)));
        assert_eq!(cm[10 * 32 + 6], Some(ClassId(1)));
        assert_eq!(cm[0], None);
        let t = target_mask(&cs, 32, 32, |c| c == ClassId(1));
        assert_eq!(t.get(12, 10), 0.0);
        assert_eq!(t.get(6, 10), 1.0);
    }

    #[test]
    fn circles_at_the_border_are_clipped() {
        let m = disk_mask(&circle(0, 0.0, 0.0, 3.0), 8, 8);
        assert_eq!(m.get(0, 0), 1.0);
        assert!(m.sum() < 3.0 * 3.0 * std::f32::consts::PI);
    }
}
