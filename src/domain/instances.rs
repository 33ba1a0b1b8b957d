//! Instances of the wanted part in a belief map: the connected regions (8-connectivity) of
//! pixels whose belief is strictly above a threshold, each with a pickup point, an area
//! and a score. Pure: map pixels in, map pixels out; mapping the points back to a source
//! image's pixels is the caller's job (its scale factors). No instance is a valid answer.
//!
//! Ranking (best first): by `mean · √area`, the region's mean belief weighted by the
//! square root of its area, so that a large confident region beats a small one but a
//! faint sprawling region does not win by size alone; ties by the peak, then by position
//! (row-major order of the region's first pixel), so the order is deterministic.

use serde::{Deserialize, Serialize};

use super::geometry::Map;

/// How instances are cut out of a map.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct InstanceParams {
    /// A pixel belongs to a region when its belief is strictly above this (default 0.5).
    pub threshold: f32,
    /// Regions smaller than this many pixels are specks and are dropped.
    pub min_area: usize,
}

/// The default threshold: the hard IoU's 0.5.
pub const DEFAULT_THRESHOLD: f32 = 0.5;

impl InstanceParams {
    /// The defaults for a map of this size: threshold 0.5; specks below 1/2000 of the map
    /// (24 px at 256x192, 6 px at 128x96, at least 2 px) are dropped. A label circle covers
    /// about 1/70 of the map.
    pub fn for_map(width: usize, height: usize) -> Self {
        Self {
            threshold: DEFAULT_THRESHOLD,
            min_area: (width * height / 2000).max(2),
        }
    }
}

/// One region of the map.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Instance {
    /// Pickup point: the belief-weighted centroid of the region, in map pixels.
    pub x: f32,
    pub y: f32,
    /// Pixels in the region.
    pub area: usize,
    /// Mean belief in the region (0..1): the instance's score.
    pub score: f32,
    /// Highest belief in the region.
    pub peak: f32,
    /// Bounding box in map pixels, inclusive: (x0, y0, x1, y1).
    pub bbox: (usize, usize, usize, usize),
}

impl Instance {
    /// The ranking key: `score · √area`.
    pub fn rank(&self) -> f32 {
        self.score * (self.area as f32).sqrt()
    }
}

