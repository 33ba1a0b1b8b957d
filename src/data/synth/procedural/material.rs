//! Materials of industrial parts: metals, plastics, paints and rubbers as albedo, specular
//! strength, shininess (the inverse of roughness), brushed streaks and mirrored bands, and the
//! draws that pick them. Knows colours only; knows nothing of shapes or pixels.

use super::super::parts::V3;
use crate::domain::Rng;

/// What a surface is made of, as the shader needs it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Material {
    /// Diffuse colour, linear, 0..1 per channel.
    pub albedo: V3,
    /// Specular strength, 0 (matte) to about 1 (polished metal).
    pub spec: f32,
    /// Blinn-Phong exponent: low = rough, high = smooth.
    pub shininess: i32,
    /// Amplitude of brushed or machined streaks along the part's long axis.
    pub brushed: f32,
    /// Strength of the mirrored room on curved polished surfaces.
    pub env: f32,
}

/// The broad kind of a material, which sets how its shine and texture are drawn.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Stuff {
    Metal,
    Plastic,
    Paint,
    Rubber,
}

impl Material {
    pub(crate) const fn matte(albedo: V3) -> Material {
        Material {
            albedo,
            spec: 0.08,
            shininess: 6,
            brushed: 0.0,
            env: 0.0,
        }
    }

    /// A material of `stuff`, drawn from the ranges real parts come in.
    pub(crate) fn draw(stuff: Stuff, rng: &mut Rng) -> Material {
        match stuff {
            Stuff::Metal => metal(rng),
            Stuff::Plastic => plastic(rng),
            Stuff::Paint => paint(rng),
            Stuff::Rubber => rubber(rng),
        }
    }

    /// Any colour and any shine: the random colour of shape-only episodes, so that colour
    /// carries no information about the kind.
    pub fn random(rng: &mut Rng) -> Material {
        let albedo = hsv(
            rng.range(0.0, 1.0),
            rng.range(0.0, 1.0),
            rng.range(0.08, 0.92),
        );
        let spec = rng.range(0.05, 0.9);
        Material {
            albedo,
            spec,
            shininess: 4 + rng.below(40) as i32,
            brushed: if rng.chance(0.3) {
                rng.range(0.02, 0.12)
            } else {
                0.0
            },
            env: if spec > 0.5 { rng.range(0.0, 0.5) } else { 0.0 },
        }
    }

    /// A material whose colour clearly differs from `from`: the "same shape, other colour"
    /// distractor must not be a near-copy of the target.
    pub(crate) fn other_than(from: &Material, rng: &mut Rng) -> Material {
        let mut best = Material::random(rng);
        for _ in 0..12 {
            let stuff = match rng.below(4) {
                0 => Stuff::Metal,
                1 | 2 => Stuff::Plastic,
                _ => Stuff::Paint,
            };
            let m = Material::draw(stuff, rng);
            if colour_gap(&m.albedo, &from.albedo) > colour_gap(&best.albedo, &from.albedo) {
                best = m;
            }
            if colour_gap(&best.albedo, &from.albedo) > 0.3 {
                break;
            }
        }
        best
    }
}

