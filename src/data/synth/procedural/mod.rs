//! Procedural part kinds: thousands of industrial parts, each a pure function of its id.
//! `kind(42)` draws family, sub-type, shape parameters, proportions, size, materials and
//! stripes or printed labels from a random stream seeded by the id alone, so kind 42 looks
//! the same in every scene, every run and every dataset; its pose, light and background are
//! the scene's business. Owns the catalogue of families and their parameter ranges; knows
//! nothing of pixels, scenes or episodes.
//!
//! Here: the catalogue, a kind's materials and decoration (`finish`), and the helpers the
//! builders share; one builder per family in `families`; the shapes in `geo`, the
//! materials in `material`.

mod families;
mod geo;
mod material;

use std::f32::consts::PI;

pub use material::Material;

pub(crate) use geo::{text_ink, Geo, Slot, Surf};
pub(crate) use material::{hsv as hsv_colour, luma};

use super::parts::V3;
use crate::domain::Rng;
use families::{block, board, bracket, gear, grommet, nut, plate, shaft, spring, strip, washer};
use geo::{Feat, Flat, Mark, MarkOp, Op, Prim, Tex};
use material::Stuff;

/// Salts the per-kind random streams, so that kinds do not share draws with scenes.
const KIND_SEED: u64 = 0x6b69_6e64_5f70_6172;
const VARIANT_SEED: u64 = 0x7661_7269_616e_7473;

/// The family a kind belongs to: what sort of part it is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Family {
    /// Flat plates and rounded polygons with holes, slots and windows; hinges.
    Plate,
    /// Flat, fender, split and toothed washers, circlips, sealing washers, spacer rings.
    Washer,
    /// Hex, square, flange, lock, cap, castle, wing and thumb nuts.
    Nut,
    /// Flat L, T and U brackets, angled brackets, and brackets with a leg bent up.
    Bracket,
    /// Turned parts on their side: stepped shafts, tubes, bolts, screws, pins, standoffs,
    /// threaded rods and pieces of wire.
    Shaft,
    /// Compression and extension springs on their side.
    Spring,
    /// Spur gears, sprockets, ratchet wheels and pinions.
    Gear,
    /// Printed circuit boards with chips, parts, connectors and silkscreen.
    Board,
    /// Thin strips: cable ties, perforated straps, link bars, pieces of toothed belt.
    Strip,
    /// Grommets, O-rings, round and square caps, rubber feet and knobs.
    Grommet,
    /// Machined blocks, extrusion sections, pillow blocks, shaft collars, stepped blocks.
    Block,
}

impl Family {
    pub const ALL: [Family; 11] = [
        Family::Plate,
        Family::Washer,
        Family::Nut,
        Family::Bracket,
        Family::Shaft,
        Family::Spring,
        Family::Gear,
        Family::Board,
        Family::Strip,
        Family::Grommet,
        Family::Block,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Family::Plate => "plate",
            Family::Washer => "washer",
            Family::Nut => "nut",
            Family::Bracket => "bracket",
            Family::Shaft => "shaft",
            Family::Spring => "spring",
            Family::Gear => "gear",
            Family::Board => "board",
            Family::Strip => "strip",
            Family::Grommet => "grommet",
            Family::Block => "block",
        }
    }
}

/// The materials a kind is drawn in.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Palette {
    /// The body: what "the colour of the part" means.
    pub main: Material,
    /// Inserts, chips, heads, stripped wire.
    pub second: Material,
    /// Stripes, labels, small components.
    pub deco: Material,
    /// Printing on labels and silkscreen.
    pub ink: V3,
    /// Bare polished metal: pins, pads, plating.
    pub bright: Material,
}

impl Palette {
    pub(crate) fn slot(&self, s: Slot) -> Material {
        match s {
            Slot::Main => self.main,
            Slot::Second => self.second,
            Slot::Deco => self.deco,
            Slot::Ink => Material::matte(self.ink),
            Slot::Dark => {
                let a = self.main.albedo;
                Material {
                    albedo: [a[0] * 0.4, a[1] * 0.4, a[2] * 0.4],
                    spec: self.main.spec * 0.3,
                    ..self.main
                }
            }
            Slot::Bright => self.bright,
        }
    }
}

/// Everything that makes a kind look like itself.
#[derive(Debug, Clone)]
pub struct KindParams {
    pub id: u32,
    pub family: Family,
    /// The sub-type, in words ("flange nut", "bent bracket").
    pub style: &'static str,
    pub palette: Palette,
    /// Half extents of a box around the outline, in mm (`u` along the long axis).
    pub half: [f32; 2],
    /// The highest point above the table, in mm.
    pub top: f32,
    pub(crate) geo: Geo,
}

