//! The plate family: flat plates and rounded polygons with holes, slots and windows; hinges.
//! A builder draws its shape from the kind's random stream; the kind's materials and
//! decoration are `finish`'s business.

use std::f32::consts::{PI, TAU};

use super::super::geo::{Feat, Flat, Geo, Op, Prim, Slot, Tex};
use super::super::{
    aabb, built, centre, countersinks, holes_along, int, range, Built, ANY, METALLIC,
};
use crate::domain::Rng;

pub(in super::super) fn plate(rng: &mut Rng) -> Built {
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
