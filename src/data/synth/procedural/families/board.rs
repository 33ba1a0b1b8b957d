//! The board family: printed circuit boards with chips, parts, connectors and silkscreen.
//! A builder draws its shape from the kind's random stream; the kind's materials and
//! decoration are `finish`'s business.

use std::f32::consts::PI;

use super::super::super::parts::V3;
use super::super::geo::{Feat, Flat, Geo, Op, Prim, Slot, Tex};
use super::super::material::Material;
use super::super::{built, int, range, Built, PLASTIC};
use crate::domain::Rng;

pub(in super::super) fn board(rng: &mut Rng) -> Built {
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
