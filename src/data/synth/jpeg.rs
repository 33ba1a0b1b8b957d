//! What a JPEG round trip does to a camera frame, without the entropy coding: RGB to YCbCr,
//! chroma averaged over 2x2 pixels (4:2:0), each 8x8 block's DCT coefficients quantised
//! with the standard tables at a quality (libjpeg's scaling), and back. It gives the
//! blocking, ringing and colour bleeding of compressed frames at a fraction of a real
//! encoder's and decoder's cost, and it is plain arithmetic, so the same on every machine.

use image::RgbImage;

const LUMA: [f32; 64] = [
    16., 11., 10., 16., 24., 40., 51., 61., 12., 12., 14., 19., 26., 58., 60., 55., 14., 13., 16.,
    24., 40., 57., 69., 56., 14., 17., 22., 29., 51., 87., 80., 62., 18., 22., 37., 56., 68., 109.,
    103., 77., 24., 35., 55., 64., 81., 104., 113., 92., 49., 64., 78., 87., 103., 121., 120.,
    101., 72., 92., 95., 98., 112., 100., 103., 99.,
];

const CHROMA: [f32; 64] = [
    17., 18., 24., 47., 99., 99., 99., 99., 18., 21., 26., 66., 99., 99., 99., 99., 24., 26., 56.,
    99., 99., 99., 99., 99., 47., 66., 99., 99., 99., 99., 99., 99., 99., 99., 99., 99., 99., 99.,
    99., 99., 99., 99., 99., 99., 99., 99., 99., 99., 99., 99., 99., 99., 99., 99., 99., 99., 99.,
    99., 99., 99., 99., 99., 99., 99.,
];

/// The orthonormal 8-point DCT-II matrix C (F = C B C^T), whose 2D form is JPEG's FDCT
/// scaling.
fn dct_matrix() -> Block {
    let mut c = [[0.0f32; 8]; 8];
    for (k, row) in c.iter_mut().enumerate() {
        let ck = if k == 0 { (0.125f32).sqrt() } else { 0.5 };
        for (n, v) in row.iter_mut().enumerate() {
            *v = ck * ((2 * n + 1) as f32 * k as f32 * std::f32::consts::PI / 16.0).cos();
        }
    }
    c
}

/// libjpeg's quality scaling of a base table.
fn table(base: &[f32; 64], quality: u8) -> [f32; 64] {
    let q = quality.clamp(1, 100) as f32;
    let scale = if q < 50.0 {
        5000.0 / q
    } else {
        200.0 - 2.0 * q
    };
    let mut t = [0.0; 64];
    for (o, &b) in t.iter_mut().zip(base) {
        *o = ((b * scale + 50.0) / 100.0).floor().clamp(1.0, 255.0);
    }
    t
}

/// Round half away from zero without a libm call.
#[inline]
fn round(x: f32) -> f32 {
    (if x >= 0.0 { x + 0.5 } else { x - 0.5 }) as i32 as f32
}

type Block = [[f32; 8]; 8];

/// a · b, written so that the inner loop runs along rows (and vectorises).
#[inline]
fn mul(a: &Block, b: &Block) -> Block {
    let mut o = [[0.0f32; 8]; 8];
    for i in 0..8 {
        for k in 0..8 {
            let s = a[i][k];
            for j in 0..8 {
                o[i][j] += s * b[k][j];
            }
        }
    }
    o
}

fn transpose(a: &Block) -> Block {
    let mut t = [[0.0f32; 8]; 8];
    for i in 0..8 {
        for j in 0..8 {
            t[j][i] = a[i][j];
        }
    }
    t
}

