//! Procedural part kinds: thousands of industrial parts, each a pure function of its id.
//! `kind(42)` draws family, sub-type, shape parameters, proportions, size, materials and
//! stripes or printed labels from a random stream seeded by the id alone, so kind 42 looks
//! the same in every scene, every run and every dataset; its pose, light and background are
//! the scene's business. Owns the catalogue of families and their parameter ranges; knows
//! nothing of pixels, scenes or episodes.

mod geo;
mod material;

use std::f32::consts::{PI, TAU};

pub use material::Material;

pub(crate) use geo::{text_ink, Geo, Slot, Surf};
pub(crate) use material::{hsv as hsv_colour, luma};

use super::parts::V3;
use crate::domain::Rng;
use geo::{
    Arc, Band, Bend, Feat, Finish, Flat, Lathe, Mark, MarkOp, Op, Prim, Seg, Spring, TeethStyle,
    Tex,
};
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

fn plate(rng: &mut Rng) -> Built {
    let t = if rng.chance(0.6) {
        range(rng, 1.0, 3.0)
    } else {
        range(rng, 3.0, 8.0)
    };
    let shape = rng.below(8);
    let (style, outer, minor, round) = match shape {
        0 | 1 => {
            let hu = range(rng, 10.0, 58.0);
            let hv = (hu * range(rng, 0.25, 1.0)).max(7.5);
            let cr = if rng.chance(0.3) {
                0.3
            } else {
                range(rng, 1.0, (hv * 0.5).min(9.0))
            };
            (
                "plate",
                vec![Prim::rbox(0.0, 0.0, 0.0, hu, hv, cr)],
                hv,
                false,
            )
        }
        2 => {
            let n = *rng.choose(&[3u32, 5, 6, 8]).unwrap_or(&6);
            // Inradius from a circumradius of 10 to 55 mm, so triangles stay in size.
            let r = range(rng, 10.0, 55.0) * (PI / n as f32).cos();
            (
                "polygon plate",
                vec![Prim::ngon(n, r, range(rng, 0.5, r * 0.3), 0.0, 0.0)],
                r,
                true,
            )
        }
        3 => {
            let r = range(rng, 10.0, 50.0);
            ("disc", vec![Prim::circle(0.0, 0.0, r)], r, true)
        }
        4 => {
            let r = range(rng, 6.0, 24.0);
            let l = range(rng, r * 0.8, 58.0 - r);
            (
                "obround plate",
                vec![Prim::capsule((-l, 0.0), (l, 0.0), r)],
                r,
                false,
            )
        }
        5 => {
            let a = range(rng, 15.0, 55.0);
            let w = range(rng, 5.0, a * 0.45);
            (
                "cross plate",
                vec![
                    Prim::rbox(0.0, 0.0, 0.0, a, w, 1.0),
                    Prim::rbox(0.0, 0.0, 0.0, w, a * range(rng, 0.5, 1.0), 1.0),
                ],
                w,
                false,
            )
        }
        6 => {
            let hu = range(rng, 12.0, 40.0);
            let hv = (hu * range(rng, 0.4, 0.9)).max(7.5);
            let ear = hv * range(rng, 0.5, 0.9);
            (
                "tab plate",
                vec![
                    Prim::rbox(0.0, 0.0, 0.0, hu, hv, range(rng, 0.5, 4.0)),
                    Prim::circle(hu, 0.0, ear),
                ],
                hv.min(ear),
                false,
            )
        }
        _ => {
            // A hinge: two leaves with a knuckle along the middle.
            let hu = range(rng, 12.0, 45.0);
            let hv = range(rng, 10.0, 35.0);
            let tt = range(rng, 1.0, 2.0);
            let mut f = Flat::new(vec![Prim::rbox(0.0, 0.0, 0.0, hu, hv, 1.0)], tt);
            let kr = range(rng, 2.0, 4.0);
            f.feats.push(Feat::new(
                Prim::rbox(0.0, 0.0, 0.0, hu, kr, 0.0),
                Op::Cyl(kr * 1.6),
                Slot::Main,
            ));
            let segs = int(rng, 3, 5);
            for k in 1..segs {
                let at = -hu + 2.0 * hu * k as f32 / segs as f32;
                f.feats.push(
                    Feat::new(
                        Prim::rbox(at, 0.0, 0.0, 0.25, kr, 0.0),
                        Op::Paint,
                        Slot::Dark,
                    )
                    .shade(1.0),
                );
            }
            let n = int(rng, 2, 3);
            let r = range(rng, 1.5, (hv * 0.15).clamp(1.6, 3.0));
            let mut holes = Vec::new();
            for side in [-1.0, 1.0] {
                holes.extend(holes_along(
                    (-hu, side * (kr + (hv - kr) * 0.55)),
                    (hu, side * (kr + (hv - kr) * 0.55)),
                    hu * 2.0 / (n as f32 + 1.0),
                    hu * 0.6,
                    r,
                ));
            }
            countersinks(&mut f, &holes, rng);
            f.cuts = holes;
            centre(&mut f);
            return built("hinge", Geo::Flat(f), METALLIC, false);
        }
    };
    let mut f = Flat::new(outer, t);
    let [u0, v0, u1, v1] = aabb(&f.outer);
    let (hu, hv) = ((u1 - u0) * 0.5, (v1 - v0) * 0.5);
    let hole_r = range(rng, 1.5, (minor * 0.22).clamp(1.6, 6.0));
    let inset = hole_r + range(rng, 2.0, 5.0);
    let mut holes = Vec::new();
    let mut centre_free = true;
    if round {
        if rng.chance(0.7) {
            holes.push(Prim::circle(0.0, 0.0, range(rng, hole_r, minor * 0.35)));
            centre_free = false;
        }
        if rng.chance(0.7) {
            let n = int(rng, 3, 8);
            let rr = (minor - inset).max(hole_r * 2.0);
            let ph = rng.range(0.0, TAU);
            for k in 0..n {
                let a = ph + TAU * k as f32 / n as f32;
                holes.push(Prim::circle(rr * a.cos(), rr * a.sin(), hole_r));
            }
        }
    } else {
        match rng.below(5) {
            0 => {
                for (su, sv) in [(-1.0, -1.0), (1.0, -1.0), (-1.0, 1.0), (1.0, 1.0)] {
                    holes.push(Prim::circle(su * (hu - inset), sv * (hv - inset), hole_r));
                }
            }
            1 => {
                for su in [-1.0, 1.0] {
                    holes.push(Prim::circle(su * (hu - inset), 0.0, hole_r));
                }
            }
            2 => holes.extend(holes_along(
                (-hu, 0.0),
                (hu, 0.0),
                inset,
                range(rng, 3.0, 6.0) * hole_r,
                hole_r,
            )),
            3 => {
                let (nu, nv) = (int(rng, 2, 3), int(rng, 2, 3));
                for i in 0..nu {
                    for j in 0..nv {
                        let x = -hu + inset + (2.0 * (hu - inset)) * i as f32 / (nu - 1) as f32;
                        let y = -hv + inset + (2.0 * (hv - inset)) * j as f32 / (nv - 1) as f32;
                        holes.push(Prim::circle(x, y, hole_r));
                    }
                }
            }
            _ => {}
        }
        if holes
            .iter()
            .all(|h| h.bound().0.abs() > hole_r * 3.0 || h.bound().1.abs() > hole_r * 3.0)
            && rng.chance(0.4)
        {
            let l = range(rng, hu * 0.2, hu * 0.55);
            let w = range(rng, 1.5, (hv * 0.25).clamp(1.6, 4.0));
            holes.push(Prim::capsule((-l, 0.0), (l, 0.0), w));
            centre_free = false;
        }
    }
    if centre_free && rng.chance(0.18) && minor > 12.0 {
        // A window: the plate becomes a frame.
        let k = range(rng, 0.35, 0.55);
        holes.push(if round {
            Prim::circle(0.0, 0.0, minor * k)
        } else {
            Prim::rbox(0.0, 0.0, 0.0, hu * k, hv * k, range(rng, 0.5, 4.0))
        });
    } else if rng.chance(0.3) && !round && hv > 10.0 {
        // Slots across the plate.
        let n = int(rng, 1, 2);
        let sl = range(rng, hv * 0.2, hv * 0.45);
        let w = range(rng, 1.5, 3.5);
        for k in 0..n {
            let at = if n == 1 {
                hu * range(rng, -0.3, 0.3)
            } else {
                hu * (k as f32 - 0.5) * 0.9
            };
            holes.push(Prim::capsule((at, -sl), (at, sl), w));
        }
    }
    countersinks(&mut f, &holes, rng);
    if rng.chance(0.25) {
        f.tex = Tex::Grain {
            amp: range(rng, 0.04, 0.12),
            seed: rng.next_u64() as u32,
        };
    }
    f.cuts = holes;
    built(style, Geo::Flat(f), ANY, true)
}

