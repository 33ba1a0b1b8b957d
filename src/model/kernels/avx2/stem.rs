//! The stem: a dense k x k convolution with stride s over a channels-last image with few
//! channels (the backbone's 3x3 stride 2 on RGB), as a patch gather (TF "same" padding,
//! zeros outside the image) followed by a [`Pointwise`] product over the patches, with the
//! bias and ReLU6 fused there. With 3 input channels a patch is 27 floats, so the gathered
//! rows are small (a 64-pixel output row: 7 KB) and stay in L1 for the product.

use super::pointwise::Pointwise;
use super::same_pad;
use super::Isa;

/// A dense convolution of few input channels, its weights packed as a product over patches.
#[derive(Debug, Clone)]
pub struct Stem {
    cin: usize,
    k: usize,
    stride: usize,
    product: Pointwise,
}

impl Stem {
    /// `weight` `[n][cin][k][k]` (PyTorch's OIHW), `bias` `[n]`.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        weight: &[f32],
        bias: &[f32],
        cin: usize,
        n: usize,
        k: usize,
        stride: usize,
        relu6: bool,
        isa: Isa,
    ) -> Result<Self, String> {
        if cin == 0 || k == 0 || stride == 0 || weight.len() != n * cin * k * k {
            return Err(format!(
                "stem: {} weights do not make {cin} → {n} channels of {k}x{k} (stride {stride})",
                weight.len()
            ));
        }
        // Patch order (ky, kx, ci), the order the channels-last image stores them in.
        let kk = k * k * cin;
        let mut w = vec![0f32; n * kk];
        for o in 0..n {
            for ci in 0..cin {
                for t in 0..k * k {
                    w[o * kk + t * cin + ci] = weight[(o * cin + ci) * k * k + t];
                }
            }
        }
        Ok(Self {
            cin,
            k,
            stride,
            product: Pointwise::new(&w, bias, kk, n, relu6, isa)?,
        })
    }

    /// Floats per patch (k·k·cin).
    pub fn patch_len(&self) -> usize {
        self.product.k()
    }

    pub fn out_channels(&self) -> usize {
        self.product.n()
    }

    /// The product over gathered patches.
    pub fn product(&self) -> &Pointwise {
        &self.product
    }

    /// Output size of an h x w image: (ho, wo).
    pub fn out_size(&self, h: usize, w: usize) -> (usize, usize) {
        (
            same_pad(h, self.k, self.stride).0,
            same_pad(w, self.k, self.stride).0,
        )
    }

    /// The patches of output rows `rows` of an h x w image `img` (`[h][w][cin]`):
    /// `col[(oy − rows.start)·wo + ox][(ky·k + kx)·cin + ci]`.
    pub fn gather(
        &self,
        img: &[f32],
        h: usize,
        w: usize,
        rows: std::ops::Range<usize>,
        col: &mut [f32],
    ) {
        let (k, s, cin) = (self.k, self.stride, self.cin);
        let (_, pt, _) = same_pad(h, k, s);
        let (wo, pl, _) = same_pad(w, k, s);
        let kk = self.patch_len();
        assert!(img.len() >= h * w * cin && col.len() >= rows.len() * wo * kk);
        for (r, oy) in rows.enumerate() {
            for ox in 0..wo {
                let patch = &mut col[(r * wo + ox) * kk..][..kk];
                for ky in 0..k {
                    let dst = &mut patch[ky * k * cin..(ky + 1) * k * cin];
                    let iy = (oy * s + ky).wrapping_sub(pt);
                    if iy >= h {
                        dst.fill(0.0);
                        continue;
                    }
                    let x0 = (ox * s) as isize - pl as isize;
                    if x0 >= 0 && x0 as usize + k <= w {
                        let a = (iy * w + x0 as usize) * cin;
                        dst.copy_from_slice(&img[a..a + k * cin]);
                    } else {
                        for kx in 0..k {
                            let ix = x0 + kx as isize;
                            let d = &mut dst[kx * cin..(kx + 1) * cin];
                            if ix < 0 || ix as usize >= w {
                                d.fill(0.0);
                            } else {
                                let a = (iy * w + ix as usize) * cin;
                                d.copy_from_slice(&img[a..a + cin]);
                            }
                        }
                    }
                }
            }
        }
    }

    /// The whole convolution of one image (for tests and simple callers): `[ho][wo][n]`.
    pub fn forward(&self, img: &[f32], h: usize, w: usize) -> Vec<f32> {
        let (ho, wo) = self.out_size(h, w);
        let mut col = vec![0f32; ho * wo * self.patch_len()];
        self.gather(img, h, w, 0..ho, &mut col);
        let mut out = vec![0f32; ho * wo * self.out_channels()];
        self.product.run(ho * wo, &col, &mut out, None);
        out
    }
}
