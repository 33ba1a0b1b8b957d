//! The tables of randomised episode scenes: plain laminate, brushed metal, wood, cloth,
//! cutting mats with grids, noise (concrete, stone, mottled paint), speckled mats, tiles and
//! pegboard, with clutter on a share of them (tape, stains, pen lines and scratches, printed
//! sheets). Albedo as a function of the table position in millimetres, with a
//! low-frequency part that the scene samples on a coarse grid. Pure; knows nothing of
//! parts or cameras.

use super::noise;
use super::parts::V3;
use super::procedural::{hsv_colour, luma};
use crate::domain::Rng;

#[derive(Debug, Clone)]
enum Kind {
    Plain {
        base: V3,
        amp: f32,
        grain: f32,
    },
    Brushed {
        base: V3,
        c: f32,
        s: f32,
        streak: f32,
    },
    Wood {
        base: V3,
        dark: V3,
        c: f32,
        s: f32,
        freq: f32,
        plank: f32,
    },
    Cloth {
        a: V3,
        b: V3,
        period: f32,
        c: f32,
        s: f32,
    },
    Mat {
        base: V3,
        line: V3,
        cell: f32,
        width: f32,
        major: u32,
        c: f32,
        s: f32,
    },
    Noise {
        a: V3,
        b: V3,
        scale: f32,
        sharp: f32,
    },
    Speckle {
        base: V3,
        alt: V3,
        density: f32,
        size: f32,
    },
    Tiles {
        base: V3,
        grout: V3,
        size: f32,
        gw: f32,
        vary: f32,
        c: f32,
        s: f32,
    },
    Pegboard {
        base: V3,
        hole: V3,
        pitch: f32,
        r: f32,
    },
}

/// Things lying on or printed on the table that are not parts.
#[derive(Debug, Clone)]
enum Clutter {
    /// A strip of tape: centre line through (x, y) at angle (c, s), half width.
    Tape {
        x: f32,
        y: f32,
        c: f32,
        s: f32,
        hw: f32,
        colour: V3,
        hazard: bool,
    },
    /// A darker or lighter patch.
    Stain { x: f32, y: f32, r: f32, k: f32 },
    /// A pen line or scratch.
    Line {
        x: f32,
        y: f32,
        c: f32,
        s: f32,
        len: f32,
        hw: f32,
        colour: V3,
    },
    /// A printed sheet of paper with rows of text.
    Sheet {
        x: f32,
        y: f32,
        c: f32,
        s: f32,
        hu: f32,
        hv: f32,
        row: f32,
    },
}

#[derive(Debug, Clone)]
pub(super) struct Table {
    kind: Kind,
    seed: u32,
    clutter: Vec<Clutter>,
    /// Specular sheen of the surface.
    pub sheen: f32,
}

fn grey(g: f32, tint: f32) -> V3 {
    [g * (1.0 + tint), g, g * (1.0 - tint)]
}

fn angle(rng: &mut Rng) -> (f32, f32) {
    let a = rng.range(0.0, std::f32::consts::PI);
    (a.cos(), a.sin())
}