fn washer(rng: &mut Rng) -> Built {
    let pick = rng.below(8);
    let (style, f, stuff) = match pick {
        0 | 1 => {
            let ro = range(rng, 7.5, 25.0);
            let mut f = Flat::new(vec![Prim::circle(0.0, 0.0, ro)], range(rng, 0.8, 3.0));
            f.cuts = vec![Prim::circle(0.0, 0.0, ro * range(rng, 0.35, 0.65))];
            ("flat washer", f, METALLIC)
        }
        2 => {
            let ro = range(rng, 12.0, 30.0);
            let mut f = Flat::new(vec![Prim::circle(0.0, 0.0, ro)], range(rng, 1.0, 2.5));
            f.cuts = vec![Prim::circle(0.0, 0.0, ro * range(rng, 0.15, 0.3))];
            ("fender washer", f, METALLIC)
        }
        3 => {
            let ro = range(rng, 7.5, 16.0);
            let w = range(rng, 1.8, (ro * 0.35).min(5.0));
            let mut f = Flat::new(vec![Prim::circle(0.0, 0.0, ro)], w * range(rng, 0.7, 1.0));
            let a = range(rng, -0.5, 0.5);
            f.cuts = vec![
                Prim::circle(0.0, 0.0, ro - w),
                Prim::rbox(ro - w * 0.5, 0.0, a, w, range(rng, 0.5, 1.2), 0.0),
            ];
            ("split lock washer", f, METALLIC)
        }
        4 => {
            let ro = range(rng, 8.0, 20.0);
            let ri = ro * range(rng, 0.4, 0.6);
            let z = int(rng, 8, 14);
            let mut f = Flat::new(vec![], range(rng, 0.6, 1.2));
            if rng.chance(0.5) {
                f.outer = vec![Prim::teeth(
                    z,
                    ri + (ro - ri) * 0.45,
                    ro,
                    TeethStyle::Spur,
                    0.0,
                )];
                f.cuts = vec![Prim::circle(0.0, 0.0, ri)];
            } else {
                f.outer = vec![Prim::circle(0.0, 0.0, ro)];
                f.cuts = vec![Prim::teeth(
                    z,
                    ri,
                    ri + (ro - ri) * 0.5,
                    TeethStyle::Spur,
                    0.0,
                )];
            }
            ("toothed lock washer", f, METALLIC)
        }
        5 => {
            let ro = range(rng, 8.0, 25.0);
            let w = range(rng, 1.5, (ro * 0.2).min(4.0));
            let ri = ro - w;
            let gap = range(rng, 0.35, 0.7);
            let hv = ro * (gap * 0.5).sin();
            let lug = w * range(rng, 1.0, 1.4);
            let rl = ri - lug * 0.2;
            // Lugs start just past the gap, so that the gap's cut leaves them whole.
            let a = ((hv + lug + 0.4) / rl).clamp(0.0, 0.95).asin();
            let mut outer = vec![Prim::ring(0.0, 0.0, ri, ro)];
            let mut cuts = vec![Prim::rbox(ri + w * 0.5, 0.0, 0.0, w, hv, 0.0)];
            for s in [-1.0, 1.0] {
                let (lu, lv) = (rl * a.cos(), s * rl * a.sin());
                outer.push(Prim::circle(lu, lv, lug));
                cuts.push(Prim::circle(lu, lv, lug * 0.42));
            }
            let mut f = Flat::new(outer, range(rng, 0.8, 1.8));
            f.cuts = cuts;
            ("circlip", f, METALLIC)
        }
        6 => {
            let ro = range(rng, 8.0, 18.0);
            let ri = ro * range(rng, 0.45, 0.6);
            let mut f = Flat::new(vec![Prim::circle(0.0, 0.0, ro)], range(rng, 1.0, 2.0));
            f.cuts = vec![Prim::circle(0.0, 0.0, ri)];
            f.feats.push(Feat::new(
                Prim::ring(0.0, 0.0, ri, ri + (ro - ri) * range(rng, 0.35, 0.55)),
                Op::Raise(range(rng, 0.6, 1.2)),
                Slot::Second,
            ));
            let mut b = built("sealing washer", Geo::Flat(f), METALLIC, false);
            b.second = Stuff::Rubber;
            return b;
        }
        _ => {
            let ro = range(rng, 7.5, 20.0);
            let mut f = Flat::new(vec![Prim::circle(0.0, 0.0, ro)], range(rng, 3.0, 12.0));
            f.cuts = vec![Prim::circle(0.0, 0.0, ro * range(rng, 0.4, 0.78))];
            ("spacer ring", f, ANY)
        }
    };
    built(style, Geo::Flat(f), stuff, false)
}