/// A colour distance that counts brightness and hue alike (black against white is 1.0).
pub(crate) fn colour_gap(a: &V3, b: &V3) -> f32 {
    let d = [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
    ((d[0] * d[0] + d[1] * d[1] + d[2] * d[2]) / 3.0).sqrt()
}

pub(crate) fn luma(c: &V3) -> f32 {
    0.3 * c[0] + 0.59 * c[1] + 0.11 * c[2]
}

/// HSV (each 0..1) to RGB.
pub(crate) fn hsv(h: f32, s: f32, v: f32) -> V3 {
    let h6 = (h.fract() + 1.0).fract() * 6.0;
    let i = h6 as i32;
    let f = h6 - i as f32;
    let (p, q, t) = (v * (1.0 - s), v * (1.0 - s * f), v * (1.0 - s * (1.0 - f)));
    match i {
        0 => [v, t, p],
        1 => [q, v, p],
        2 => [p, v, t],
        3 => [p, q, v],
        4 => [t, p, v],
        _ => [v, p, q],
    }
}

fn jitter(rng: &mut Rng, c: V3, k: f32) -> V3 {
    let b = rng.range(1.0 - k, 1.0 + k);
    [
        (c[0] * b * rng.range(0.97, 1.03)).min(1.0),
        (c[1] * b * rng.range(0.97, 1.03)).min(1.0),
        (c[2] * b * rng.range(0.97, 1.03)).min(1.0),
    ]
}

fn metal(rng: &mut Rng) -> Material {
    // (albedo, spec, shininess, brushed, env)
    let (albedo, spec, shin, brushed, env): (V3, f32, i32, f32, f32) = match rng.below(14) {
        // Bright zinc, plain and stainless steel.
        0..=2 => {
            let g = rng.range(0.42, 0.62);
            ([g, g, g * 1.02], 0.7, 28, 0.08, 0.4)
        }
        3 => {
            let g = rng.range(0.6, 0.74);
            ([g, g, g], 0.9, 44, 0.05, 0.55)
        }
        // Aluminium, bare or clear anodised: a little blue, rather matte.
        4 | 5 => {
            let g = rng.range(0.6, 0.8);
            ([g * 0.98, g, g * 1.03], 0.45, 14, 0.12, 0.2)
        }
        6 => ([0.78, 0.6, 0.28], 0.8, 30, 0.05, 0.45), // brass
        7 => ([0.74, 0.42, 0.27], 0.75, 26, 0.05, 0.4), // copper
        8 => ([0.72, 0.65, 0.36], 0.7, 24, 0.03, 0.3), // yellow zinc chromate
        9 => {
            // Black oxide and phosphate.
            let g = rng.range(0.07, 0.14);
            ([g, g, g * 1.05], 0.45, 16, 0.03, 0.25)
        }
        10..=12 => {
            // Coloured anodising: saturated, satin.
            let h = *rng
                .choose(&[0.0, 0.6, 0.12, 0.33, 0.78, 0.08, 0.55])
                .unwrap_or(&0.6);
            (
                hsv(
                    h + rng.range(-0.02, 0.02),
                    rng.range(0.5, 0.85),
                    rng.range(0.3, 0.6),
                ),
                0.55,
                22,
                0.06,
                0.2,
            )
        }
        _ => {
            // Hot-dip galvanised: dull and mottled.
            let g = rng.range(0.45, 0.6);
            ([g, g * 1.01, g * 1.03], 0.35, 10, 0.15, 0.1)
        }
    };
    Material {
        albedo: jitter(rng, albedo, 0.08),
        spec: spec * rng.range(0.8, 1.15),
        shininess: (shin as f32 * rng.range(0.75, 1.3)) as i32,
        brushed,
        env,
    }
}

fn plastic(rng: &mut Rng) -> Material {
    const COMMON: [V3; 12] = [
        [0.05, 0.05, 0.055], // black
        [0.06, 0.06, 0.06],
        [0.86, 0.86, 0.84], // white
        [0.88, 0.84, 0.7],  // natural nylon
        [0.5, 0.5, 0.52],   // grey
        [0.3, 0.31, 0.33],  // dark grey
        [0.7, 0.1, 0.08],   // red
        [0.08, 0.25, 0.65], // blue
        [0.1, 0.45, 0.15],  // green
        [0.9, 0.75, 0.1],   // yellow
        [0.9, 0.42, 0.06],  // orange
        [0.15, 0.5, 0.75],  // light blue
    ];
    let albedo = if rng.chance(0.7) {
        let c = COMMON[rng.below(COMMON.len())];
        jitter(rng, c, 0.1)
    } else {
        hsv(
            rng.range(0.0, 1.0),
            rng.range(0.3, 0.9),
            rng.range(0.25, 0.9),
        )
    };
    Material {
        albedo,
        spec: rng.range(0.12, 0.45),
        shininess: 8 + rng.below(16) as i32,
        brushed: 0.0,
        env: 0.0,
    }
}

fn paint(rng: &mut Rng) -> Material {
    // A handful of RAL-like industrial colours, then any saturated one.
    const RAL: [V3; 9] = [
        [0.93, 0.7, 0.05],  // signal yellow
        [0.7, 0.12, 0.1],   // traffic red
        [0.1, 0.28, 0.55],  // gentian blue
        [0.18, 0.42, 0.2],  // leaf green
        [0.85, 0.4, 0.1],   // pastel orange
        [0.45, 0.47, 0.48], // machine grey
        [0.25, 0.27, 0.3],  // anthracite
        [0.88, 0.87, 0.82], // pure white
        [0.32, 0.2, 0.45],  // violet
    ];
    let albedo = if rng.chance(0.75) {
        let c = RAL[rng.below(RAL.len())];
        jitter(rng, c, 0.08)
    } else {
        hsv(
            rng.range(0.0, 1.0),
            rng.range(0.5, 0.95),
            rng.range(0.35, 0.9),
        )
    };
    Material {
        albedo,
        spec: rng.range(0.25, 0.55),
        shininess: 12 + rng.below(20) as i32,
        brushed: 0.0,
        env: rng.range(0.0, 0.15),
    }
}

fn rubber(rng: &mut Rng) -> Material {
    let albedo = match rng.below(6) {
        0..=2 => {
            let g = rng.range(0.04, 0.09);
            [g, g, g]
        }
        3 => {
            let g = rng.range(0.18, 0.3);
            [g, g, g]
        }
        4 => [0.55, 0.12, 0.08],
        _ => hsv(
            rng.range(0.0, 1.0),
            rng.range(0.4, 0.8),
            rng.range(0.25, 0.6),
        ),
    };
    Material {
        albedo,
        spec: rng.range(0.04, 0.14),
        shininess: 4 + rng.below(5) as i32,
        brushed: 0.0,
        env: 0.0,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn materials_stay_in_range_and_other_than_differs() {
        let mut rng = Rng::new(4);
        for i in 0..400 {
            let stuff = [Stuff::Metal, Stuff::Plastic, Stuff::Paint, Stuff::Rubber][i % 4];
            let m = Material::draw(stuff, &mut rng);
            let r = Material::random(&mut rng);
            for x in [m, r] {
                assert!(x.albedo.iter().all(|c| (0.0..=1.0).contains(c)), "{x:?}");
                assert!((0.0..=1.2).contains(&x.spec) && x.shininess >= 1, "{x:?}");
            }
            let o = Material::other_than(&m, &mut rng);
            assert!(colour_gap(&o.albedo, &m.albedo) > 0.12, "{m:?} {o:?}");
        }
        assert_eq!(hsv(0.0, 1.0, 1.0), [1.0, 0.0, 0.0]);
        assert_eq!(hsv(0.5, 0.0, 0.5), [0.5, 0.5, 0.5]);
    }
}
