//! The bracket family: flat L, T and U brackets, angled brackets, and brackets with a leg bent up.
//! A builder draws its shape from the kind's random stream; the kind's materials and
//! decoration are `finish`'s business.

use std::f32::consts::PI;

use super::super::geo::{Bend, Feat, Flat, Geo, Op, Prim, Slot};
use super::super::{built, centre, countersinks, holes_along, range, Built, METALLIC};
use crate::domain::Rng;

pub(in super::super) fn bracket(rng: &mut Rng) -> Built {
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
