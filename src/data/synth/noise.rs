//! Stateless hash noise for textures and sensor noise. Every value is a pure function of
//! its coordinates and a seed, so pixels can be computed in any order (or skipped) without
//! disturbing the scene's random stream.

#[inline]
pub(super) fn hash(x: i32, y: i32, seed: u32) -> u32 {
    let mut h = (x as u32).wrapping_mul(0x27d4_eb2d)
        ^ (y as u32).wrapping_mul(0x1656_67b1)
        ^ seed.wrapping_mul(0x9e37_79b9);
    h ^= h >> 15;
    h = h.wrapping_mul(0x2c1b_3c6d);
    h ^= h >> 12;
    h = h.wrapping_mul(0x297a_2d39);
    h ^= h >> 15;
    h
}

/// Uniform in [0, 1).
#[inline]
pub(super) fn hash01(x: i32, y: i32, seed: u32) -> f32 {
    (hash(x, y, seed) >> 8) as f32 / 16_777_216.0
}

/// Roughly standard normal: the sum of four 8-bit uniforms, which is plenty for sensor
/// noise and far cheaper than Box-Muller per pixel.
#[inline]
pub(super) fn gauss(x: i32, y: i32, seed: u32) -> f32 {
    let h = hash(x, y, seed);
    let s = (h & 0xff) + ((h >> 8) & 0xff) + ((h >> 16) & 0xff) + (h >> 24);
    // Four U(0,255) have mean 510 and variance 4 * 5461.25.
    (s as f32 - 510.0) / 147.8
}

/// Smooth value noise in [0, 1).
/// Floor without the libm call that `f32::floor` becomes on baseline x86-64.
#[inline]
pub(super) fn floor_i(x: f32) -> i32 {
    let i = x as i32;
    if (i as f32) > x {
        i - 1
    } else {
        i
    }
}

#[inline]
pub(super) fn value(x: f32, y: f32, seed: u32) -> f32 {
    let (xi, yi) = (floor_i(x), floor_i(y));
    let (tx, ty) = (x - xi as f32, y - yi as f32);
    let sx = tx * tx * (3.0 - 2.0 * tx);
    let sy = ty * ty * (3.0 - 2.0 * ty);
    let a = hash01(xi, yi, seed);
    let b = hash01(xi + 1, yi, seed);
    let c = hash01(xi, yi + 1, seed);
    let d = hash01(xi + 1, yi + 1, seed);
    let top = a + (b - a) * sx;
    let bot = c + (d - c) * sx;
    top + (bot - top) * sy
}

/// Fractal value noise in [0, 1).
pub(super) fn fbm(x: f32, y: f32, seed: u32, octaves: u32) -> f32 {
    let (mut sum, mut amp, mut norm, mut f) = (0.0, 1.0, 0.0, 1.0);
    for o in 0..octaves {
        sum += amp * value(x * f, y * f, seed.wrapping_add(o * 7919));
        norm += amp;
        amp *= 0.5;
        f *= 2.03;
    }
    sum / norm
}

/// A smooth field sampled every `step` pixels and interpolated, for low-frequency noise
/// that would be wasteful to evaluate per pixel.
pub(super) fn coarse(w: usize, h: usize, step: usize, f: impl Fn(f32, f32) -> f32) -> Vec<f32> {
    let step = step.max(1);
    let gw = w / step + 2;
    let gh = h / step + 2;
    let mut grid = vec![0.0f32; gw * gh];
    for gy in 0..gh {
        for gx in 0..gw {
            grid[gy * gw + gx] = f((gx * step) as f32, (gy * step) as f32);
        }
    }
    let inv = 1.0 / step as f32;
    let mut out = vec![0.0f32; w * h];
    for y in 0..h {
        let gy = y / step;
        let ty = (y % step) as f32 * inv;
        for x in 0..w {
            let gx = x / step;
            let tx = (x % step) as f32 * inv;
            let a = grid[gy * gw + gx];
            let b = grid[gy * gw + gx + 1];
            let c = grid[(gy + 1) * gw + gx];
            let d = grid[(gy + 1) * gw + gx + 1];
            let top = a + (b - a) * tx;
            out[y * w + x] = top + (c + (d - c) * tx - top) * ty;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn noise_is_bounded_and_roughly_normal() {
        let mut m = 0.0;
        let mut v = 0.0;
        let n = 10_000;
        for i in 0..n {
            let g = gauss(i, 3, 9);
            m += g;
            v += g * g;
            let u = value(i as f32 * 0.37, 1.3, 2);
            assert!((0.0..1.0).contains(&u));
            assert!((0.0..1.0).contains(&fbm(i as f32 * 0.1, 0.2, 5, 3)));
        }
        m /= n as f32;
        for x in [-2.5f32, -1.0, -0.2, 0.0, 0.7, 3.0] {
            assert_eq!(floor_i(x), x.floor() as i32);
        }
        let f = coarse(10, 7, 4, |x, y| x + 2.0 * y);
        assert!((f[6 * 10 + 9] - (9.0 + 12.0)).abs() < 1e-4);
        v = v / n as f32 - m * m;
        assert!(m.abs() < 0.05 && (v - 1.0).abs() < 0.1, "{m} {v}");
    }
}