impl Table {
    /// A random table; `extent` is the half size of the visible area in mm, for clutter.
    pub(super) fn draw(rng: &mut Rng, extent: (f32, f32)) -> Table {
        let seed = rng.next_u64() as u32;
        let mut sheen = if rng.chance(0.4) {
            rng.range(0.03, 0.15)
        } else {
            0.0
        };
        let kind = match rng.below(20) {
            0..=3 => {
                let base = if rng.chance(0.25) {
                    hsv_colour(
                        rng.range(0.0, 1.0),
                        rng.range(0.1, 0.6),
                        rng.range(0.25, 0.9),
                    )
                } else {
                    grey(rng.range(0.25, 0.92), rng.range(-0.04, 0.04))
                };
                Kind::Plain {
                    base,
                    amp: rng.range(0.02, 0.1),
                    grain: rng.range(0.005, 0.04),
                }
            }
            4..=5 => {
                let (c, s) = angle(rng);
                sheen = rng.range(0.15, 0.45);
                Kind::Brushed {
                    base: grey(rng.range(0.4, 0.7), rng.range(-0.02, 0.03)),
                    c,
                    s,
                    streak: rng.range(0.04, 0.14),
                }
            }
            6..=8 => {
                const WOODS: [V3; 5] = [
                    [0.74, 0.62, 0.48],
                    [0.66, 0.53, 0.38],
                    [0.78, 0.69, 0.55],
                    [0.45, 0.34, 0.26],
                    [0.55, 0.36, 0.22],
                ];
                let p = WOODS[rng.below(WOODS.len())];
                let b = rng.range(0.85, 1.1);
                let base = [p[0] * b, p[1] * b, p[2] * b];
                let k = rng.range(0.65, 0.85);
                let (c, s) = angle(rng);
                Kind::Wood {
                    base,
                    dark: [base[0] * k, base[1] * k * 0.9, base[2] * k * 0.8],
                    c,
                    s,
                    freq: rng.range(0.3, 0.9),
                    plank: rng.range(80.0, 600.0),
                }
            }
            9..=10 => {
                let a = if rng.chance(0.5) {
                    grey(rng.range(0.15, 0.6), 0.0)
                } else {
                    hsv_colour(
                        rng.range(0.0, 1.0),
                        rng.range(0.2, 0.8),
                        rng.range(0.2, 0.7),
                    )
                };
                let k = rng.range(0.7, 1.2);
                let (c, s) = angle(rng);
                Kind::Cloth {
                    a,
                    b: [a[0] * k, a[1] * k, a[2] * k],
                    period: rng.range(0.6, 2.5),
                    c,
                    s,
                }
            }
            11..=13 => {
                let base = match rng.below(5) {
                    0 | 1 => [
                        rng.range(0.08, 0.2),
                        rng.range(0.3, 0.45),
                        rng.range(0.18, 0.3),
                    ],
                    2 => [0.1, 0.2, rng.range(0.35, 0.5)],
                    3 => grey(rng.range(0.08, 0.3), 0.0),
                    _ => hsv_colour(
                        rng.range(0.0, 1.0),
                        rng.range(0.3, 0.8),
                        rng.range(0.2, 0.6),
                    ),
                };
                let line = if rng.chance(0.6) {
                    [0.85, 0.85, 0.8]
                } else {
                    [0.9, 0.8, 0.2]
                };
                let (c, s) = if rng.chance(0.5) {
                    (1.0, 0.0)
                } else {
                    angle(rng)
                };
                Kind::Mat {
                    base,
                    line,
                    cell: *rng.choose(&[10.0, 10.0, 12.7, 20.0]).unwrap_or(&10.0),
                    width: rng.range(0.25, 0.6),
                    major: *rng.choose(&[5u32, 5, 2, 4]).unwrap_or(&5),
                    c,
                    s,
                }
            }
            14..=15 => {
                let a = if rng.chance(0.6) {
                    grey(rng.range(0.3, 0.7), rng.range(-0.03, 0.03))
                } else {
                    hsv_colour(
                        rng.range(0.0, 1.0),
                        rng.range(0.1, 0.7),
                        rng.range(0.3, 0.8),
                    )
                };
                let k = if rng.chance(0.5) {
                    rng.range(0.6, 0.85)
                } else {
                    rng.range(1.15, 1.4)
                };
                Kind::Noise {
                    a,
                    b: [
                        (a[0] * k).min(1.0),
                        (a[1] * k).min(1.0),
                        (a[2] * k).min(1.0),
                    ],
                    scale: rng.range(4.0, 60.0),
                    sharp: rng.range(1.0, 6.0),
                }
            }
            16..=17 => {
                let g = rng.range(0.18, 0.6);
                let base = grey(g, rng.range(-0.04, 0.04));
                let f = if rng.chance(0.5) {
                    rng.range(1.2, 1.6)
                } else {
                    rng.range(0.5, 0.8)
                };
                Kind::Speckle {
                    base,
                    alt: [base[0] * f, base[1] * f, base[2] * f],
                    density: rng.range(0.05, 0.3),
                    size: rng.range(0.5, 2.0),
                }
            }
            18 => {
                let base = grey(rng.range(0.4, 0.9), rng.range(-0.04, 0.04));
                let (c, s) = if rng.chance(0.6) {
                    (1.0, 0.0)
                } else {
                    angle(rng)
                };
                Kind::Tiles {
                    base,
                    grout: grey(rng.range(0.2, 0.6), 0.0),
                    size: rng.range(20.0, 100.0),
                    gw: rng.range(0.8, 3.0),
                    vary: rng.range(0.0, 0.12),
                    c,
                    s,
                }
            }
            _ => {
                let base = if rng.chance(0.6) {
                    [0.62, 0.5, 0.36]
                } else {
                    grey(rng.range(0.5, 0.9), 0.0)
                };
                Kind::Pegboard {
                    base,
                    hole: grey(rng.range(0.03, 0.12), 0.0),
                    pitch: *rng.choose(&[25.4, 25.4, 20.0, 12.5]).unwrap_or(&25.4),
                    r: rng.range(2.0, 3.5),
                }
            }
        };
        let mut clutter = Vec::new();
        if rng.chance(0.35) {
            for _ in 0..1 + rng.below(3) {
                let x = rng.range(-extent.0, extent.0);
                let y = rng.range(-extent.1, extent.1);
                let (c, s) = angle(rng);
                clutter.push(match rng.below(8) {
                    0 | 1 => Clutter::Tape {
                        x,
                        y,
                        c,
                        s,
                        hw: rng.range(6.0, 25.0),
                        colour: *rng
                            .choose(&[
                                [0.9, 0.78, 0.1],
                                [0.2, 0.4, 0.75],
                                [0.55, 0.55, 0.55],
                                [0.85, 0.85, 0.8],
                                [0.75, 0.15, 0.1],
                                [0.15, 0.5, 0.2],
                            ])
                            .unwrap_or(&[0.9, 0.78, 0.1]),
                        hazard: rng.chance(0.2),
                    },
                    2 | 3 => Clutter::Stain {
                        x,
                        y,
                        r: rng.range(15.0, 80.0),
                        k: if rng.chance(0.7) {
                            rng.range(0.7, 0.9)
                        } else {
                            rng.range(1.1, 1.25)
                        },
                    },
                    4..=6 => Clutter::Line {
                        x,
                        y,
                        c,
                        s,
                        len: rng.range(20.0, 150.0),
                        hw: rng.range(0.2, 0.7),
                        colour: *rng
                            .choose(&[
                                [0.05, 0.05, 0.1],
                                [0.1, 0.15, 0.5],
                                [0.6, 0.1, 0.1],
                                [0.9, 0.9, 0.9],
                            ])
                            .unwrap_or(&[0.05, 0.05, 0.1]),
                    },
                    _ => Clutter::Sheet {
                        x,
                        y,
                        c,
                        s,
                        hu: rng.range(30.0, 105.0),
                        hv: rng.range(30.0, 148.0),
                        row: rng.range(2.0, 5.0),
                    },
                });
            }
        }
        Table {
            kind,
            seed,
            clutter,
            sheen,
        }
    }

