//! The depthwise k x k convolution (one filter per channel) of channels-last rows, with its
//! bias and optional ReLU6 fused: one output row at a time, from `k` input rows that the
//! caller has zero-padded (TF "same": `arch::same_pad`), so the kernel has no border cases.
//! A padded row above or below the image is any all-zero row of the same width.
//!
//! The AVX2 path takes 8 output pixels x 8 channels in 8 accumulators; per tap it loads one
//! weight vector and 8 input vectors (FMA memory operands). The pixels are the outer loop
//! and the channels the inner one, so the k rows' few pixels it reads stay in L1 while every
//! channel passes over them. Weights are stored tap-major, `[k·k][c]`. Channels beyond the
//! last multiple of 8 take the scalar path.

use super::Isa;

/// A depthwise convolution with its weights laid out for the kernel.
#[derive(Debug, Clone)]
pub struct Depthwise {
    c: usize,
    k: usize,
    stride: usize,
    /// `[k·k][c]`.
    w: Vec<f32>,
    bias: Vec<f32>,
    relu6: bool,
    isa: Isa,
}

impl Depthwise {
    /// `weight` `[c][k][k]` (PyTorch's `[c, 1, k, k]`), `bias` `[c]`.
    pub fn new(
        weight: &[f32],
        bias: &[f32],
        c: usize,
        k: usize,
        stride: usize,
        relu6: bool,
        isa: Isa,
    ) -> Result<Self, String> {
        if c == 0 || k == 0 || stride == 0 {
            return Err(format!(
                "depthwise: empty layer ({c} channels, kernel {k}, stride {stride})"
            ));
        }
        if weight.len() != c * k * k || bias.len() != c {
            return Err(format!(
                "depthwise: {} weights and {} biases do not make {c} channels of {k}x{k}",
                weight.len(),
                bias.len()
            ));
        }
        let mut w = vec![0f32; c * k * k];
        for ch in 0..c {
            for t in 0..k * k {
                w[t * c + ch] = weight[ch * k * k + t];
            }
        }
        Ok(Self {
            c,
            k,
            stride,
            w,
            bias: bias.to_vec(),
            relu6,
            isa: isa.or_supported(),
        })
    }

    pub fn channels(&self) -> usize {
        self.c
    }

    pub fn kernel(&self) -> usize {
        self.k
    }

    pub fn stride(&self) -> usize {
        self.stride
    }

    pub fn isa(&self) -> Isa {
        self.isa
    }

    /// Padded input pixels a row of `wo` outputs reads.
    pub fn padded_width(&self, wo: usize) -> usize {
        (wo.max(1) - 1) * self.stride + self.k
    }

    /// One output row of `wo` pixels from `rows` (k padded input rows of
    /// [`Self::padded_width`] pixels, slices of at least that many pixels x c floats).
    pub fn row(&self, rows: &[&[f32]], wo: usize, out: &mut [f32]) {
        let need = self.padded_width(wo) * self.c;
        assert!(
            rows.len() == self.k && rows.iter().all(|r| r.len() >= need),
            "depthwise: {} input rows (need {} of {need} floats)",
            rows.len(),
            self.k
        );
        assert!(out.len() >= wo * self.c, "depthwise: output row too small");
        let ptrs: Vec<*const f32> = rows.iter().map(|r| r.as_ptr()).collect();
        // SAFETY: checked above: k rows of padded_width(wo)·c floats, wo·c outputs, and the
        // output is a distinct &mut.
        unsafe { self.row_raw(&ptrs, wo, out.as_mut_ptr()) }
    }

    /// [`Self::row`] on raw pointers.
    ///
    /// # Safety
    /// `rows` holds k pointers, each to `padded_width(wo)·c` readable floats; `out` points at
    /// `wo·c` writable floats that overlap no input and that nothing else accesses.
    pub unsafe fn row_raw(&self, rows: &[*const f32], wo: usize, out: *mut f32) {
        debug_assert_eq!(rows.len(), self.k);
        let c8 = if self.isa == Isa::Avx2 {
            self.c / 8 * 8
        } else {
            0
        };
        #[cfg(target_arch = "x86_64")]
        if c8 > 0 {
            // SAFETY: Isa::Avx2 is only kept where the CPU has AVX2 and FMA; the pointers are
            // the caller's.
            unsafe {
                match (self.k, self.stride) {
                    (3, 1) => simd::row::<3, 1>(self, rows, wo, out, c8),
                    (3, 2) => simd::row::<3, 2>(self, rows, wo, out, c8),
                    (5, 1) => simd::row::<5, 1>(self, rows, wo, out, c8),
                    (5, 2) => simd::row::<5, 2>(self, rows, wo, out, c8),
                    _ => {
                        self.scalar(rows, wo, out, 0);
                        return;
                    }
                }
            }
        }
        if c8 < self.c {
            // SAFETY: the caller's.
            unsafe { self.scalar(rows, wo, out, c8) };
        }
    }

