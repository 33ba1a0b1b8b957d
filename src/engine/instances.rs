//! Instances from a belief map in frame pixels: the regions `domain::instances` finds (the
//! same rule `needle segment` and the evaluation use), with their pickup points, areas and
//! scores mapped from map pixels to the frame's.

use serde::Serialize;

use crate::domain::geometry::Map;
use crate::domain::instances::{find_instances, InstanceParams};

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
}

/// The regions of `map` (`w × h`, row-major) above `threshold`, best first; `sx`, `sy` are
/// map pixels per frame pixel. A malformed map gives no instances, never a panic.
pub fn instances(
    map: &[f32],
    w: usize,
    h: usize,
    threshold: f32,
    sx: f32,
    sy: f32,
) -> Vec<Instance> {
    if w == 0 || h == 0 || map.len() != w * h || !(sx > 0.0 && sy > 0.0) {
        return Vec::new();
    }
    let m = Map {
        width: w,
        height: h,
        data: map
            .iter()
            .map(|v| if v.is_finite() { *v } else { 0.0 })
            .collect(),
    };
    let params = InstanceParams {
        threshold,
        ..InstanceParams::for_map(w, h)
    };
    find_instances(&m, &params)
        .into_iter()
        .map(|i| Instance {
            x: i.x / sx,
            y: i.y / sy,
            area: i.area as f32 / (sx * sy),
            score: i.score,
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn regions_are_mapped_to_frame_pixels() {
        let (w, h) = (10, 6);
        let mut m = vec![0.0f32; w * h];
        // A 2x2 blob, heavier on its right column.
        m[w + 1] = 0.6;
        m[w + 2] = 1.0;
        m[2 * w + 1] = 0.6;
        m[2 * w + 2] = 1.0;
        let v = instances(&m, w, h, 0.5, 0.5, 0.5);
        assert_eq!(v.len(), 1);
        assert!((v[0].score - 0.8).abs() < 1e-6);
        // Weighted x in map pixels: (0.6*1 + 1*2)*2 / 3.2 = 1.625 → frame = 3.25.
        assert!((v[0].x - 3.25).abs() < 1e-4, "{:?}", v[0]);
        assert!((v[0].y - 3.0).abs() < 1e-4);
        assert_eq!(v[0].area, 16.0);
    }

    #[test]
    fn hostile_maps_give_nothing_not_a_panic() {
        assert!(instances(&[], 0, 0, 0.5, 1.0, 1.0).is_empty());
        assert!(instances(&[1.0; 3], 2, 2, 0.5, 1.0, 1.0).is_empty());
        assert!(instances(&[f32::NAN; 4], 2, 2, 0.5, 1.0, 1.0).is_empty());
        assert!(instances(&[1.0; 4], 2, 2, 0.5, 0.0, 1.0).is_empty());
        // A single hot pixel is noise.
        assert!(instances(&[0.0, 1.0, 0.0, 0.0], 2, 2, 0.5, 1.0, 1.0).is_empty());
    }
}
