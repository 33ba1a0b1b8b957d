//! Each channels-last kernel against the plain loops of [`super::reference`], on both
//! instruction sets (the AVX2 half is skipped, with a note, where the CPU lacks it): odd
//! pixel counts, channel counts that are and are not multiples of 8, both kernel sizes and
//! strides, odd and tiny maps, and each fused epilogue (bias, ReLU6 with outputs on both
//! clamps, the residual add). Error measure: max|fast − ref| / max(1, max|ref|) ≤ 2e-5.

use super::depthwise::Depthwise;
use super::pointwise::Pointwise;
use super::same_pad;
use super::stem::Stem;
use super::{avx2_fma_detected, Isa};
use crate::domain::Rng;

const TOL: f32 = 2e-5;

fn isas() -> Vec<Isa> {
    if avx2_fma_detected() {
        vec![Isa::Avx2, Isa::Scalar]
    } else {
        eprintln!("NOTE: no AVX2+FMA here: only the scalar channels-last kernels are tested");
        vec![Isa::Scalar]
    }
}

fn rand(rng: &mut Rng, n: usize, a: f32) -> Vec<f32> {
    (0..n).map(|_| rng.range(-a, a)).collect()
}

fn rel_err(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    let d = a
        .iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0f32, f32::max);
    d / b.iter().map(|y| y.abs()).fold(1f32, f32::max)
}

/// The outputs hit both ReLU6 clamps (so a kernel that skipped either would fail).
fn assert_clamps(what: &str, y: &[f32]) {
    // A small output need not reach 6 (the larger layers of each family do).
    if y.len() < 4096 {
        return;
    }
    assert!(
        y.contains(&0.0) && y.contains(&6.0),
        "{what}: the test data does not reach both clamps"
    );
}

#[test]
fn pointwise_matches_plain_loops() {
    let mut rng = Rng::new(11);
    // (pixels, in, out): multiples of 8 and 16, 8-wide tails, ragged tails, tiny layers.
    for &(m, k, n) in &[
        (37, 16, 96),
        (13, 24, 144),
        (6, 96, 24),
        (7, 144, 40),
        (64, 40, 240),
        (5, 1152, 320),
        (1, 3, 5),
        (11, 27, 32),
        (9, 7, 13),
        (12, 5, 17),
        (3, 33, 8),
    ] {
        for relu6 in [false, true] {
            for residual in [false, true] {
                let x = rand(&mut rng, m * k, 2.0);
                let w = rand(&mut rng, n * k, 3.0 / (k as f32).sqrt());
                let b = rand(&mut rng, n, 1.0);
                let r = rand(&mut rng, m * n, 1.0);
                let (mut want, _) = crate::model::backbone::reference::conv(
                    &x,
                    (1, m, 1, k),
                    &w,
                    &b,
                    n,
                    1,
                    1,
                    false,
                    relu6,
                );
                if relu6 && k >= 16 {
                    assert_clamps("pointwise", &want);
                }
                if residual {
                    want.iter_mut().zip(&r).for_each(|(y, r)| *y += r);
                }
                for isa in isas() {
                    let p = Pointwise::new(&w, &b, k, n, relu6, isa).unwrap();
                    assert_eq!(p.isa(), isa);
                    let mut out = vec![f32::NAN; m * n];
                    p.run(m, &x, &mut out, residual.then_some(&r[..]));
                    let e = rel_err(&out, &want);
                    assert!(
                        e <= TOL,
                        "pointwise {isa:?} {m}x{k}→{n} relu6 {relu6} residual {residual}: error {e}"
                    );
                }
            }
        }
    }
}

/// Runs a [`Depthwise`] over whole NHWC images through its row kernel: the padded rows
/// built here as the backbone's driver builds them (zero columns at the sides, a zero row
/// above and below).
fn depthwise_image(d: &Depthwise, x: &[f32], b: usize, h: usize, w: usize) -> Vec<f32> {
    let (c, k, s) = (d.channels(), d.kernel(), d.stride());
    let (ho, pt, _) = same_pad(h, k, s);
    let (wo, pl, _) = same_pad(w, k, s);
    let wp = d.padded_width(wo);
    let zero = vec![0f32; wp * c];
    let mut out = vec![f32::NAN; b * ho * wo * c];
    for bi in 0..b {
        let padded: Vec<Vec<f32>> = (0..h)
            .map(|iy| {
                let mut row = vec![0f32; wp * c];
                for ix in 0..w {
                    // Columns past wp are never read (same_pad's "after" may exceed them).
                    if pl + ix < wp {
                        row[(pl + ix) * c..(pl + ix + 1) * c]
                            .copy_from_slice(&x[((bi * h + iy) * w + ix) * c..][..c]);
                    }
                }
                row
            })
            .collect();
        for oy in 0..ho {
            let rows: Vec<&[f32]> = (0..k)
                .map(|ky| {
                    let iy = (oy * s + ky).wrapping_sub(pt);
                    if iy < h {
                        &padded[iy][..]
                    } else {
                        &zero[..]
                    }
                })
                .collect();
            d.row(&rows, wo, &mut out[(bi * ho + oy) * wo * c..][..wo * c]);
        }
    }
    out
}