/// The class name of procedural kind `id`: `p00042`.
pub fn kind_name(id: u32) -> String {
    format!("p{id:05}")
}

impl KindParams {
    pub fn name(&self) -> String {
        kind_name(self.id)
    }

    /// Signed distance (mm) from (u, v) to the outline; holes count as outside.
    pub(crate) fn outline(&self, u: f32, v: f32) -> f32 {
        self.geo.outline(u, v)
    }

    /// The surface at (u, v), or `None` more than `aa` mm outside.
    pub(crate) fn eval(&self, u: f32, v: f32, aa: f32) -> Option<Surf> {
        self.geo.eval(u, v, aa)
    }

    /// Material `k` (1, 2, ...) of this kind's shape: the "same shape, other colour" class
    /// `p00042.v1`, the same in every episode, and clearly unlike the kind's own colour.
    pub fn variant(&self, k: u32) -> Material {
        let mut rng = Rng::derive(VARIANT_SEED, ((self.id as u64) << 8) | k as u64);
        Material::other_than(&self.palette.main, &mut rng)
    }
}

/// Procedural kind `id`: a pure function of the id.
pub fn kind(id: u32) -> KindParams {
    let mut rng = Rng::derive(KIND_SEED, id as u64);
    let family = Family::ALL[rng.below(Family::ALL.len())];
    let b = match family {
        Family::Plate => plate(&mut rng),
        Family::Washer => washer(&mut rng),
        Family::Nut => nut(&mut rng),
        Family::Bracket => bracket(&mut rng),
        Family::Shaft => shaft(&mut rng),
        Family::Spring => spring(&mut rng),
        Family::Gear => gear(&mut rng),
        Family::Board => board(&mut rng),
        Family::Strip => strip(&mut rng),
        Family::Grommet => grommet(&mut rng),
        Family::Block => block(&mut rng),
    };
    finish(id, family, b, &mut rng)
}

/// What a family builder makes: the shape, and what its materials are likely to be.
struct Built {
    style: &'static str,
    geo: Geo,
    /// Draws for the main material: (stuff, weight).
    main: &'static [(Stuff, u32)],
    second: Stuff,
    /// Whether the part has a face that takes a label or a painted stripe.
    face: bool,
    /// A fixed main material (circuit boards), instead of a draw.
    fixed: Option<Material>,
}

const METALLIC: &[(Stuff, u32)] = &[(Stuff::Metal, 8), (Stuff::Paint, 1), (Stuff::Plastic, 1)];
const ANY: &[(Stuff, u32)] = &[(Stuff::Metal, 4), (Stuff::Paint, 3), (Stuff::Plastic, 3)];
const PLASTIC: &[(Stuff, u32)] = &[(Stuff::Plastic, 8), (Stuff::Rubber, 1), (Stuff::Metal, 1)];
const RUBBERY: &[(Stuff, u32)] = &[(Stuff::Rubber, 6), (Stuff::Plastic, 4)];

fn range(rng: &mut Rng, lo: f32, hi: f32) -> f32 {
    if hi > lo {
        rng.range(lo, hi)
    } else {
        lo
    }
}

fn int(rng: &mut Rng, lo: u32, hi: u32) -> u32 {
    lo + rng.below((hi.max(lo) - lo + 1) as usize) as u32
}

fn weighted<T: Copy>(rng: &mut Rng, items: &[(T, u32)]) -> T {
    let total: u32 = items.iter().map(|i| i.1).sum();
    let mut x = rng.below(total.max(1) as usize) as u32;
    for &(t, w) in items {
        if x < w {
            return t;
        }
        x -= w;
    }
    items[0].0
}

fn built(style: &'static str, geo: Geo, main: &'static [(Stuff, u32)], face: bool) -> Built {
    Built {
        style,
        geo,
        main,
        second: Stuff::Plastic,
        face,
        fixed: None,
    }
}

