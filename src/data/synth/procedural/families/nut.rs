//! The nut family: hex, square, flange, lock, cap, castle, wing and thumb nuts.
//! A builder draws its shape from the kind's random stream; the kind's materials and
//! decoration are `finish`'s business.

use std::f32::consts::PI;

use super::super::geo::{Band, Feat, Flat, Geo, Op, Prim, Slot, TeethStyle};
use super::super::material::Stuff;
use super::super::{built, int, range, Built, METALLIC};
use crate::domain::Rng;

pub(in super::super) fn nut(rng: &mut Rng) -> Built {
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