/// Quantises every 8x8 block of a plane (values centred on 0) in place.
fn blocks(plane: &mut [f32], w: usize, h: usize, q: &[f32; 64], c: &Block) {
    let ct = transpose(c);
    let mut b = [[0.0f32; 8]; 8];
    for by in (0..h).step_by(8) {
        for bx in (0..w).step_by(8) {
            // Edge blocks repeat the last row and column, as encoders pad.
            for (y, row) in b.iter_mut().enumerate() {
                let sy = (by + y).min(h - 1);
                for (x, v) in row.iter_mut().enumerate() {
                    *v = plane[sy * w + (bx + x).min(w - 1)];
                }
            }
            let mut f = mul(&mul(c, &b), &ct);
            for u in 0..8 {
                for v in 0..8 {
                    let k = q[u * 8 + v];
                    f[u][v] = round(f[u][v] / k) * k;
                }
            }
            let back = mul(&mul(&ct, &f), c);
            for (y, row) in back.iter().enumerate().take(8.min(h - by)) {
                let o = (by + y) * w + bx;
                let n = 8.min(w - bx);
                plane[o..o + n].copy_from_slice(&row[..n]);
            }
        }
    }
}

/// Degrades `img` as a JPEG of `quality` (1..100) would.
pub(super) fn degrade(img: &mut RgbImage, quality: u8) {
    let (w, h) = (img.width() as usize, img.height() as usize);
    if w == 0 || h == 0 {
        return;
    }
    let c = dct_matrix();
    let (cw, ch) = (w.div_ceil(2), h.div_ceil(2));
    let raw = img.as_raw();
    let mut luma = vec![0.0f32; w * h];
    let mut cb = vec![0.0f32; cw * ch];
    let mut cr = vec![0.0f32; cw * ch];
    for y in 0..h {
        for x in 0..w {
            let p = (y * w + x) * 3;
            let (r, g, b) = (raw[p] as f32, raw[p + 1] as f32, raw[p + 2] as f32);
            luma[y * w + x] = 0.299 * r + 0.587 * g + 0.114 * b - 128.0;
            let q = (y / 2) * cw + x / 2;
            cb[q] += (-0.168_736 * r - 0.331_264 * g + 0.5 * b) * 0.25;
            cr[q] += (0.5 * r - 0.418_688 * g - 0.081_312 * b) * 0.25;
        }
    }
    // Odd edges averaged fewer than four pixels.
    if w % 2 == 1 || h % 2 == 1 {
        for qy in 0..ch {
            for qx in 0..cw {
                let n = (2.min(w - 2 * qx) * 2.min(h - 2 * qy)) as f32;
                cb[qy * cw + qx] *= 4.0 / n;
                cr[qy * cw + qx] *= 4.0 / n;
            }
        }
    }
    blocks(&mut luma, w, h, &table(&LUMA, quality), &c);
    let tc = table(&CHROMA, quality);
    blocks(&mut cb, cw, ch, &tc, &c);
    blocks(&mut cr, cw, ch, &tc, &c);
    let out: &mut [u8] = img;
    for y in 0..h {
        for x in 0..w {
            let l = luma[y * w + x] + 128.0;
            let q = (y / 2) * cw + x / 2;
            let (u, v) = (cb[q], cr[q]);
            let p = (y * w + x) * 3;
            // `as u8` saturates, so this clamps too.
            out[p] = (l + 1.402 * v + 0.5) as u8;
            out[p + 1] = (l - 0.344_136 * u - 0.714_136 * v + 0.5) as u8;
            out[p + 2] = (l + 1.772 * u + 0.5) as u8;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flat_images_survive_and_detail_degrades_with_quality() {
        let mut flat = RgbImage::from_pixel(19, 13, image::Rgb([120, 60, 200]));
        degrade(&mut flat, 50);
        assert!(flat.pixels().all(|p| (p.0[0] as i32 - 120).abs() <= 2
            && (p.0[1] as i32 - 60).abs() <= 2
            && (p.0[2] as i32 - 200).abs() <= 2));
        let busy = RgbImage::from_fn(32, 24, |x, y| {
            let v = ((x * 37 + y * 91) % 256) as u8;
            image::Rgb([v, 255 - v, (x * 8) as u8])
        });
        let err = |q: u8| {
            let mut i = busy.clone();
            degrade(&mut i, q);
            i.as_raw()
                .iter()
                .zip(busy.as_raw())
                .map(|(a, b)| (*a as i32 - *b as i32).abs())
                .sum::<i32>()
        };
        assert!(err(20) > err(90), "{} {}", err(20), err(90));
        assert!(err(90) > 0);
    }
}