fn finish(id: u32, family: Family, mut b: Built, rng: &mut Rng) -> KindParams {
    let main = b
        .fixed
        .unwrap_or_else(|| Material::draw(weighted(rng, b.main), rng));
    let mut second = Material::draw(b.second, rng);
    if family == Family::Board {
        second = Material {
            albedo: [0.05, 0.05, 0.055],
            spec: 0.3,
            shininess: 14,
            brushed: 0.0,
            env: 0.0,
        };
    }
    // Stickers are mostly white, yellow or silver; paint stripes any clear colour.
    let sticker = rng.chance(0.6);
    let deco = if sticker && family != Family::Board {
        let base: V3 = *rng
            .choose(&[
                [0.9, 0.9, 0.88],
                [0.9, 0.9, 0.88],
                [0.92, 0.8, 0.15],
                [0.72, 0.73, 0.75],
                [0.85, 0.3, 0.1],
            ])
            .unwrap_or(&[0.9, 0.9, 0.88]);
        Material {
            albedo: base,
            spec: 0.25,
            shininess: 14,
            brushed: 0.0,
            env: 0.0,
        }
    } else {
        let mut m = Material::other_than(&main, rng);
        m.brushed = 0.0;
        m
    };
    let ink = if family == Family::Board {
        if luma(&main.albedo) > 0.45 {
            [0.06, 0.06, 0.06]
        } else {
            [0.9, 0.9, 0.88]
        }
    } else if luma(&deco.albedo) > 0.4 {
        [0.05, 0.05, 0.06]
    } else {
        [0.92, 0.92, 0.9]
    };
    let bright_c: V3 = *rng
        .choose(&[
            [0.78, 0.78, 0.76],
            [0.86, 0.7, 0.32],
            [0.72, 0.72, 0.7],
            [0.8, 0.5, 0.32],
        ])
        .unwrap_or(&[0.78, 0.78, 0.76]);
    let bright = Material {
        albedo: bright_c,
        spec: 0.9,
        shininess: 40,
        brushed: 0.0,
        env: 0.4,
    };
    if let Geo::Flat(f) = &mut b.geo {
        // An arc's coordinates are the straight strip's, centred by construction.
        if f.arc.is_none() {
            centre(f);
        }
    }
    decorate(&mut b, rng);
    let (half, top) = extents(&b.geo);
    KindParams {
        id,
        family,
        style: b.style,
        palette: Palette {
            main,
            second,
            deco,
            ink,
            bright,
        },
        half,
        top,
        geo: b.geo,
    }
}

/// Stripes, labels and paint dots on a share of kinds.
fn decorate(b: &mut Built, rng: &mut Rng) {
    let pick = rng.below(100);
    let seed = rng.next_u64() as u32;
    match &mut b.geo {
        Geo::Flat(f) if b.face && f.arc.is_none() => {
            let [u0, v0, u1, v1] = aabb(&f.outer);
            let (hu, hv) = ((u1 - u0) * 0.5, (v1 - v0) * 0.5);
            let (cu, cv) = ((u0 + u1) * 0.5, (v0 + v1) * 0.5);
            match pick {
                0..=17 => {
                    let w = range(rng, 1.5, (hu * 0.25).clamp(1.6, 6.0));
                    let at = cu + range(rng, -0.6, 0.6) * hu;
                    f.feats.push(Feat::new(
                        Prim::rbox(at, cv, 0.0, w, hv + 1.0, 0.0),
                        Op::Paint,
                        Slot::Deco,
                    ));
                }
                18..=35 if hu > 9.0 && hv > 6.0 => {
                    let lu = range(rng, 0.3, 0.6) * hu;
                    let lv = range(rng, 0.3, 0.55) * hv;
                    let at = (
                        cu + range(rng, -0.3, 0.3) * hu,
                        cv + range(rng, -0.3, 0.3) * hv,
                    );
                    let row = range(rng, 1.2, 2.4).min(lv * 0.7);
                    f.feats.push(
                        Feat::new(
                            Prim::rbox(at.0, at.1, 0.0, lu, lv, 0.6),
                            Op::Label(row),
                            Slot::Deco,
                        )
                        .seed(seed),
                    );
                }
                36..=43 => {
                    let r = range(rng, 1.2, 3.0);
                    f.feats.push(Feat::new(
                        Prim::circle(
                            cu + range(rng, -0.5, 0.5) * hu,
                            cv + range(rng, -0.5, 0.5) * hv,
                            r,
                        ),
                        Op::Paint,
                        Slot::Deco,
                    ));
                }
                _ => {}
            }
        }
        Geo::Lathe(l) => {
            let u0 = l.segs.first().map(|s| s.u0).unwrap_or(0.0);
            let u1 = l.segs.last().map(|s| s.u1).unwrap_or(0.0);
            let len = u1 - u0;
            match pick {
                0..=24 => {
                    for _ in 0..int(rng, 1, 3) {
                        let w = range(rng, 1.0, (len * 0.08).clamp(1.1, 5.0));
                        let at = u0 + range(rng, 0.15, 0.85) * len;
                        l.marks.push(Mark {
                            u0: at - w,
                            u1: at + w,
                            op: MarkOp::Band,
                            slot: Slot::Deco,
                        });
                    }
                }
                25..=37 if len > 30.0 && b.face => {
                    let w = range(rng, 0.25, 0.45) * len;
                    let at = u0 + range(rng, 0.35, 0.65) * len;
                    l.seed = seed;
                    l.marks.push(Mark {
                        u0: at - w * 0.5,
                        u1: at + w * 0.5,
                        op: MarkOp::Label,
                        slot: Slot::Deco,
                    });
                }
                _ => {}
            }
        }
        _ => {}
    }
}