    /// Rough mean albedo, for the camera's auto exposure.
    pub(super) fn mean(&self) -> f32 {
        match &self.kind {
            Kind::Plain { base, .. } | Kind::Brushed { base, .. } => luma(base),
            Kind::Wood { base, dark, .. } => 0.6 * luma(base) + 0.4 * luma(dark),
            Kind::Cloth { a, b, .. } | Kind::Noise { a, b, .. } => 0.5 * (luma(a) + luma(b)),
            Kind::Mat { base, .. } => luma(base),
            Kind::Speckle {
                base, alt, density, ..
            } => luma(base) * (1.0 - density) + luma(alt) * density,
            Kind::Tiles { base, .. } => luma(base),
            Kind::Pegboard { base, .. } => luma(base) * 0.95,
        }
    }

    /// The low-frequency part of the texture at (x, y) mm; the scene samples it on a coarse
    /// grid and hands it back to [`Table::albedo`].
    pub(super) fn low(&self, x: f32, y: f32) -> f32 {
        let seed = self.seed;
        match &self.kind {
            Kind::Wood { c, s, .. } => {
                let along = x * c + y * s;
                let across = -x * s + y * c;
                noise::fbm(along * 0.0025, across * 0.008, seed, 3) * 40.0
            }
            Kind::Noise { scale, sharp, .. } => {
                let n = noise::fbm(x / scale, y / scale, seed, 4);
                (((n - 0.5) * sharp) + 0.5).clamp(0.0, 1.0)
            }
            Kind::Brushed { .. } | Kind::Cloth { .. } => {
                noise::fbm(x * 0.01, y * 0.01, seed, 2) - 0.5
            }
            _ => noise::fbm(x * 0.006, y * 0.006, seed, 3) - 0.5,
        }
    }