    /// Channels c0.. of the row, plain loops.
    ///
    /// # Safety
    /// As [`Self::row_raw`].
    unsafe fn scalar(&self, rows: &[*const f32], wo: usize, out: *mut f32, c0: usize) {
        let (c, k, s) = (self.c, self.k, self.stride);
        let n = c - c0;
        for x in 0..wo {
            // SAFETY: output pixel x's channels are inside the caller's wo·c floats.
            let o = unsafe { std::slice::from_raw_parts_mut(out.add(x * c + c0), n) };
            o.copy_from_slice(&self.bias[c0..]);
            for (ky, &row) in rows.iter().enumerate() {
                for kx in 0..k {
                    // SAFETY: x·s + kx < padded_width(wo) pixels of the row.
                    let i =
                        unsafe { std::slice::from_raw_parts(row.add((x * s + kx) * c + c0), n) };
                    let w = &self.w[(ky * k + kx) * c + c0..][..n];
                    for ((o, &i), &w) in o.iter_mut().zip(i).zip(w) {
                        *o += i * w;
                    }
                }
            }
            if self.relu6 {
                o.iter_mut().for_each(|v| *v = v.clamp(0.0, 6.0));
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod simd {
    use super::Depthwise;
    use std::arch::x86_64::*;

    /// Channels 0..c8 of one output row.
    ///
    /// # Safety
    /// AVX2 and FMA present; as [`Depthwise::row_raw`]; `c8` a multiple of 8, ≤ c.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn row<const K: usize, const S: usize>(
        d: &Depthwise,
        rows: &[*const f32],
        wo: usize,
        out: *mut f32,
        c8: usize,
    ) {
        let mut r = [std::ptr::null::<f32>(); K];
        r.copy_from_slice(&rows[..K]);
        let mut x0 = 0;
        unsafe {
            while x0 + 8 <= wo {
                block::<K, S, 8>(d, &r, x0, out, c8);
                x0 += 8;
            }
            if x0 + 4 <= wo {
                block::<K, S, 4>(d, &r, x0, out, c8);
                x0 += 4;
            }
            if x0 + 2 <= wo {
                block::<K, S, 2>(d, &r, x0, out, c8);
                x0 += 2;
            }
            if x0 < wo {
                block::<K, S, 1>(d, &r, x0, out, c8);
            }
        }
    }

    /// Output pixels x0..x0+XB, channels 0..c8.
    #[target_feature(enable = "avx2,fma")]
    unsafe fn block<const K: usize, const S: usize, const XB: usize>(
        d: &Depthwise,
        rows: &[*const f32; K],
        x0: usize,
        out: *mut f32,
        c8: usize,
    ) {
        let c = d.c;
        let (zero, six) = (_mm256_setzero_ps(), _mm256_set1_ps(6.0));
        let mut cc = 0;
        unsafe {
            while cc < c8 {
                let b = _mm256_loadu_ps(d.bias.as_ptr().add(cc));
                let mut acc = [b; XB];
                for (ky, &row) in rows.iter().enumerate() {
                    let base = row.add(x0 * S * c + cc);
                    for kx in 0..K {
                        let w = _mm256_loadu_ps(d.w.as_ptr().add((ky * K + kx) * c + cc));
                        for (j, a) in acc.iter_mut().enumerate() {
                            let i = _mm256_loadu_ps(base.add((j * S + kx) * c));
                            *a = _mm256_fmadd_ps(i, w, *a);
                        }
                    }
                }
                for (j, a) in acc.iter().enumerate() {
                    let mut y = *a;
                    if d.relu6 {
                        y = _mm256_min_ps(_mm256_max_ps(y, zero), six);
                    }
                    _mm256_storeu_ps(out.add((x0 + j) * c + cc), y);
                }
                cc += 8;
            }
        }
    }
}