fn aabb(prims: &[Prim]) -> [f32; 4] {
    let mut b = [f32::MAX, f32::MAX, f32::MIN, f32::MIN];
    for p in prims {
        let a = p.aabb();
        b = [
            b[0].min(a[0]),
            b[1].min(a[1]),
            b[2].max(a[2]),
            b[3].max(a[3]),
        ];
    }
    b
}

/// Moves a flat part so that the middle of its outline (folded, for a bent part) sits at
/// the origin, which the scene takes as its pickup-independent centre of rotation.
fn centre(f: &mut Flat) {
    let [u0, v0, mut u1, v1] = aabb(&f.outer);
    if let Some(b) = f.bend {
        if u1 > b.u0 {
            u1 = b.u0 + (u1 - b.u0) * b.c;
        }
    }
    let (du, dv) = (-(u0 + u1) * 0.5, -(v0 + v1) * 0.5);
    for p in f.outer.iter_mut().chain(f.cuts.iter_mut()) {
        *p = p.shifted(du, dv);
    }
    for x in f.feats.iter_mut() {
        *x = x.shifted(du, dv);
    }
    if let Some(b) = &mut f.bend {
        b.u0 += du;
    }
    if let Tex::Serrate { from, to, .. } = &mut f.tex {
        *from += du;
        *to += du;
    }
}

fn extents(g: &Geo) -> ([f32; 2], f32) {
    match g {
        Geo::Flat(f) => {
            let [u0, v0, u1, v1] = aabb(&f.outer);
            // Dots may land on a raised feature: their lift adds to the highest other one.
            let dots = f
                .feats
                .iter()
                .filter(|x| matches!(x.op, Op::Dots(..)))
                .map(|x| x.lift())
                .fold(0.0f32, f32::max);
            let raised = f
                .feats
                .iter()
                .filter(|x| !matches!(x.op, Op::Dots(..)))
                .map(|x| x.lift())
                .fold(0.0f32, f32::max);
            let lift = raised + dots;
            let prof = f
                .radial
                .iter()
                .map(|b| b.h0.max(b.h1) + b.bump.max(0.0))
                .fold(0.0f32, f32::max);
            let mut top = (f.t + lift).max(prof);
            let mut half = [u0.abs().max(u1.abs()), v0.abs().max(v1.abs())];
            if let Some(a) = f.arc {
                // The strip's straight half length and width, bent round the arc.
                let (hl, hw) = (half[0], half[1]);
                let th = (hl / a.r).min(PI * 0.5);
                half = [a.r * th.sin() + hw, a.off + hw];
            }
            if let Some(b) = f.bend {
                let unfolded = u1 - b.u0;
                if unfolded > 0.0 {
                    top = top.max(unfolded * b.s + f.t * b.c);
                    let folded = b.u0 + unfolded * b.c;
                    half[0] = u0.abs().max(folded.abs());
                }
            }
            ([half[0] + 0.5, half[1] + 0.5], top)
        }
        Geo::Lathe(l) => {
            let r = l.segs.iter().map(|s| s.r0.max(s.r1)).fold(0.0f32, f32::max);
            ([l.hl() + 0.5, r + 0.5], l.rest + r)
        }
        Geo::Spring(s) => {
            let h = s.half();
            ([h[0] + 0.5, h[1] + 0.5], 2.0 * (s.rm + s.rw))
        }
    }
}

/// Holes along the segment from a to b, about `pitch` apart, `inset` from either end.
fn holes_along(a: (f32, f32), b: (f32, f32), inset: f32, pitch: f32, r: f32) -> Vec<Prim> {
    let len = (b.0 - a.0).hypot(b.1 - a.1);
    let usable = len - 2.0 * inset;
    if usable < 0.0 {
        return Vec::new();
    }
    let n = ((usable / pitch.max(1.0)).floor() as usize + 1).min(8);
    (0..n)
        .map(|i| {
            let t = if n == 1 {
                0.5
            } else {
                (inset + usable * i as f32 / (n - 1) as f32) / len
            };
            Prim::circle(a.0 + (b.0 - a.0) * t, a.1 + (b.1 - a.1) * t, r)
        })
        .collect()
}

fn countersinks(f: &mut Flat, holes: &[Prim], rng: &mut Rng) {
    if !rng.chance(0.3) {
        return;
    }
    let depth = (f.t * 0.35).min(1.2);
    for h in holes {
        if let Prim::Circle { cu, cv, r } = *h {
            f.feats.push(
                Feat::new(
                    Prim::ring(cu, cv, r, r * 1.7),
                    Op::Recess(depth),
                    Slot::Main,
                )
                .shade(0.85),
            );
        }
    }
}

#[cfg(test)]
mod golden_tests;
#[cfg(test)]
mod tests;