fn nut(rng: &mut Rng) -> Built {
    let r_in = range(rng, 6.5, 20.0);
    let r_c = r_in / (PI / 6.0).cos();
    let t = 2.0 * r_in * range(rng, 0.4, 0.9);
    let bore = r_in * range(rng, 0.5, 0.62);
    let hex = Prim::ngon(6, r_in, 0.0, 0.0, r_c * 0.94);
    let chamfer = |t: f32| Band {
        r0: r_in * 0.93,
        r1: r_c + 0.5,
        h0: t,
        h1: t - r_in * 0.15,
        bump: 0.0,
        slot: Slot::Main,
        shade: 0.9,
    };
    let thread = |f: &mut Flat| {
        f.feats.push(Feat::new(
            Prim::ring(0.0, 0.0, bore, bore + 1.0),
            Op::Thread,
            Slot::Dark,
        ))
    };
    let pick = rng.below(20);
    let (style, f) = match pick {
        0..=6 => {
            let mut f = Flat::new(vec![hex], t);
            f.cuts = vec![Prim::circle(0.0, 0.0, bore)];
            f.radial = vec![chamfer(t)];
            thread(&mut f);
            ("hex nut", f)
        }
        7 => {
            let mut f = Flat::new(vec![Prim::ngon(4, r_in, 0.4, 0.0, 0.0)], t * 0.8);
            f.cuts = vec![Prim::circle(0.0, 0.0, bore)];
            thread(&mut f);
            ("square nut", f)
        }
        8..=9 => {
            let tf = range(rng, 1.2, 2.5);
            let mut f = Flat::new(vec![Prim::circle(0.0, 0.0, r_c * range(rng, 1.2, 1.4))], tf);
            f.cuts = vec![Prim::circle(0.0, 0.0, bore)];
            f.feats.push(Feat::new(hex, Op::Raise(t - tf), Slot::Main));
            thread(&mut f);
            ("flange nut", f)
        }
        10..=11 => {
            let mut f = Flat::new(vec![hex], t * 0.75);
            f.cuts = vec![Prim::circle(0.0, 0.0, bore)];
            f.radial = vec![chamfer(t * 0.75)];
            f.feats.push(Feat::new(
                Prim::ring(0.0, 0.0, bore, r_in * 0.92),
                Op::Raise(t * 0.25),
                Slot::Main,
            ));
            f.feats.push(Feat::new(
                Prim::ring(0.0, 0.0, bore, bore + (r_in - bore) * 0.45),
                Op::Paint,
                Slot::Second,
            ));
            let mut b = built("nylon lock nut", Geo::Flat(f), METALLIC, false);
            b.second = Stuff::Plastic;
            return b;
        }
        12..=13 => {
            let mut f = Flat::new(vec![hex], t * 0.7);
            f.radial = vec![chamfer(t * 0.7)];
            let dome = r_in * range(rng, 0.75, 0.9);
            f.feats.push(Feat::new(
                Prim::circle(0.0, 0.0, dome),
                Op::Dome(dome * range(rng, 0.6, 1.0)),
                if rng.chance(0.5) {
                    Slot::Bright
                } else {
                    Slot::Main
                },
            ));
            ("cap nut", f)
        }
        14 => {
            let mut f = Flat::new(vec![hex], t);
            f.cuts = vec![Prim::circle(0.0, 0.0, bore)];
            f.radial = vec![chamfer(t)];
            for k in 0..6 {
                let a = PI / 6.0 + k as f32 * PI / 3.0;
                let m = (bore + r_c) * 0.5;
                f.feats.push(Feat::new(
                    Prim::rbox(
                        m * a.cos(),
                        m * a.sin(),
                        a,
                        (r_c - bore) * 0.55,
                        r_in * 0.14,
                        0.0,
                    ),
                    Op::Recess(t * 0.3),
                    Slot::Dark,
                ));
            }
            thread(&mut f);
            ("castle nut", f)
        }
        15..=16 => {
            let hub = r_in * 0.8;
            let wl = range(rng, hub * 1.0, hub * 1.8);
            let ww = hub * range(rng, 0.3, 0.45);
            let mut f = Flat::new(
                vec![
                    Prim::circle(0.0, 0.0, hub),
                    Prim::capsule((-hub - wl, 0.0), (hub + wl, 0.0), ww),
                ],
                range(rng, 2.0, 3.5),
            );
            f.feats.push(Feat::new(
                Prim::ring(0.0, 0.0, bore * 0.8, hub),
                Op::Raise(t * 0.6),
                Slot::Main,
            ));
            f.cuts = vec![Prim::circle(0.0, 0.0, bore * 0.8)];
            ("wing nut", f)
        }
        _ => {
            let r = r_in * range(rng, 1.2, 1.6);
            let mut f = Flat::new(
                vec![Prim::teeth(
                    int(rng, 24, 40),
                    r - 0.7,
                    r,
                    TeethStyle::Lobed,
                    0.0,
                )],
                t * 0.5,
            );
            f.cuts = vec![Prim::circle(0.0, 0.0, bore)];
            f.feats.push(Feat::new(
                Prim::ring(0.0, 0.0, bore, r * 0.6),
                Op::Raise(t * 0.5),
                Slot::Main,
            ));
            thread(&mut f);
            ("thumb nut", f)
        }
    };
    built(style, Geo::Flat(f), METALLIC, false)
}

fn bracket(rng: &mut Rng) -> Built {
    let w = range(rng, 8.0, 25.0);
    let hw = w * 0.5;
    let t = range(rng, 1.5, 5.0);
    let l1 = range(rng, 25.0, 105.0);
    let l2 = range(rng, 15.0, l1.min(80.0));
    let hr = range(rng, 1.5, (w * 0.28).min(4.5));
    let pitch = hr * range(rng, 3.0, 5.0);
    let cr = range(rng, 0.5, hw * 0.9);
    let slots = rng.chance(0.3);
    let mut holes = Vec::new();
    let arm_holes = |a: (f32, f32), b: (f32, f32), holes: &mut Vec<Prim>| {
        if slots {
            let (dx, dy) = (b.0 - a.0, b.1 - a.1);
            let len = dx.hypot(dy);
            if len > 4.0 * hr + 2.0 * w {
                let (ux, uy) = (dx / len, dy / len);
                let s = (len - 2.0 * w).min(hr * 6.0) * 0.5;
                let m = ((a.0 + b.0) * 0.5, (a.1 + b.1) * 0.5);
                holes.push(Prim::capsule(
                    (m.0 - ux * s, m.1 - uy * s),
                    (m.0 + ux * s, m.1 + uy * s),
                    hr,
                ));
            }
        } else {
            holes.extend(holes_along(a, b, hw.max(hr + 2.0), pitch, hr));
        }
    };
    let pick = rng.below(20);
    let (style, mut f) = match pick {
        0..=4 => {
            let outer = vec![
                Prim::rbox((l1 - w) * 0.5, 0.0, 0.0, l1 * 0.5, hw, cr),
                Prim::rbox(0.0, (l2 - w) * 0.5, 0.0, hw, l2 * 0.5, cr),
            ];
            arm_holes((hw, 0.0), (l1 - w * 0.5, 0.0), &mut holes);
            arm_holes((0.0, hw), (0.0, l2 - w * 0.5), &mut holes);
            let mut f = Flat::new(outer, t);
            if rng.chance(0.35) {
                f.feats.push(Feat::new(
                    Prim::rbox(hw * 1.2, hw * 1.2, PI / 4.0, w * 0.55, w * 0.14, 0.5),
                    Op::Raise(t * 0.6),
                    Slot::Main,
                ));
            }
            ("L bracket", f)
        }
        5..=7 => {
            let outer = vec![
                Prim::rbox(0.0, 0.0, 0.0, l1 * 0.5, hw, cr),
                Prim::rbox(0.0, l2 * 0.5, 0.0, hw, l2 * 0.5, cr),
            ];
            arm_holes((-l1 * 0.5, 0.0), (-hw, 0.0), &mut holes);
            arm_holes((hw, 0.0), (l1 * 0.5, 0.0), &mut holes);
            arm_holes((0.0, hw), (0.0, l2), &mut holes);
            ("T bracket", Flat::new(outer, t))
        }
        8..=10 => {
            let l2 = l2.min(l1 * 0.8);
            let outer = vec![
                Prim::rbox(0.0, 0.0, 0.0, l1 * 0.5, hw, cr),
                Prim::rbox(-(l1 * 0.5 - hw), l2 * 0.5, 0.0, hw, l2 * 0.5, cr),
                Prim::rbox(l1 * 0.5 - hw, l2 * 0.5, 0.0, hw, l2 * 0.5, cr),
            ];
            arm_holes((-l1 * 0.5 + w, 0.0), (l1 * 0.5 - w, 0.0), &mut holes);
            for s in [-1.0, 1.0] {
                arm_holes(
                    (s * (l1 * 0.5 - hw), hw),
                    (s * (l1 * 0.5 - hw), l2),
                    &mut holes,
                );
            }
            ("U bracket", Flat::new(outer, t))
        }
        11..=14 => {
            let a = range(rng, 0.45, 2.7);
            // An obtuse angle adds the second arm's length to the first's.
            let l2 = if a.cos() < 0.0 {
                l2.min((118.0 - l1 - w) / -a.cos()).max(15.0)
            } else {
                l2
            };
            let l1 = l1.min(118.0 - w - l2 * (-a.cos()).max(0.0));
            let b = (l2 * a.cos(), l2 * a.sin());
            let outer = vec![
                Prim::capsule((0.0, 0.0), (l1 - hw, 0.0), hw),
                Prim::capsule((0.0, 0.0), b, hw),
            ];
            arm_holes((0.0, 0.0), (l1 - hw, 0.0), &mut holes);
            arm_holes((b.0 * 0.15, b.1 * 0.15), b, &mut holes);
            ("angled bracket", Flat::new(outer, t))
        }
        _ => {
            // A leg bent up out of the table: foreshortened from above, rising in depth.
            let phi = range(rng, 0.45, 1.3);
            let w2 = if rng.chance(0.4) {
                w * range(rng, 0.6, 1.0)
            } else {
                w
            };
            let l2 = l2.min(45.0);
            let l1 = l1.min(116.0 - l2 * phi.cos());
            let outer = vec![
                Prim::rbox(-l1 * 0.5, 0.0, 0.0, l1 * 0.5, hw, cr),
                Prim::rbox(
                    l2 * 0.5,
                    0.0,
                    0.0,
                    l2 * 0.5 + 0.01,
                    w2 * 0.5,
                    cr.min(w2 * 0.45),
                ),
            ];
            arm_holes((-l1, 0.0), (-hw, 0.0), &mut holes);
            arm_holes((hw, 0.0), (l2, 0.0), &mut holes);
            let mut f = Flat::new(outer, t);
            f.bend = Some(Bend {
                u0: 0.0,
                c: phi.cos(),
                s: phi.sin(),
            });
            f.feats.push(
                Feat::new(
                    Prim::rbox(0.0, 0.0, 0.0, t * 0.6, hw, 0.0),
                    Op::Paint,
                    Slot::Main,
                )
                .shade(0.8),
            );
            ("bent bracket", f)
        }
    };
    countersinks(&mut f, &holes, rng);
    f.cuts = holes;
    centre(&mut f);
    built(style, Geo::Flat(f), METALLIC, true)
}