    /// Albedo along one row of pixels: `at[i]` is pixel i's table position (x, y) in mm and
    /// its size in mm, `low[i]` [`Table::low`] there. The surface's kind is matched once per
    /// row, so each kind's loop is tight.
    pub(super) fn paint_row(&self, py: i32, at: &[(f32, f32, f32)], low: &[f32], out: &mut [V3]) {
        macro_rules! each {
            ($x:ident, $y:ident, $px:ident, $low:ident, $aa:ident, $body:expr) => {
                for (i, (o, (&($x, $y, $aa), &$low))) in
                    out.iter_mut().zip(at.iter().zip(low)).enumerate()
                {
                    let $px = i as i32;
                    *o = $body;
                }
            };
        }
        match &self.kind {
            Kind::Plain { .. } => each!(x, y, px, l, aa, self.texel(x, y, px, py, l, aa)),
            Kind::Brushed { .. } => each!(x, y, px, l, aa, self.texel(x, y, px, py, l, aa)),
            Kind::Wood { .. } => each!(x, y, px, l, aa, self.texel(x, y, px, py, l, aa)),
            Kind::Cloth { .. } => each!(x, y, px, l, aa, self.texel(x, y, px, py, l, aa)),
            Kind::Mat { .. } => each!(x, y, px, l, aa, self.texel(x, y, px, py, l, aa)),
            Kind::Noise { .. } => each!(x, y, px, l, aa, self.texel(x, y, px, py, l, aa)),
            Kind::Speckle { .. } => each!(x, y, px, l, aa, self.texel(x, y, px, py, l, aa)),
            Kind::Tiles { .. } => each!(x, y, px, l, aa, self.texel(x, y, px, py, l, aa)),
            Kind::Pegboard { .. } => each!(x, y, px, l, aa, self.texel(x, y, px, py, l, aa)),
        }
        if !self.clutter.is_empty() {
            for (o, &(x, y, aa)) in out.iter_mut().zip(at) {
                for cl in &self.clutter {
                    *o = cl.over(*o, x, y, self.seed, aa);
                }
            }
        }
    }

    /// Albedo at table position (x, y) mm, pixel (px, py) of `aa` mm; `low` is
    /// [`Table::low`] there. Lines and patterns are averaged over the pixel, so a grid
    /// finer than the camera resolves fades to its mean instead of aliasing.
    #[cfg(test)]
    pub(super) fn albedo(&self, x: f32, y: f32, px: i32, py: i32, low: f32, aa: f32) -> V3 {
        let mut out = self.texel(x, y, px, py, low, aa);
        for cl in &self.clutter {
            out = cl.over(out, x, y, self.seed, aa);
        }
        out
    }