#[test]
fn depthwise_matches_plain_loops() {
    let mut rng = Rng::new(12);
    // (batch, h, w, c): odd maps, maps smaller than the kernel, one pixel, wide rows (8-pixel
    // blocks and their 4/2/1 tails), channels with and without a tail past a multiple of 8.
    for &(b, h, w, c) in &[
        (1, 7, 9, 16),
        (3, 8, 8, 24),
        (1, 4, 4, 40),
        (2, 1, 1, 8),
        (1, 13, 6, 12),
        (1, 5, 23, 3),
        (2, 16, 31, 96),
        (1, 2, 3, 1),
    ] {
        for k in [3, 5] {
            for s in [1, 2] {
                for relu6 in [false, true] {
                    let x = rand(&mut rng, b * h * w * c, 3.0);
                    let wt = rand(&mut rng, c * k * k, 1.0);
                    let bias = rand(&mut rng, c, 1.0);
                    let (want, _) = crate::model::backbone::reference::conv(
                        &x,
                        (b, h, w, c),
                        &wt,
                        &bias,
                        c,
                        k,
                        s,
                        true,
                        relu6,
                    );
                    if relu6 && h * w >= 30 {
                        assert_clamps("depthwise", &want);
                    }
                    for isa in isas() {
                        let d = Depthwise::new(&wt, &bias, c, k, s, relu6, isa).unwrap();
                        let got = depthwise_image(&d, &x, b, h, w);
                        let e = rel_err(&got, &want);
                        assert!(
                            e <= TOL,
                            "depthwise {isa:?} {k}x{k}/{s} {b}x{h}x{w}x{c} relu6 {relu6}: error {e}"
                        );
                    }
                }
            }
        }
    }
}

#[test]
fn stem_matches_plain_loops() {
    let mut rng = Rng::new(13);
    // The backbone's stem (3 → 32, 3x3 / 2) on even, odd and tiny images; other shapes.
    for &(h, w, cin, n, k, s) in &[
        (16, 16, 3, 32, 3, 2),
        (9, 7, 3, 32, 3, 2),
        (1, 1, 3, 32, 3, 2),
        (6, 11, 3, 13, 3, 2),
        (8, 5, 2, 8, 5, 1),
    ] {
        for relu6 in [false, true] {
            let x = rand(&mut rng, h * w * cin, 1.0);
            let wt = rand(&mut rng, n * cin * k * k, 1.5);
            let bias = rand(&mut rng, n, 1.0);
            let (want, _) = crate::model::backbone::reference::conv(
                &x,
                (1, h, w, cin),
                &wt,
                &bias,
                n,
                k,
                s,
                false,
                relu6,
            );
            if relu6 && h * w >= 64 {
                assert_clamps("stem", &want);
            }
            for isa in isas() {
                let st = Stem::new(&wt, &bias, cin, n, k, s, relu6, isa).unwrap();
                let e = rel_err(&st.forward(&x, h, w), &want);
                assert!(
                    e <= TOL,
                    "stem {isa:?} {h}x{w}x{cin}→{n} {k}x{k}/{s} relu6 {relu6}: error {e}"
                );
            }
        }
    }
}

#[test]
fn bad_shapes_are_refused_not_panics() {
    assert!(Pointwise::new(&[0.0; 6], &[0.0; 2], 3, 3, false, Isa::Scalar).is_err());
    assert!(Pointwise::new(&[], &[], 0, 0, false, Isa::Scalar).is_err());
    assert!(Depthwise::new(&[0.0; 9], &[0.0; 1], 1, 3, 0, false, Isa::Scalar).is_err());
    assert!(Depthwise::new(&[0.0; 8], &[0.0; 1], 1, 3, 1, false, Isa::Scalar).is_err());
    assert!(Stem::new(&[0.0; 26], &[0.0; 1], 3, 1, 3, 2, false, Isa::Scalar).is_err());
}