fn seg(u0: f32, u1: f32, r0: f32, r1: f32, finish: Finish) -> Seg {
    Seg {
        u0,
        u1,
        r0,
        r1,
        finish,
        slot: Slot::Main,
    }
}

/// Lays segments (length, radius at start, radius at end, finish) end to end, centred.
fn lay(parts: &[(f32, f32, f32, Finish)]) -> Vec<Seg> {
    let total: f32 = parts.iter().map(|p| p.0).sum();
    let mut u = -total * 0.5;
    parts
        .iter()
        .map(|&(l, r0, r1, f)| {
            let s = seg(u, u + l, r0, r1, f);
            u += l;
            s
        })
        .collect()
}

fn shaft(rng: &mut Rng) -> Built {
    let pick = rng.below(40);
    let mut marks = Vec::new();
    let mut face = true;
    let (style, segs, stuff, second) = match pick {
        0..=9 => {
            let total = range(rng, 40.0, 118.0);
            let n = int(rng, 2, 5) as usize;
            let rmax = range(rng, 3.5, 12.0);
            let big = rng.below(n);
            let mut w: Vec<f32> = (0..n).map(|_| rng.range(0.5, 1.5)).collect();
            let sw: f32 = w.iter().sum();
            w.iter_mut().for_each(|x| *x *= total / sw);
            let mut parts = Vec::new();
            let ch = range(rng, 0.5, 1.2);
            for (i, &l) in w.iter().enumerate() {
                let r = if i == big {
                    rmax
                } else {
                    rmax * range(rng, 0.5, 0.92)
                };
                let thread = (i == 0 || i == n - 1) && i != big && rng.chance(0.3);
                let fin = if thread {
                    Finish::Thread(range(rng, 1.0, 2.0))
                } else {
                    Finish::Plain
                };
                if i == 0 {
                    parts.push((ch, r - ch, r, Finish::Plain));
                    parts.push((l - ch, r, r, fin));
                } else if i == n - 1 {
                    parts.push((l - ch, r, r, fin));
                    parts.push((ch, r, r - ch, Finish::Plain));
                } else {
                    parts.push((l, r, r, fin));
                }
            }
            let segs = lay(&parts);
            let bs = segs
                .iter()
                .max_by(|a, b| (a.r0 * (a.u1 - a.u0)).total_cmp(&(b.r0 * (b.u1 - b.u0))))
                .copied();
            if let Some(b) = bs {
                if rng.chance(0.35) && b.u1 - b.u0 > 12.0 {
                    let k = (b.u1 - b.u0) * range(rng, 0.25, 0.4);
                    let m = (b.u0 + b.u1) * 0.5;
                    marks.push(Mark {
                        u0: m - k,
                        u1: m + k,
                        op: MarkOp::Keyway(b.r0 * 0.28),
                        slot: Slot::Dark,
                    });
                }
            }
            for _ in 0..int(rng, 0, 2) {
                let s = segs[rng.below(segs.len())];
                if s.u1 - s.u0 > 6.0 {
                    let at = s.u1 - range(rng, 2.0, 4.0);
                    marks.push(Mark {
                        u0: at - 0.5,
                        u1: at + 0.5,
                        op: MarkOp::Groove,
                        slot: Slot::Main,
                    });
                }
            }
            ("stepped shaft", segs, METALLIC, Stuff::Metal)
        }
        10..=13 => {
            let r = range(rng, 4.0, 14.0);
            let l = range(rng, 20.0, 110.0);
            let ch = range(rng, 0.4, 1.0);
            (
                "tube",
                lay(&[
                    (ch, r - ch, r, Finish::Plain),
                    (l, r, r, Finish::Plain),
                    (ch, r, r - ch, Finish::Plain),
                ]),
                ANY,
                Stuff::Metal,
            )
        }
        14..=19 => {
            let d = range(rng, 4.0, 16.0);
            let head = d * range(rng, 0.6, 0.7);
            let rc = d * 0.95;
            let len = range(rng, (2.0 * d).max(10.0), 112.0 - head);
            let thread = len * range(rng, 0.3, 1.0);
            let fin = if rng.chance(0.5) {
                Finish::HexCorner
            } else {
                Finish::HexFlat
            };
            let p = range(rng, 0.1, 0.16) * d;
            face = false;
            (
                "hex bolt",
                lay(&[
                    (head, rc, rc, fin),
                    (len - thread, d * 0.5, d * 0.5, Finish::Plain),
                    (thread - 0.8, d * 0.5, d * 0.5, Finish::Thread(p)),
                    (0.8, d * 0.5, d * 0.5 - 0.6, Finish::Plain),
                ]),
                METALLIC,
                Stuff::Metal,
            )
        }
        20..=23 => {
            let d = range(rng, 3.0, 12.0);
            let len = range(rng, (2.5 * d).max(12.0), 100.0);
            let p = range(rng, 0.1, 0.16) * d;
            let (name, head): (&'static str, Vec<(f32, f32, f32, Finish)>) = match rng.below(3) {
                0 => (
                    "socket screw",
                    vec![(d, d * 0.8, d * 0.8, Finish::Knurl(range(rng, 0.8, 1.4)))],
                ),
                1 => (
                    "countersunk screw",
                    vec![(d * 0.5, d, d * 0.5, Finish::Plain)],
                ),
                _ => (
                    "pan head screw",
                    vec![
                        (d * 0.2, d * 0.6, d * 0.9, Finish::Plain),
                        (d * 0.35, d * 0.9, d * 0.9, Finish::Plain),
                    ],
                ),
            };
            let mut parts = head;
            parts.push((len, d * 0.5, d * 0.5, Finish::Thread(p)));
            parts.push((0.6, d * 0.5, d * 0.5 - 0.5, Finish::Plain));
            face = false;
            (name, lay(&parts), METALLIC, Stuff::Metal)
        }
        24..=27 => {
            let r = range(rng, 2.0, 6.0);
            let l = range(rng, 14.0, 60.0);
            let ch = r * 0.25;
            face = false;
            (
                "dowel pin",
                lay(&[
                    (ch, r * 0.7, r, Finish::Plain),
                    (l, r, r, Finish::Plain),
                    (ch, r, r * 0.7, Finish::Plain),
                ]),
                METALLIC,
                Stuff::Metal,
            )
        }
        28..=29 => {
            let r = range(rng, 2.5, 7.0);
            let l = range(rng, 15.0, 70.0);
            let segs = lay(&[
                (r * 0.8, r * 1.5, r * 1.5, Finish::Plain),
                (l, r, r, Finish::Plain),
                (r * 0.3, r, r * 0.75, Finish::Plain),
            ]);
            let end = segs[1].u1 - r * 1.6;
            marks.push(Mark {
                u0: end - r * 0.45,
                u1: end + r * 0.45,
                op: MarkOp::Hole(r * 0.45),
                slot: Slot::Dark,
            });
            face = false;
            ("clevis pin", segs, METALLIC, Stuff::Metal)
        }
        30..=33 => {
            let rc = range(rng, 3.0, 6.5);
            let l = range(rng, 14.0, 45.0);
            let fin = if rng.chance(0.5) {
                Finish::HexCorner
            } else {
                Finish::HexFlat
            };
            let mut parts = vec![(l, rc, rc, fin)];
            if rng.chance(0.6) {
                let rs = rc * range(rng, 0.45, 0.6);
                parts.push((range(rng, 5.0, 10.0), rs, rs, Finish::Thread(rs * 0.3)));
            }
            face = false;
            ("standoff", lay(&parts), ANY, Stuff::Metal)
        }
        34..=36 => {
            let r = range(rng, 2.0, 8.0);
            let l = range(rng, 30.0, 118.0);
            let p = r * range(rng, 0.25, 0.35);
            face = false;
            (
                "threaded rod",
                lay(&[
                    (0.8, r - 0.6, r, Finish::Plain),
                    (l, r, r, Finish::Thread(p)),
                    (0.8, r, r - 0.6, Finish::Plain),
                ]),
                METALLIC,
                Stuff::Metal,
            )
        }
        _ => {
            let r = range(rng, 1.2, 3.0);
            let l = range(rng, 30.0, 98.0);
            let e1 = range(rng, 4.0, 10.0);
            let e2 = if rng.chance(0.7) {
                range(rng, 4.0, 10.0)
            } else {
                0.0
            };
            let core = r * range(rng, 0.4, 0.6);
            let mut parts = vec![(e1, core, core, Finish::Plain), (l, r, r, Finish::Plain)];
            if e2 > 0.0 {
                parts.push((e2, core, core, Finish::Plain));
            }
            let mut segs = lay(&parts);
            segs[0].slot = Slot::Second;
            if e2 > 0.0 {
                segs[2].slot = Slot::Second;
            }
            ("wire", segs, PLASTIC, Stuff::Metal)
        }
    };
    let rest = segs.iter().map(|s| s.r0.max(s.r1)).fold(0.0f32, f32::max);
    let mut b = built(
        style,
        Geo::Lathe(Lathe {
            segs,
            rest,
            marks,
            seed: 0,
        }),
        stuff,
        face,
    );
    b.second = second;
    b
}

