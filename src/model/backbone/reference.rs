//! Plain loops for the channels-last kernels' tests: a folded convolution over NHWC images
//! with TF "same" padding (dense or depthwise), summed in f64, and the whole backbone built
//! from it. Written for obviousness, not speed; shares no code with the kernels.

use super::arch::{same_pad, FoldedBackbone, FoldedConv, STAGE_OUTPUTS};

/// `x` `[b][h][w][cin]` → `[b][ho][wo][cout]`, `weight` OIHW (`[cout][1][k][k]` when
/// depthwise), then ReLU6 when `relu6`.
#[allow(clippy::too_many_arguments)]
pub(crate) fn conv(
    x: &[f32],
    (b, h, w, cin): (usize, usize, usize, usize),
    weight: &[f32],
    bias: &[f32],
    cout: usize,
    k: usize,
    s: usize,
    depthwise: bool,
    relu6: bool,
) -> (Vec<f32>, (usize, usize)) {
    let (ho, pt, _) = same_pad(h, k, s);
    let (wo, pl, _) = same_pad(w, k, s);
    let mut out = vec![0f32; b * ho * wo * cout];
    for bi in 0..b {
        for oy in 0..ho {
            for ox in 0..wo {
                for o in 0..cout {
                    let mut acc = bias[o] as f64;
                    for ky in 0..k {
                        for kx in 0..k {
                            let iy = (oy * s + ky) as isize - pt as isize;
                            let ix = (ox * s + kx) as isize - pl as isize;
                            if iy < 0 || ix < 0 || iy as usize >= h || ix as usize >= w {
                                continue;
                            }
                            let px = ((bi * h + iy as usize) * w + ix as usize) * cin;
                            if depthwise {
                                acc += (x[px + o] * weight[(o * k + ky) * k + kx]) as f64;
                            } else {
                                for ci in 0..cin {
                                    acc += (x[px + ci] * weight[((o * cin + ci) * k + ky) * k + kx])
                                        as f64;
                                }
                            }
                        }
                    }
                    let v = acc as f32;
                    out[((bi * ho + oy) * wo + ox) * cout + o] =
                        if relu6 { v.clamp(0.0, 6.0) } else { v };
                }
            }
        }
    }
    (out, (ho, wo))
}

/// One folded convolution of `x` `[b][h][w][c.in]`.
pub(crate) fn folded(
    x: &[f32],
    dims: (usize, usize, usize, usize),
    c: &FoldedConv,
) -> (Vec<f32>, (usize, usize)) {
    conv(
        x,
        dims,
        &c.weight,
        &c.bias,
        c.out_ch,
        c.kernel,
        c.stride,
        c.depthwise,
        c.relu6,
    )
}

/// The backbone on `crops` `[b][h][w][3]`: the three stage outputs, NHWC, with their
/// (h, w, c).
pub(crate) fn backbone(
    f: &FoldedBackbone,
    crops: &[f32],
    b: usize,
    h: usize,
    w: usize,
) -> Vec<(Vec<f32>, (usize, usize, usize))> {
    let (mut x, (mut h, mut w)) = folded(crops, (b, h, w, 3), &f.stem);
    let mut c = f.stem.out_ch;
    let mut outs = Vec::new();
    for (i, blk) in f.blocks.iter().enumerate() {
        let input = x.clone();
        let (hin, win) = (h, w);
        if let Some(e) = &blk.expand {
            (x, _) = folded(&x, (b, h, w, c), e);
            c = e.out_ch;
        }
        (x, (h, w)) = folded(&x, (b, h, w, c), &blk.depthwise);
        (x, _) = folded(&x, (b, h, w, c), &blk.project);
        c = blk.project.out_ch;
        if blk.spec.residual {
            assert_eq!((hin, win), (h, w));
            for (y, r) in x.iter_mut().zip(&input) {
                *y += r;
            }
        }
        if STAGE_OUTPUTS.contains(&i) {
            outs.push((x.clone(), (h, w, c)));
        }
    }
    outs
}