/// Every instance in `map`, best first. NaN beliefs count as background. A map whose
/// length does not match its size is read over the pixels it has.
pub fn find_instances(map: &Map, params: &InstanceParams) -> Vec<Instance> {
    let (w, h) = (map.width, map.height);
    let n = (w * h).min(map.data.len());
    if w == 0 || h == 0 {
        return Vec::new();
    }
    let on = |i: usize| i < n && map.data[i] > params.threshold;
    let mut seen = vec![false; n];
    let mut stack = Vec::new();
    let mut found: Vec<(usize, Instance)> = Vec::new();
    for start in 0..n {
        if seen[start] || !on(start) {
            continue;
        }
        seen[start] = true;
        stack.push(start);
        let (mut area, mut sum, mut sx, mut sy, mut peak) = (0usize, 0f64, 0f64, 0f64, 0f32);
        let (mut x0, mut y0, mut x1, mut y1) = (usize::MAX, usize::MAX, 0usize, 0usize);
        while let Some(i) = stack.pop() {
            let (x, y) = (i % w, i / w);
            let v = map.data[i];
            area += 1;
            sum += v as f64;
            sx += v as f64 * x as f64;
            sy += v as f64 * y as f64;
            peak = peak.max(v);
            x0 = x0.min(x);
            y0 = y0.min(y);
            x1 = x1.max(x);
            y1 = y1.max(y);
            for dy in -1i64..=1 {
                for dx in -1i64..=1 {
                    let (nx, ny) = (x as i64 + dx, y as i64 + dy);
                    if (dx, dy) == (0, 0) || nx < 0 || ny < 0 || nx >= w as i64 || ny >= h as i64 {
                        continue;
                    }
                    let j = ny as usize * w + nx as usize;
                    if j < n && !seen[j] && on(j) {
                        seen[j] = true;
                        stack.push(j);
                    }
                }
            }
        }
        if area < params.min_area.max(1) || sum <= 0.0 {
            continue;
        }
        found.push((
            start,
            Instance {
                x: (sx / sum) as f32,
                y: (sy / sum) as f32,
                area,
                score: (sum / area as f64) as f32,
                peak,
                bbox: (x0, y0, x1, y1),
            },
        ));
    }
    found.sort_by(|(sa, a), (sb, b)| {
        b.rank()
            .total_cmp(&a.rank())
            .then(b.peak.total_cmp(&a.peak))
            .then(sa.cmp(sb))
    });
    found.into_iter().map(|(_, i)| i).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn blob(m: &mut Map, cx: usize, cy: usize, r: usize, v: f32) {
        for y in cy.saturating_sub(r)..=(cy + r).min(m.height - 1) {
            for x in cx.saturating_sub(r)..=(cx + r).min(m.width - 1) {
                m.data[y * m.width + x] = v;
            }
        }
    }

    #[test]
    fn two_blobs_two_instances_best_first_specks_dropped() {
        let mut m = Map::zeros(40, 30);
        blob(&mut m, 8, 8, 2, 0.7); // 5x5 = 25 px at 0.7 → rank 3.5
        blob(&mut m, 28, 20, 3, 0.9); // 7x7 = 49 px at 0.9 → rank 6.3
        m.data[29 * 40 + 39] = 1.0; // a one-pixel speck
        let p = InstanceParams {
            threshold: 0.5,
            min_area: 3,
        };
        let found = find_instances(&m, &p);
        assert_eq!(found.len(), 2, "{found:?}");
        assert_eq!((found[0].x, found[0].y, found[0].area), (28.0, 20.0, 49));
        assert!((found[0].score - 0.9).abs() < 1e-6);
        assert_eq!(found[0].bbox, (25, 17, 31, 23));
        assert_eq!((found[1].x, found[1].y, found[1].area), (8.0, 8.0, 25));
        // without the speck filter the speck is an instance (rank 1, last)
        let all = find_instances(
            &m,
            &InstanceParams {
                threshold: 0.5,
                min_area: 1,
            },
        );
        assert_eq!(all.len(), 3);
        assert_eq!((all[2].x, all[2].y), (39.0, 29.0));
    }

    #[test]
    fn diagonal_pixels_are_one_region_and_centroid_is_weighted() {
        let mut m = Map::zeros(4, 4);
        m.data[0] = 0.6; // (0,0)
        m.data[5] = 1.0; // (1,1), touches (0,0) diagonally
        let found = find_instances(
            &m,
            &InstanceParams {
                threshold: 0.5,
                min_area: 1,
            },
        );
        assert_eq!(found.len(), 1);
        assert_eq!(found[0].area, 2);
        assert!((found[0].x - 1.0 / 1.6).abs() < 1e-6);
        assert_eq!(found[0].peak, 1.0);
    }

    #[test]
    fn empty_constant_and_threshold_edge_maps_give_nothing() {
        let p = InstanceParams::for_map(16, 12);
        assert!(find_instances(&Map::zeros(16, 12), &p).is_empty());
        let half = Map {
            width: 4,
            height: 4,
            data: vec![0.5; 16],
        };
        assert!(find_instances(
            &half,
            &InstanceParams {
                threshold: 0.5,
                min_area: 1
            }
        )
        .is_empty());
        let nan = Map {
            width: 2,
            height: 2,
            data: vec![f32::NAN; 4],
        };
        assert!(find_instances(&nan, &p).is_empty());
        assert!(find_instances(
            &Map {
                width: 0,
                height: 0,
                data: vec![]
            },
            &p
        )
        .is_empty());
        // a map shorter than its size is read over what it has
        let short = Map {
            width: 4,
            height: 4,
            data: vec![1.0; 3],
        };
        assert_eq!(
            find_instances(
                &short,
                &InstanceParams {
                    threshold: 0.5,
                    min_area: 1
                }
            )[0]
            .area,
            3
        );
        assert_eq!(InstanceParams::for_map(256, 192).min_area, 24);
        assert_eq!(InstanceParams::for_map(8, 8).min_area, 2);
    }
}
