//! The gear family: spur gears, sprockets, ratchet wheels and pinions.
//! A builder draws its shape from the kind's random stream; the kind's materials and
//! decoration are `finish`'s business.

use std::f32::consts::TAU;

use super::super::geo::{Feat, Flat, Geo, Op, Prim, Slot, TeethStyle};
use super::super::material::Stuff;
use super::super::{built, int, range, Built};
use crate::domain::Rng;

pub(in super::super) fn gear(rng: &mut Rng) -> Built {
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
