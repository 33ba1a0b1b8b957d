//! A belief map becomes instances: the regions `domain::instances` finds above a threshold
//! (the rule the engine, `needle segment` and the evaluation's best point all use), and the
//! same regions in the frame's pixels (pickup point, area, score). Also the one mapping of
//! instances and maps between the network's, a reduced frame's and the full frame's pixels,
//! with one clamping rule ([`Instance::clamped`]). Pure; no tensors.

use serde::Serialize;

use crate::domain::geometry::Map;
use crate::domain::instances::{find_instances, Instance as Region, InstanceParams};

/// One found part, in the frame's pixels.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Instance {
    /// Pickup point (belief-weighted centroid).
    pub x: f32,
    pub y: f32,
    /// Area in frame pixels.
    pub area: f32,
    /// The region's mean belief, 0..1.
    pub score: f32,
    /// The region's highest belief, 0..1 (`needle segment --json` prints it; the robot
    /// API's answer does not carry it).
    #[serde(skip)]
    pub peak: f32,
    /// The pickup point in millimetres in the robot's base frame, when a calibration is
    /// known (`engine::locate` fills them; absent otherwise).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub x_mm: Option<f32>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub y_mm: Option<f32>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub z_mm: Option<f32>,
}

impl Instance {
    /// The one rule for where a point may lie in a `w × h` frame: inside its pixel grid,
    /// [0, w − 1] × [0, h − 1] (a method's sub-pixel offsets can step past an edge).
    pub fn clamped(self, (w, h): (u32, u32)) -> Self {
        let hi = |n: u32| (n.max(1) - 1) as f32;
        Self {
            x: self.x.clamp(0.0, hi(w)),
            y: self.y.clamp(0.0, hi(h)),
            ..self
        }
    }

    /// From the pixels of a frame of size `from` to those of the same view at size `to`
    /// (a frame reduced from a larger image back to the image), clamped there.
    pub fn rescaled(self, from: (u32, u32), to: (u32, u32)) -> Self {
        if from.0 == 0 || from.1 == 0 || from == to {
            return self.clamped(to);
        }
        let (sx, sy) = (to.0 as f32 / from.0 as f32, to.1 as f32 / from.1 as f32);
        Self {
            x: self.x * sx,
            y: self.y * sy,
            area: self.area * sx * sy,
            ..self
        }
        .clamped(to)
    }
}

/// A belief map as an 8-bit grey image at a frame's size (bilinear): for pictures and the
/// `--mask-out` file. A malformed map gives a black image.
pub fn belief_image(map: &Map, (w, h): (u32, u32)) -> image::GrayImage {
    let small = image::GrayImage::from_raw(
        map.width as u32,
        map.height as u32,
        map.data
            .iter()
            .map(|v| (v.clamp(0.0, 1.0) * 255.0).round() as u8)
            .collect(),
    );
    match small {
        Some(small) if map.width > 0 && map.height > 0 => {
            image::imageops::resize(&small, w, h, image::imageops::FilterType::Triangle)
        }
        _ => image::GrayImage::new(w, h),
    }
}

/// The regions of `map` above `threshold` in map pixels, best first (specks dropped, see
/// `InstanceParams::for_map`). Non-finite beliefs count as background; a malformed map
/// (its length is not width · height) has none.
pub fn regions(map: &Map, threshold: f32) -> Vec<Region> {
    let (w, h) = (map.width, map.height);
    if w == 0 || h == 0 || map.data.len() != w * h {
        return Vec::new();
    }
    let clean = Map {
        width: w,
        height: h,
        data: map
            .data
            .iter()
            .map(|v| if v.is_finite() { *v } else { 0.0 })
            .collect(),
    };
    let params = InstanceParams {
        threshold,
        ..InstanceParams::for_map(w, h)
    };
    find_instances(&clean, &params)
}

