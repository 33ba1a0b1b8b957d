//! The block family: machined blocks, extrusion sections, pillow blocks, shaft collars, stepped blocks.
//! A builder draws its shape from the kind's random stream; the kind's materials and
//! decoration are `finish`'s business.

use super::super::geo::{Feat, Flat, Geo, Op, Prim, Slot};
use super::super::material::Stuff;
use super::super::{built, holes_along, range, Built, ANY, METALLIC};
use crate::domain::Rng;

pub(in super::super) fn block(rng: &mut Rng) -> Built {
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
