//! Instances from a belief map: connected regions above a threshold, each with a
//! belief-weighted centroid (the pickup point), its area and a score, in frame pixels.
//!
//! A small stand-in, behind the one function [`instances`]: the evaluation branch brings
//! `domain::instances`, which replaces it at merge.

use serde::Serialize;

/// One found part, in the frame's pixels.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Instance {
    /// Pickup point (belief-weighted centroid).
    pub x: f32,
    pub y: f32,
    /// Area in frame pixels.
    pub area: f32,
    /// The region's peak belief, 0..1.
    pub score: f32,
}

/// Regions smaller than this many map pixels are noise.
const MIN_PIXELS: usize = 2;

/// Connected (8-neighbour) regions of `map` (`w × h`, row-major) with belief ≥ `threshold`,
/// best score first; `sx`, `sy` are map pixels per frame pixel. Non-finite values count as
/// background.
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
    let on = |i: usize| map[i].is_finite() && map[i] >= threshold;
    let mut seen = vec![false; w * h];
    let mut out = Vec::new();
    let mut stack = Vec::new();
    for start in 0..w * h {
        if seen[start] || !on(start) {
            continue;
        }
        seen[start] = true;
        stack.push(start);
        let (mut n, mut mass, mut mx, mut my, mut peak) = (0usize, 0f64, 0f64, 0f64, 0f32);
        while let Some(i) = stack.pop() {
            let (x, y) = (i % w, i / w);
            let b = map[i];
            n += 1;
            mass += b as f64;
            mx += b as f64 * x as f64;
            my += b as f64 * y as f64;
            peak = peak.max(b);
            for dy in -1i64..=1 {
                for dx in -1i64..=1 {
                    let (nx, ny) = (x as i64 + dx, y as i64 + dy);
                    if (dx, dy) == (0, 0) || nx < 0 || ny < 0 || nx >= w as i64 || ny >= h as i64 {
                        continue;
                    }
                    let j = ny as usize * w + nx as usize;
                    if !seen[j] && on(j) {
                        seen[j] = true;
                        stack.push(j);
                    }
                }
            }
        }
        if n < MIN_PIXELS || mass <= 0.0 {
            continue;
        }
        out.push(Instance {
            x: (mx / mass) as f32 / sx,
            y: (my / mass) as f32 / sy,
            area: n as f32 / (sx * sy),
            score: peak.clamp(0.0, 1.0),
        });
    }
    out.sort_by(|a, b| b.score.total_cmp(&a.score).then(b.area.total_cmp(&a.area)));
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn two_blobs_give_two_instances_with_weighted_centroids() {
        let (w, h) = (10, 6);
        let mut m = vec![0.0f32; w * h];
        // Blob A: 2x2 at (1..3, 1..3), heavier on the right column.
        m[w + 1] = 0.6;
        m[w + 2] = 1.0;
        m[2 * w + 1] = 0.6;
        m[2 * w + 2] = 1.0;
        // Blob B: 1x3 at x = 7, y = 2..5.
        for y in 2..5 {
            m[y * w + 7] = 0.8;
        }
        let v = instances(&m, w, h, 0.5, 0.5, 0.5);
        assert_eq!(v.len(), 2);
        assert_eq!(v[0].score, 1.0);
        // Weighted x in map pixels: (0.6*1 + 1*2)*2 / 3.2 = 1.625 → frame = 3.25.
        assert!((v[0].x - 3.25).abs() < 1e-4, "{:?}", v[0]);
        assert!((v[0].y - 3.0).abs() < 1e-4);
        assert_eq!(v[0].area, 16.0);
        assert!((v[1].x - 14.0).abs() < 1e-4 && (v[1].y - 6.0).abs() < 1e-4);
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