/// [`regions`] in the pixels of a `frame`-sized frame: `(sx, sy)` are map pixels per frame
/// pixel (the input's scale). A scale that is not positive gives no instances, never a
/// panic.
pub fn in_frame(
    map: &Map,
    threshold: f32,
    (sx, sy): (f32, f32),
    frame: (u32, u32),
) -> Vec<Instance> {
    if !(sx > 0.0 && sy > 0.0) {
        return Vec::new();
    }
    regions(map, threshold)
        .into_iter()
        .map(|i| {
            Instance {
                x: i.x / sx,
                y: i.y / sy,
                area: i.area as f32 / (sx * sy),
                score: i.score,
                peak: i.peak,
                x_mm: None,
                y_mm: None,
                z_mm: None,
            }
            .clamped(frame)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn map(w: usize, h: usize, data: Vec<f32>) -> Map {
        Map {
            width: w,
            height: h,
            data,
        }
    }

    #[test]
    fn regions_are_mapped_to_frame_pixels() {
        let (w, h) = (10, 6);
        let mut m = vec![0.0f32; w * h];
        // A 2x2 blob, heavier on its right column.
        m[w + 1] = 0.6;
        m[w + 2] = 1.0;
        m[2 * w + 1] = 0.6;
        m[2 * w + 2] = 1.0;
        let v = in_frame(&map(w, h, m), 0.5, (0.5, 0.5), (20, 12));
        assert_eq!(v.len(), 1);
        assert!((v[0].score - 0.8).abs() < 1e-6);
        assert_eq!(v[0].peak, 1.0);
        // Weighted x in map pixels: (0.6*1 + 1*2)*2 / 3.2 = 1.625 → frame = 3.25.
        assert!((v[0].x - 3.25).abs() < 1e-4, "{:?}", v[0]);
        assert!((v[0].y - 3.0).abs() < 1e-4);
        assert_eq!(v[0].area, 16.0);
        // The robot API's JSON keeps its four fields.
        let j = serde_json::to_value(v[0]).unwrap();
        assert_eq!(j.as_object().unwrap().len(), 4, "{j}");
    }

    #[test]
    fn hostile_maps_give_nothing_not_a_panic() {
        assert!(in_frame(&map(0, 0, vec![]), 0.5, (1.0, 1.0), (2, 2)).is_empty());
        assert!(in_frame(&map(2, 2, vec![1.0; 3]), 0.5, (1.0, 1.0), (2, 2)).is_empty());
        assert!(in_frame(&map(2, 2, vec![f32::NAN; 4]), 0.5, (1.0, 1.0), (2, 2)).is_empty());
        assert!(in_frame(&map(2, 2, vec![f32::INFINITY; 4]), 0.5, (1.0, 1.0), (2, 2)).is_empty());
        assert!(in_frame(&map(2, 2, vec![1.0; 4]), 0.5, (0.0, 1.0), (2, 2)).is_empty());
        // A single hot pixel is noise.
        assert!(in_frame(
            &map(2, 2, vec![0.0, 1.0, 0.0, 0.0]),
            0.5,
            (1.0, 1.0),
            (2, 2)
        )
        .is_empty());
    }

    #[test]
    fn points_are_clamped_into_the_frame_and_rescaled_with_their_area() {
        let i = Instance {
            x: 20.0,
            y: -1.5,
            area: 8.0,
            score: 0.9,
            peak: 0.8,
            x_mm: None,
            y_mm: None,
            z_mm: None,
        };
        let c = i.clamped((20, 10));
        assert_eq!((c.x, c.y), (19.0, 0.0));
        let r = Instance {
            x: 5.0,
            y: 2.5,
            ..i
        }
        .rescaled((20, 10), (40, 30));
        assert_eq!((r.x, r.y, r.area), (10.0, 7.5, 48.0));
        // Off the larger frame too: clamped there.
        let far = Instance { x: 30.0, ..i }.rescaled((20, 10), (40, 30));
        assert_eq!(far.x, 39.0);
        // The same size: only the clamp.
        assert_eq!(i.rescaled((20, 10), (20, 10)), c);
    }

    #[test]
    fn the_belief_image_is_the_map_at_the_frames_size() {
        let m = map(2, 1, vec![1.0, 0.0]);
        let img = belief_image(&m, (4, 2));
        assert_eq!(img.dimensions(), (4, 2));
        assert_eq!(img.get_pixel(0, 0).0, [255]);
        assert_eq!(img.get_pixel(3, 1).0, [0]);
        assert_eq!(
            belief_image(&map(2, 2, vec![1.0]), (3, 3)).dimensions(),
            (3, 3)
        );
    }
}