fn spring(rng: &mut Rng) -> Built {
    let rm = range(rng, 3.5, 12.0);
    let rw = range(rng, 0.6, (rm * 0.25).min(2.2));
    let hooks = rng.chance(0.3);
    let (style, pitch, hl, closed) = if hooks {
        (
            "extension spring",
            2.0 * rw * 1.02,
            range(rng, 8.0, (58.0 - 2.0 * rm).max(9.0)),
            0.0,
        )
    } else {
        let hl = range(rng, 8.0, 50.0);
        let closed = if rng.chance(0.7) {
            (2.0 * rw * range(rng, 1.0, 2.5)).min(hl * 0.3)
        } else {
            0.0
        };
        (
            "compression spring",
            2.0 * rw * range(rng, 1.5, 3.8),
            hl,
            closed,
        )
    };
    built(
        style,
        Geo::Spring(Spring {
            hl,
            rm,
            rw,
            pitch,
            closed,
            hooks,
        }),
        &[(Stuff::Metal, 7), (Stuff::Paint, 3)],
        false,
    )
}

fn gear(rng: &mut Rng) -> Built {
    let r_tip = range(rng, 10.0, 55.0);
    let t = range(rng, 3.0, (r_tip * 0.5).clamp(3.5, 15.0));
    let pick = rng.below(10);
    let (style, teeth, r_root) = match pick {
        0..=4 => {
            let mut z = int(rng, 12, 60);
            let mut m = 2.0 * r_tip / (z as f32 + 2.0);
            if m < 0.6 {
                z = ((2.0 * r_tip / 0.6) as u32).saturating_sub(2).max(10);
                m = 2.0 * r_tip / (z as f32 + 2.0);
            }
            let r_root = r_tip - 2.25 * m;
            (
                "spur gear",
                Prim::teeth(z, r_root, r_tip, TeethStyle::Spur, 0.0),
                r_root,
            )
        }
        5..=6 => {
            let z = int(rng, 9, 40);
            let depth = (TAU * r_tip / z as f32 * 0.45).min(r_tip * 0.3);
            (
                "sprocket",
                Prim::teeth(z, r_tip - depth, r_tip, TeethStyle::Sprocket, 0.0),
                r_tip - depth,
            )
        }
        7 => {
            let z = int(rng, 10, 30);
            let depth = r_tip * range(rng, 0.1, 0.18);
            (
                "ratchet wheel",
                Prim::teeth(z, r_tip - depth, r_tip, TeethStyle::Ratchet, 0.0),
                r_tip - depth,
            )
        }
        _ => {
            // A pinion: few teeth on a small wheel with a long hub.
            let z = int(rng, 8, 16);
            let r_tip = r_tip.min(22.0);
            let m = 2.0 * r_tip / (z as f32 + 2.0);
            (
                "pinion",
                Prim::teeth(z, r_tip - 2.25 * m, r_tip, TeethStyle::Spur, 0.0),
                r_tip - 2.25 * m,
            )
        }
    };
    let mut f = Flat::new(vec![teeth], t);
    let bore = (r_root * range(rng, 0.12, 0.3)).max(1.5);
    let mut cuts = Vec::new();
    match rng.below(10) {
        0..=5 => cuts.push(Prim::circle(0.0, 0.0, bore)),
        6..=8 => {
            cuts.push(Prim::circle(0.0, 0.0, bore));
            cuts.push(Prim::rbox(bore, 0.0, 0.0, bore * 0.35, bore * 0.3, 0.0));
        }
        _ => cuts.push(Prim::ngon(6, bore, 0.2, 0.0, 0.0)),
    }
    let mut r_hub = bore;
    if rng.chance(0.5) || style == "pinion" {
        r_hub = (bore * range(rng, 1.6, 2.6)).min(r_root * 0.7);
        f.feats.push(Feat::new(
            Prim::ring(0.0, 0.0, bore, r_hub),
            Op::Raise(range(rng, 2.0, 10.0)),
            Slot::Main,
        ));
    }
    let rim = (r_root * 0.15).max(2.0);
    if r_root > 15.0 && rng.chance(0.5) {
        let r_in = (r_hub + 1.5).max(bore * 1.8);
        let r_out = r_root - rim;
        if r_out > r_in + 4.0 {
            f.feats.push(
                Feat::new(
                    Prim::ring(0.0, 0.0, r_in, r_out),
                    Op::Recess(t * range(rng, 0.25, 0.45)),
                    Slot::Main,
                )
                .shade(0.9),
            );
            if rng.chance(0.6) {
                let n = int(rng, 3, 6);
                let rr = (r_in + r_out) * 0.5;
                let hr = (r_out - r_in) * 0.35;
                let ph = rng.range(0.0, TAU);
                for k in 0..n {
                    let a = ph + TAU * k as f32 / n as f32;
                    cuts.push(Prim::circle(rr * a.cos(), rr * a.sin(), hr));
                }
            }
        }
    }
    f.cuts = cuts;
    built(
        style,
        Geo::Flat(f),
        &[(Stuff::Metal, 6), (Stuff::Plastic, 4)],
        false,
    )
}