    /// The surface itself at one pixel, without clutter.
    #[inline(always)]
    fn texel(&self, x: f32, y: f32, px: i32, py: i32, low: f32, aa: f32) -> V3 {
        let seed = self.seed;
        match &self.kind {
            Kind::Plain { base, amp, grain } => {
                let g = 1.0 + 2.0 * amp * low + grain * noise::gauss(px, py, seed ^ 0xa5);
                scale(base, g)
            }
            Kind::Brushed { base, c, s, streak } => {
                let along = x * c + y * s;
                let across = -x * s + y * c;
                let st = noise::value(along * 0.02, across * 3.0, seed ^ 0x3) - 0.5;
                let g = 1.0 + streak * 2.0 * st + 0.06 * low;
                scale(base, g)
            }
            Kind::Wood {
                base,
                dark,
                c,
                s,
                freq,
                plank,
            } => {
                let along = x * c + y * s;
                let across = -x * s + y * c;
                let ring = (0.5 + 0.5 * (across * freq + low).sin()).powi(3);
                let fine = noise::value(along * 0.015, across * 1.2, seed ^ 0x55);
                let plank_i = noise::floor_i(across / plank);
                let tone = 0.93 + 0.14 * noise::hash01(plank_i, 7, seed);
                let off = across - plank_i as f32 * plank;
                let t = ring * 0.45 + fine * 0.45;
                let t = t + (1.4 - t) * cover(0.6, off.min(plank - off), aa);
                let mut o = [0.0; 3];
                for i in 0..3 {
                    o[i] = (base[i] + (dark[i] - base[i]) * t) * tone;
                }
                o
            }
            Kind::Cloth { a, b, period, c, s } => {
                let along = (x * c + y * s) / period;
                let across = (-x * s + y * c) / period;
                // Warp and weft: which thread is on top alternates cell by cell.
                let (iu, iv) = (noise::floor_i(along), noise::floor_i(across));
                let warp_up = (iu + iv) & 1 == 0;
                let (fu, fv) = (along - iu as f32, across - iv as f32);
                let thread = if warp_up {
                    1.0 - (2.0 * fv - 1.0).abs() * 0.5
                } else {
                    1.0 - (2.0 * fu - 1.0).abs() * 0.5
                };
                let fuzz = 1.0 + 0.06 * noise::gauss(px, py, seed ^ 0x71) + 0.08 * low;
                // Threads finer than about two pixels blur into the cloth's mean.
                let k = ((period / aa - 1.0) * 0.5).clamp(0.0, 1.0);
                let col = mix(&mix(a, b, 0.5), if warp_up { a } else { b }, k);
                scale(&col, (0.75 + 0.3 * (0.75 + (thread - 0.75) * k)) * fuzz)
            }
            Kind::Mat {
                base,
                line,
                cell,
                width,
                major,
                c,
                s,
            } => {
                let u = x * c + y * s + 1000.0;
                let v = -x * s + y * c + 1000.0;
                let (fu, fv) = (u / cell, v / cell);
                let (iu, iv) = (noise::floor_i(fu), noise::floor_i(fv));
                let (tu, tv) = (fu - iu as f32, fv - iv as f32);
                let du = tu.min(1.0 - tu) * cell;
                let dv = tv.min(1.0 - tv) * cell;
                // Every `major`-th line is drawn twice as thick.
                let m = *major as i32;
                let lu = if tu < 0.5 { iu } else { iu + 1 };
                let lv = if tv < 0.5 { iv } else { iv + 1 };
                let wu = if lu.rem_euclid(m) == 0 {
                    width * 2.0
                } else {
                    *width
                };
                let wv = if lv.rem_euclid(m) == 0 {
                    width * 2.0
                } else {
                    *width
                };
                let g = 1.0 + 0.03 * noise::gauss(px, py, seed ^ 0x2f) + 0.05 * low;
                let mut ink = cover(wu, du, aa).max(cover(wv, dv, aa));
                // A grid of under three pixels a cell is seen as its mean tone.
                let k = ((cell / aa - 2.0) * 0.5).clamp(0.0, 1.0);
                ink = ink * k + (1.0 - k) * (2.6 * width / cell).min(1.0);
                scale(&mix(base, line, ink), g)
            }
            Kind::Noise { a, b, .. } => {
                let g = 1.0 + 0.04 * noise::gauss(px, py, seed ^ 0x19);
                let t = low;
                [
                    (a[0] + (b[0] - a[0]) * t) * g,
                    (a[1] + (b[1] - a[1]) * t) * g,
                    (a[2] + (b[2] - a[2]) * t) * g,
                ]
            }
            Kind::Speckle {
                base,
                alt,
                density,
                size,
            } => {
                let n = noise::hash01(noise::floor_i(x / size), noise::floor_i(y / size), seed);
                let g = 1.0 + 0.04 * noise::gauss(px, py, seed ^ 0x17) + 0.12 * low;
                if n < *density {
                    scale(alt, g)
                } else {
                    scale(base, g)
                }
            }
            Kind::Tiles {
                base,
                grout,
                size,
                gw,
                vary,
                c,
                s,
            } => {
                let u = (x * c + y * s) / size + 500.0;
                let v = (-x * s + y * c) / size + 500.0;
                let (iu, iv) = (noise::floor_i(u), noise::floor_i(v));
                let du = (u - iu as f32).min(1.0 - (u - iu as f32)) * size;
                let dv = (v - iv as f32).min(1.0 - (v - iv as f32)) * size;
                let g = cover(gw * 0.5, du, aa).max(cover(gw * 0.5, dv, aa));
                let t = 1.0 + vary * (noise::hash01(iu, iv, seed) * 2.0 - 1.0) + 0.05 * low;
                mix(&scale(base, t), grout, g)
            }
            Kind::Pegboard {
                base,
                hole,
                pitch,
                r,
            } => {
                let (fu, fv) = (x / pitch + 500.5, y / pitch + 500.5);
                let du = (fu - noise::floor_i(fu) as f32 - 0.5) * pitch;
                let dv = (fv - noise::floor_i(fv) as f32 - 0.5) * pitch;
                let g = 1.0 + 0.04 * noise::gauss(px, py, seed ^ 0x3d) + 0.08 * low;
                let inside = cover(*r, (du * du + dv * dv).sqrt(), aa);
                mix(&scale(base, g), hole, inside)
            }
        }
    }
}