fn board(rng: &mut Rng) -> Built {
    let hu = range(rng, 15.0, 55.0);
    let hv = (hu * range(rng, 0.4, 1.0)).max(10.0);
    let t = 1.6;
    let mut f = Flat::new(
        vec![Prim::rbox(0.0, 0.0, 0.0, hu, hv, range(rng, 0.5, 3.0))],
        t,
    );
    f.bevel = 0.3;
    let mut cuts = Vec::new();
    let mut used: Vec<[f32; 4]> = Vec::new();
    if rng.chance(0.6) {
        for (su, sv) in [(-1.0, -1.0), (1.0, -1.0), (-1.0, 1.0), (1.0, 1.0)] {
            let (x, y) = (su * (hu - 3.5), sv * (hv - 3.5));
            cuts.push(Prim::circle(x, y, 1.6));
            f.feats.push(Feat::new(
                Prim::ring(x, y, 1.6, 2.9),
                Op::Paint,
                Slot::Bright,
            ));
            used.push([x - 3.0, y - 3.0, x + 3.0, y + 3.0]);
        }
    }
    f.cuts = cuts;
    f.tex = Tex::Traces {
        cell: range(rng, 1.2, 2.6),
        seed: rng.next_u64() as u32,
    };
    let place = |rng: &mut Rng, w: f32, h: f32, used: &mut Vec<[f32; 4]>| -> Option<(f32, f32)> {
        if w * 2.0 + 3.0 > hu * 2.0 || h * 2.0 + 3.0 > hv * 2.0 {
            return None;
        }
        for _ in 0..20 {
            let x = range(rng, -hu + w + 1.5, hu - w - 1.5);
            let y = range(rng, -hv + h + 1.5, hv - h - 1.5);
            let r = [x - w - 0.6, y - h - 0.6, x + w + 0.6, y + h + 0.6];
            if used
                .iter()
                .all(|o| r[2] < o[0] || r[0] > o[2] || r[3] < o[1] || r[1] > o[3])
            {
                used.push(r);
                return Some((x, y));
            }
        }
        None
    };
    let seed = rng.next_u64() as u32;
    for _ in 0..int(rng, 0, 3) {
        let (w, h) = (range(rng, 3.0, 12.0), range(rng, 2.5, 8.0));
        let pitch = range(rng, 0.8, 1.3);
        if let Some((x, y)) = place(rng, w, h + 1.2, &mut used) {
            f.feats.push(Feat::new(
                Prim::rbox(x, y, 0.0, w + 1.2, h + 1.6, 0.0),
                Op::Outline(0.25),
                Slot::Ink,
            ));
            f.feats.push(Feat::new(
                Prim::rbox(x, y, 0.0, w, h + 1.2, 0.0),
                Op::Pins(pitch),
                Slot::Bright,
            ));
            f.feats.push(Feat::new(
                Prim::rbox(x, y, 0.0, w, h, 0.3),
                Op::Raise(range(rng, 0.8, 2.0)),
                Slot::Second,
            ));
            if w > 5.0 && h > 3.0 {
                f.feats.push(
                    Feat::new(
                        Prim::rbox(x, y, 0.0, w * 0.8, h * 0.6, 0.0),
                        Op::Label(1.0),
                        Slot::Second,
                    )
                    .seed(seed ^ used.len() as u32),
                );
            }
        }
    }
    for _ in 0..int(rng, 2, 12) {
        let (w, h) = (range(rng, 0.8, 1.8), range(rng, 0.45, 0.9));
        let rot = if rng.chance(0.5) { 0.0 } else { PI * 0.5 };
        let (pw, ph) = if rot == 0.0 { (w, h) } else { (h, w) };
        if let Some((x, y)) = place(rng, pw, ph, &mut used) {
            f.feats.push(Feat::new(
                Prim::rbox(x, y, rot, w, h, 0.1),
                Op::Raise(0.5),
                if rng.chance(0.5) {
                    Slot::Deco
                } else {
                    Slot::Second
                },
            ));
        }
    }
    for _ in 0..int(rng, 0, 2) {
        let n = int(rng, 2, 10) as f32;
        let rows = int(rng, 1, 2) as f32;
        let (w, h) = (n * 1.27, rows * 1.27);
        let horiz = rng.chance(0.5);
        let (pw, ph) = if horiz { (w, h) } else { (h, w) };
        if let Some((x, y)) = place(rng, pw, ph, &mut used) {
            let p = Prim::rbox(x, y, if horiz { 0.0 } else { PI * 0.5 }, w, h, 0.2);
            let white = rng.chance(0.4);
            f.feats.push(Feat::new(
                p,
                Op::Raise(range(rng, 2.5, 8.5)),
                if white { Slot::Deco } else { Slot::Second },
            ));
            f.feats
                .push(Feat::new(p, Op::Dots(2.54, 0.45), Slot::Bright));
        }
    }
    if rng.chance(0.3) {
        let r = range(rng, 2.5, 5.0);
        if let Some((x, y)) = place(rng, r, r, &mut used) {
            f.feats.push(Feat::new(
                Prim::circle(x, y, r),
                Op::Raise(range(rng, 5.0, 10.0)),
                Slot::Bright,
            ));
            f.feats.push(Feat::new(
                Prim::ring(x, y, r * 0.6, r * 0.68),
                Op::Paint,
                Slot::Dark,
            ));
        }
    }
    for _ in 0..int(rng, 1, 3) {
        let (w, h) = (range(rng, 3.0, 9.0), range(rng, 0.8, 1.8));
        if let Some((x, y)) = place(rng, w, h, &mut used) {
            f.feats.push(
                Feat::new(
                    Prim::rbox(x, y, 0.0, w, h, 0.0),
                    Op::Label(h.min(1.4)),
                    Slot::Main,
                )
                .seed(seed ^ 0x77 ^ used.len() as u32),
            );
        }
    }
    // Solder mask colours, green most of all.
    let mask: V3 = match rng.below(12) {
        0..=5 => [
            range(rng, 0.05, 0.12),
            range(rng, 0.28, 0.42),
            range(rng, 0.1, 0.2),
        ],
        6 => [0.05, 0.18, 0.45],
        7 => [0.5, 0.08, 0.06],
        8 => [0.05, 0.05, 0.05],
        9 => [0.85, 0.85, 0.82],
        10 => [0.72, 0.6, 0.1],
        _ => [0.3, 0.1, 0.4],
    };
    let mut b = built("circuit board", Geo::Flat(f), PLASTIC, false);
    b.fixed = Some(Material {
        albedo: mask,
        spec: 0.45,
        shininess: 22,
        brushed: 0.0,
        env: 0.0,
    });
    b
}

fn strip(rng: &mut Rng) -> Built {
    let pick = rng.below(20);
    let (style, mut f, stuff) = match pick {
        0..=8 => {
            let l = range(rng, 60.0, 118.0);
            let hw = range(rng, 1.2, 2.6);
            let t = range(rng, 0.9, 1.4);
            let hh = range(rng, 2.2, 3.5);
            let hvh = hw * range(rng, 1.5, 2.0);
            let taper = range(rng, 8.0, 15.0);
            let u0 = -l * 0.5;
            let u1 = l * 0.5;
            let outer = vec![
                Prim::rbox(u0 + hh, 0.0, 0.0, hh, hvh, 0.5),
                Prim::rbox(
                    (u0 + 2.0 * hh + u1 - taper) * 0.5,
                    0.0,
                    0.0,
                    (u1 - taper - u0 - 2.0 * hh) * 0.5,
                    hw,
                    0.0,
                ),
                Prim::rbox(u1 - taper * 0.5, 0.0, 0.0, taper * 0.5, hw * 0.6, hw * 0.5),
            ];
            let mut f = Flat::new(outer, t);
            f.feats.push(Feat::new(
                Prim::rbox(u0 + hh, 0.0, 0.0, hh, hvh, 0.5),
                Op::Raise(range(rng, 2.0, 3.5)),
                Slot::Main,
            ));
            f.feats.push(Feat::new(
                Prim::rbox(u0 + hh, 0.0, 0.0, hh * 0.5, hw * 0.9, 0.0),
                Op::Recess(1.5),
                Slot::Dark,
            ));
            f.tex = Tex::Serrate {
                pitch: range(rng, 0.8, 1.2),
                from: u0 + 2.0 * hh,
                to: u1 - taper,
            };
            ("cable tie", f, &[(Stuff::Plastic, 1)][..])
        }
        9..=12 => {
            let hw = range(rng, 5.0, 10.0);
            let l = range(rng, 50.0, 118.0);
            let mut f = Flat::new(
                vec![Prim::rbox(0.0, 0.0, 0.0, l * 0.5, hw, range(rng, 0.3, hw))],
                range(rng, 0.6, 1.2),
            );
            let p = hw * range(rng, 2.2, 3.5);
            let n = ((l - 2.0 * hw) / p).floor().max(1.0) as usize;
            let start = -(n as f32 - 1.0) * p * 0.5;
            let r = hw * range(rng, 0.3, 0.45);
            let oval = rng.chance(0.5);
            f.cuts = (0..n)
                .map(|k| {
                    let x = start + k as f32 * p;
                    if oval && k % 2 == 1 {
                        Prim::capsule((x - r, 0.0), (x + r, 0.0), r * 0.6)
                    } else {
                        Prim::circle(x, 0.0, r)
                    }
                })
                .collect();
            ("perforated strap", f, METALLIC)
        }
        13..=16 => {
            let r = range(rng, 4.0, 12.0);
            let l = range(rng, 12.0, 58.0 - r);
            let mut f = Flat::new(
                vec![Prim::capsule((-l, 0.0), (l, 0.0), r)],
                range(rng, 2.0, 6.0),
            );
            let hr = r * range(rng, 0.4, 0.6);
            let mut cuts = vec![Prim::circle(-l, 0.0, hr), Prim::circle(l, 0.0, hr)];
            if rng.chance(0.35) {
                cuts.push(Prim::circle(0.0, 0.0, hr));
            }
            countersinks(&mut f, &cuts, rng);
            f.cuts = cuts;
            ("link bar", f, ANY)
        }
        _ => {
            let l = range(rng, 40.0, 118.0);
            let hw = range(rng, 3.0, 8.0);
            let mut f = Flat::new(
                vec![Prim::rbox(0.0, 0.0, 0.0, l * 0.5, hw, 0.3)],
                range(rng, 1.5, 3.0),
            );
            f.tex = Tex::Serrate {
                pitch: range(rng, 2.0, 5.0),
                from: -l,
                to: l,
            };
            ("toothed belt", f, RUBBERY)
        }
    };
    let straight = aabb(&f.outer);
    if matches!(style, "cable tie" | "toothed belt") && rng.chance(0.6) {
        let hl = straight[2].max(-straight[0]);
        let r = range(rng, hl * 0.9, hl * 4.0).max(30.0);
        let th = (hl / r).min(PI * 0.5);
        f.arc = Some(Arc {
            r,
            off: r * (1.0 - th.cos()) * 0.5,
        });
    }
    built(style, Geo::Flat(f), stuff, style != "cable tie")
}

fn grommet(rng: &mut Rng) -> Built {
    let pick = rng.below(20);
    let band = |r0: f32, r1: f32, h0: f32, h1: f32, bump: f32| Band {
        r0,
        r1,
        h0,
        h1,
        bump,
        slot: Slot::Main,
        shade: 1.0,
    };
    let (style, f, stuff) = match pick {
        0..=4 => {
            let ro = range(rng, 8.0, 22.0);
            let ri = ro * range(rng, 0.3, 0.55);
            let h = range(rng, 3.0, 7.0);
            let w_out = (ro - ri) * range(rng, 0.25, 0.4);
            let w_in = (ro - ri) * range(rng, 0.2, 0.35);
            let mut f = Flat::new(vec![Prim::circle(0.0, 0.0, ro)], h * 0.5);
            f.cuts = vec![Prim::circle(0.0, 0.0, ri)];
            f.radial = vec![
                band(ri, ri + w_in, h * 0.6, h * 0.6, h * 0.35),
                band(ri + w_in, ro - w_out, h * 0.45, h * 0.45, -h * 0.1),
                band(ro - w_out, ro + 0.5, h * 0.5, h * 0.3, h * 0.4),
            ];
            ("grommet", f, RUBBERY)
        }
        5..=7 => {
            let ro = range(rng, 8.0, 30.0);
            let c = range(rng, 1.0, 3.5).min(ro * 0.25);
            let mut f = Flat::new(vec![Prim::circle(0.0, 0.0, ro)], c);
            f.cuts = vec![Prim::circle(0.0, 0.0, ro - 2.0 * c)];
            f.radial = vec![band(ro - 2.0 * c, ro + 0.3, 0.3 * c, 0.3 * c, 1.7 * c)];
            ("O-ring", f, RUBBERY)
        }
        8..=11 => {
            let r = range(rng, 8.0, 25.0);
            let h = range(rng, 4.0, 15.0);
            let dome = h * range(rng, 0.0, 0.25);
            let mut f = Flat::new(vec![Prim::circle(0.0, 0.0, r)], h);
            f.radial = vec![
                band(0.0, r * 0.85, h + dome, h, 0.0),
                band(r * 0.85, r + 0.5, h, h * 0.45, h * 0.1),
            ];
            if rng.chance(0.4) {
                f.feats.push(Feat::new(
                    Prim::ring(0.0, 0.0, r * 0.5, r * 0.55),
                    Op::Paint,
                    Slot::Dark,
                ));
            }
            ("round cap", f, PLASTIC)
        }
        12..=13 => {
            let a = range(rng, 7.5, 22.5);
            let t = range(rng, 3.0, 8.0);
            let mut f = Flat::new(
                vec![Prim::rbox(0.0, 0.0, 0.0, a, a, range(rng, 1.0, 4.0))],
                t,
            );
            if rng.chance(0.5) {
                f.feats.push(Feat::new(
                    Prim::rbox(0.0, 0.0, 0.0, a * 0.75, a * 0.75, 1.0),
                    Op::Raise(range(rng, 0.6, 1.5)),
                    Slot::Main,
                ));
            } else {
                for k in -1..=1 {
                    f.feats.push(
                        Feat::new(
                            Prim::rbox(k as f32 * a * 0.45, 0.0, 0.0, 0.4, a * 0.7, 0.0),
                            Op::Recess(0.5),
                            Slot::Main,
                        )
                        .shade(0.8),
                    );
                }
            }
            ("square cap", f, PLASTIC)
        }
        14..=16 => {
            let r = range(rng, 7.5, 20.0);
            let h = range(rng, 3.0, r * 0.6);
            let mut f = Flat::new(vec![Prim::circle(0.0, 0.0, r)], 1.0);
            f.feats.push(Feat::new(
                Prim::circle(0.0, 0.0, r * 0.97),
                Op::Dome(h),
                Slot::Main,
            ));
            f.feats.push(Feat::new(
                Prim::circle(0.0, 0.0, r * 0.28),
                Op::Recess(0.0),
                Slot::Dark,
            ));
            f.feats.push(Feat::new(
                Prim::circle(0.0, 0.0, r * 0.12),
                Op::Paint,
                Slot::Bright,
            ));
            ("rubber foot", f, RUBBERY)
        }
        _ => {
            let r = range(rng, 10.0, 30.0);
            let t = range(rng, 8.0, 20.0);
            let (z, root) = if rng.chance(0.5) {
                (int(rng, 4, 8), r * range(rng, 0.6, 0.78))
            } else {
                (int(rng, 16, 30), r * 0.92)
            };
            let mut f = Flat::new(vec![Prim::teeth(z, root, r, TeethStyle::Lobed, 0.0)], t);
            if rng.chance(0.5) {
                f.feats.push(Feat::new(
                    Prim::circle(0.0, 0.0, root * 0.7),
                    Op::Dome(t * 0.15),
                    Slot::Main,
                ));
            }
            f.feats.push(Feat::new(
                Prim::circle(0.0, 0.0, root * range(rng, 0.2, 0.35)),
                Op::Paint,
                if rng.chance(0.5) {
                    Slot::Bright
                } else {
                    Slot::Second
                },
            ));
            ("knob", f, PLASTIC)
        }
    };
    built(
        style,
        Geo::Flat(f),
        stuff,
        matches!(style, "round cap" | "square cap"),
    )
}