fn scale(c: &V3, g: f32) -> V3 {
    [c[0] * g, c[1] * g, c[2] * g]
}

fn mix(a: &V3, b: &V3, t: f32) -> V3 {
    [
        a[0] + (b[0] - a[0]) * t,
        a[1] + (b[1] - a[1]) * t,
        a[2] + (b[2] - a[2]) * t,
    ]
}

/// The share of a pixel `aa` wide, centred `d` from a line's middle, that a line of half
/// width `hw` covers (a box filter across the line).
fn cover(hw: f32, d: f32, aa: f32) -> f32 {
    let (lo, hi) = ((d - aa * 0.5).max(-hw), (d + aa * 0.5).min(hw));
    ((hi - lo) / aa).clamp(0.0, 1.0)
}

impl Clutter {
    fn over(&self, under: V3, x: f32, y: f32, seed: u32, aa: f32) -> V3 {
        match *self {
            Clutter::Tape {
                x: cx,
                y: cy,
                c,
                s,
                hw,
                colour,
                hazard,
            } => {
                let across = -(x - cx) * s + (y - cy) * c;
                if across.abs() > hw {
                    return under;
                }
                if hazard {
                    let along = (x - cx) * c + (y - cy) * s;
                    let k = noise::floor_i((along + across) / 12.0);
                    if k & 1 == 0 {
                        return [0.05, 0.05, 0.05];
                    }
                }
                colour
            }
            Clutter::Stain { x: cx, y: cy, r, k } => {
                let d = ((x - cx) * (x - cx) + (y - cy) * (y - cy)) / (r * r);
                if d > 1.0 {
                    return under;
                }
                let f = 1.0 + (k - 1.0) * (1.0 - d);
                scale(&under, f)
            }
            Clutter::Line {
                x: cx,
                y: cy,
                c,
                s,
                len,
                hw,
                colour,
            } => {
                let along = (x - cx) * c + (y - cy) * s;
                let across = -(x - cx) * s + (y - cy) * c;
                if along.abs() < len {
                    mix(&under, &colour, cover(hw, across.abs(), aa))
                } else {
                    under
                }
            }
            Clutter::Sheet {
                x: cx,
                y: cy,
                c,
                s,
                hu,
                hv,
                row,
            } => {
                let u = (x - cx) * c + (y - cy) * s;
                let v = -(x - cx) * s + (y - cy) * c;
                if u.abs() > hu || v.abs() > hv {
                    return under;
                }
                let m = 8.0;
                if u.abs() < hu - m
                    && v.abs() < hv - m
                    && super::procedural::text_ink(u + hu, v + hv, row, seed ^ 0x5e)
                {
                    [0.1, 0.1, 0.12]
                } else {
                    [0.88, 0.88, 0.86]
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_surface_gives_sane_albedo() {
        let mut rng = Rng::new(12);
        for _ in 0..300 {
            let t = Table::draw(&mut rng, (200.0, 150.0));
            assert!((0.0..=1.0).contains(&t.mean()));
            assert!((cover(0.5, 0.0, 1.0) - 1.0).abs() < 1e-6);
            assert!((cover(0.1, 0.0, 1.0) - 0.2).abs() < 1e-6);
            assert_eq!(cover(0.1, 2.0, 1.0), 0.0);
            for i in 0..50 {
                let (x, y) = (i as f32 * 7.3 - 180.0, i as f32 * 3.1 - 70.0);
                let a = t.albedo(x, y, i, i * 2, t.low(x, y), 0.4 + i as f32 * 0.1);
                assert!(
                    a.iter().all(|c| c.is_finite() && (0.0..=1.6).contains(c)),
                    "{a:?}"
                );
            }
        }
    }
}