fn block(rng: &mut Rng) -> Built {
    let pick = rng.below(20);
    let (style, f, stuff) = match pick {
        0..=5 => {
            let hu = range(rng, 10.0, 50.0);
            let hv = (hu * range(rng, 0.4, 1.0)).max(8.0);
            let t = range(rng, 6.0, 35.0);
            let mut f = Flat::new(
                vec![Prim::rbox(0.0, 0.0, 0.0, hu, hv, range(rng, 0.5, 4.0))],
                t,
            );
            let hr = range(rng, 1.6, (hv * 0.2).clamp(1.7, 5.0));
            let inset = hr * 1.8 + 2.0;
            let mut cuts = Vec::new();
            let corners = rng.chance(0.5);
            for (su, sv) in [(-1.0, -1.0), (1.0, -1.0), (-1.0, 1.0), (1.0, 1.0)] {
                if !corners && sv > 0.0 {
                    continue;
                }
                let (x, y) = (
                    su * (hu - inset),
                    if corners { sv * (hv - inset) } else { 0.0 },
                );
                cuts.push(Prim::circle(x, y, hr));
                f.feats.push(
                    Feat::new(
                        Prim::ring(x, y, hr, hr * 1.7),
                        Op::Recess(t * 0.25),
                        Slot::Main,
                    )
                    .shade(0.8),
                );
            }
            if rng.chance(0.35) && hu > 18.0 {
                f.feats.push(
                    Feat::new(
                        Prim::rbox(0.0, 0.0, 0.0, (hu - inset * 2.0) * 0.6, hv * 0.5, 1.0),
                        Op::Recess(t * range(rng, 0.2, 0.5)),
                        Slot::Main,
                    )
                    .shade(0.85),
                );
            } else if rng.chance(0.4) {
                cuts.push(Prim::circle(0.0, 0.0, hv * range(rng, 0.25, 0.5)));
            } else if rng.chance(0.5) {
                for k in [-1.0, 1.0] {
                    f.feats.push(Feat::new(
                        Prim::ring(k * hu * 0.3, 0.0, 0.0, hr * 0.8),
                        Op::Thread,
                        Slot::Dark,
                    ));
                }
            }
            f.cuts = cuts;
            ("machined block", f, ANY)
        }
        6..=10 => {
            let a = range(rng, 15.0, 45.0);
            let hu = range(rng, 10.0, 58.0);
            let mut f = Flat::new(vec![Prim::rbox(0.0, 0.0, 0.0, hu, a * 0.5, 0.8)], a);
            let sw = a * range(rng, 0.2, 0.3);
            let double = a >= 30.0 && rng.chance(0.4);
            let offs: &[f32] = if double { &[-0.25, 0.25] } else { &[0.0] };
            for &o in offs {
                f.feats.push(
                    Feat::new(
                        Prim::rbox(0.0, o * a, 0.0, hu + 1.0, sw * 0.5, 0.0),
                        Op::Recess(a * 0.35),
                        Slot::Dark,
                    )
                    .shade(1.3),
                );
            }
            if rng.chance(0.5) {
                for s in [-1.0, 1.0] {
                    f.feats.push(
                        Feat::new(
                            Prim::rbox(0.0, s * a * 0.4, 0.0, hu + 1.0, 0.25, 0.0),
                            Op::Paint,
                            Slot::Main,
                        )
                        .shade(0.65),
                    );
                }
            }
            ("extrusion section", f, &[(Stuff::Metal, 1)][..])
        }
        11..=13 => {
            let hu = range(rng, 22.0, 55.0);
            let hv = range(rng, 7.0, 16.0);
            let rh = (hv * range(rng, 1.2, 1.6)).min(hu * 0.45);
            let t = range(rng, 5.0, 10.0);
            let mut f = Flat::new(
                vec![
                    Prim::rbox(0.0, 0.0, 0.0, hu, hv, range(rng, 1.0, hv * 0.8)),
                    Prim::circle(0.0, 0.0, rh),
                ],
                t,
            );
            let bore = rh * range(rng, 0.35, 0.5);
            f.feats.push(Feat::new(
                Prim::circle(0.0, 0.0, rh),
                Op::Raise(range(rng, 6.0, 14.0)),
                Slot::Main,
            ));
            f.feats.push(Feat::new(
                Prim::ring(0.0, 0.0, bore, bore + (rh - bore) * 0.6),
                Op::Paint,
                Slot::Bright,
            ));
            f.feats.push(Feat::new(
                Prim::ring(
                    0.0,
                    0.0,
                    bore + (rh - bore) * 0.25,
                    bore + (rh - bore) * 0.4,
                ),
                Op::Paint,
                Slot::Second,
            ));
            let hr = range(rng, 2.0, (hv * 0.35).min(5.0));
            let x = hu - (hu - rh) * 0.5;
            f.cuts = vec![
                Prim::circle(0.0, 0.0, bore),
                Prim::capsule((-x - hr * 0.5, 0.0), (-x + hr * 0.5, 0.0), hr),
                Prim::capsule((x - hr * 0.5, 0.0), (x + hr * 0.5, 0.0), hr),
            ];
            let mut b = built(
                "pillow block",
                Geo::Flat(f),
                &[(Stuff::Metal, 2), (Stuff::Paint, 2)],
                false,
            );
            b.second = Stuff::Rubber;
            return b;
        }
        14..=16 => {
            let ro = range(rng, 8.0, 25.0);
            let ri = ro * range(rng, 0.4, 0.6);
            let t = range(rng, 6.0, 16.0);
            let mut f = Flat::new(vec![Prim::circle(0.0, 0.0, ro)], t);
            let mut cuts = vec![Prim::circle(0.0, 0.0, ri)];
            if rng.chance(0.5) {
                cuts.push(Prim::rbox(
                    (ri + ro) * 0.5,
                    0.0,
                    0.0,
                    (ro - ri) * 0.6,
                    range(rng, 0.5, 0.9),
                    0.0,
                ));
                f.feats.push(Feat::new(
                    Prim::ngon(6, (ro - ri) * 0.22, 0.0, 0.0, 0.0).shifted(0.0, (ri + ro) * 0.5),
                    Op::Recess(2.0),
                    Slot::Dark,
                ));
            } else {
                f.feats.push(Feat::new(
                    Prim::circle((ri + ro) * 0.5, 0.0, (ro - ri) * 0.25),
                    Op::Recess(1.5),
                    Slot::Dark,
                ));
            }
            f.cuts = cuts;
            ("shaft collar", f, METALLIC)
        }
        _ => {
            let hu = range(rng, 12.0, 45.0);
            let hv = (hu * range(rng, 0.4, 0.9)).max(8.0);
            let t = range(rng, 4.0, 14.0);
            let mut f = Flat::new(
                vec![Prim::rbox(0.0, 0.0, 0.0, hu, hv, range(rng, 0.3, 2.0))],
                t,
            );
            let step = range(rng, 0.3, 0.6) * hu;
            f.feats.push(Feat::new(
                Prim::rbox(-hu + step, 0.0, 0.0, step, hv, 0.3),
                Op::Raise(range(rng, 4.0, 16.0)),
                Slot::Main,
            ));
            let hr = range(rng, 1.6, (hv * 0.25).clamp(1.7, 4.0));
            f.cuts = holes_along(
                (-hu + 2.0 * step, 0.0),
                (hu, 0.0),
                hr + 3.0,
                hr * range(rng, 3.0, 5.0),
                hr,
            );
            ("stepped block", f, ANY)
        }
    };
    built(style, Geo::Flat(f), stuff, true)
}

#[cfg(test)]
mod golden_tests;
#[cfg(test)]
mod tests;
