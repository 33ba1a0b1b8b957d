//! Each fast kernel against candle's reference op (max pooling: against a direct loop, since
//! candle's gradient is wrong), forward and every gradient, on fresh random inputs of odd
//! sizes. Error measure: max|fast − ref| / max(1, max|ref|), bound 1e-4 (fp32 throughout).

use super::*;
use candle_core::{Device, Var};

const TOL: f32 = 1e-4;

/// splitmix64, seeded for replay: `NEEDLE_KERNEL_SEED=N` in the environment, else a fixed
/// default (so a failure on CI replays anywhere); failure messages name the seed. Set a new
/// seed to explore other inputs.
struct Rng(u64);

const DEFAULT_SEED: u64 = 0x5EED_2020;

fn initial_seed() -> u64 {
    std::env::var("NEEDLE_KERNEL_SEED")
        .ok()
        .and_then(|s| s.trim().parse().ok())
        .unwrap_or(DEFAULT_SEED)
}

/// Says, where a test can see it (`cargo test -- --nocapture`, and `.ci/run` says it
/// always), which fast kernels this machine cannot check.
fn note_untested() {
    if !direct::avx512_available() {
        eprintln!(
            "NOTE: no AVX-512 here: ConvPath::Direct falls back to the GEMM path, so the direct kernels are untested on this machine"
        );
    }
    if !amx::available() {
        eprintln!("NOTE: no AMX here: the AMX kernels are untested on this machine");
    }
}

impl Rng {
    fn seeded() -> Self {
        Rng(initial_seed() ^ 0x9E37_79B9_7F4A_7C15)
    }
    fn next(&mut self) -> f32 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^= z >> 31;
        ((z >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }
    fn tensor(&mut self, dims: &[usize]) -> Tensor {
        let n: usize = dims.iter().product();
        let v: Vec<f32> = (0..n).map(|_| self.next()).collect();
        Tensor::from_vec(v, dims, &Device::Cpu).unwrap()
    }
    fn var(&mut self, dims: &[usize]) -> Var {
        Var::from_tensor(&self.tensor(dims)).unwrap()
    }
}

/// max|a − b| / max(1, max|b|).
fn rel_err(a: &Tensor, b: &Tensor) -> f32 {
    assert_eq!(a.dims(), b.dims(), "shape mismatch");
    let a: Vec<f32> = a.flatten_all().unwrap().to_vec1().unwrap();
    let b: Vec<f32> = b.flatten_all().unwrap().to_vec1().unwrap();
    let diff = a
        .iter()
        .zip(&b)
        .map(|(x, y)| (x - y).abs())
        .fold(0f32, f32::max);
    let scale = b.iter().map(|y| y.abs()).fold(1f32, f32::max);
    diff / scale
}

/// Runs `fast` and `reference` on the same variables, compares outputs and the gradients of
/// loss = Σ out · R (R fixed random) for every variable.
fn check(
    what: &str,
    rng: &mut Rng,
    vars: &[Var],
    fast: impl Fn(&[Tensor]) -> Result<Tensor>,
    reference: impl Fn(&[Tensor]) -> Result<Tensor>,
) {
    let seed = initial_seed();
    let ts: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().clone()).collect();
    let yf = fast(&ts).unwrap();
    let yr = reference(&ts).unwrap();
    let e = rel_err(&yf, &yr);
    assert!(
        e <= TOL,
        "{what}: forward error {e} (NEEDLE_KERNEL_SEED={seed})"
    );
    let r = rng.tensor(yr.dims());
    let gf = (&yf * &r).unwrap().sum_all().unwrap().backward().unwrap();
    let gr = (&yr * &r).unwrap().sum_all().unwrap().backward().unwrap();
    for (i, v) in vars.iter().enumerate() {
        let a = gf
            .get(v)
            .unwrap_or_else(|| panic!("{what}: no fast gradient for arg {i}"));
        let b = gr
            .get(v)
            .unwrap_or_else(|| panic!("{what}: no reference gradient for arg {i}"));
        let e = rel_err(a, b);
        assert!(
            e <= TOL,
            "{what}: gradient {i} error {e} (NEEDLE_KERNEL_SEED={seed})"
        );
    }
}

/// The AMX path: forward and input gradient have bf16 products (their exact bound is
/// `amx::tests`; here max error / max|ref| ≤ 1e-2: on random inputs the products' rounding
/// errors (each below 2^-7 of the product) make a random walk over the K terms, and the
/// largest of many outputs is a few times its spread, 2e-3 to 3e-3); so has the weight gradient where both sides
/// have 16 channels or more; the bias gradient stays fp32 (1e-4).
#[test]
fn conv3x3_amx_path_matches_candle_to_bf16() {
    if !amx::available() {
        note_untested();
        return;
    }
    let mut rng = Rng::seeded();
    for &(b, ci, co, h, w) in &[(2, 67, 65, 7, 17), (1, 32, 16, 5, 16), (6, 33, 40, 3, 19)] {
        for alpha in [None, Some(0.02)] {
            let vars = [
                rng.var(&[b, ci, h, w]),
                rng.var(&[co, ci, 3, 3]),
                rng.var(&[co]),
            ];
            let seed = initial_seed();
            let what = format!(
                "conv3x3 amx alpha {alpha:?} {:?} (NEEDLE_KERNEL_SEED={seed})",
                (b, ci, co, h, w)
            );
            let ts: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().clone()).collect();
            let yf = conv3x3_with(&ts[0], &ts[1], &ts[2], alpha, ConvPath::Amx).unwrap();
            let z = reference::conv3x3(&ts[0], &ts[1], &ts[2]).unwrap();
            let yr = match alpha {
                Some(a) => reference::leaky_relu(&z, a).unwrap(),
                None => z,
            };
            let e = rel_err(&yf, &yr);
            assert!(e <= 1e-2 && e > 1e-6, "{what}: forward error {e}");
            // With the leaky ReLU, an output within rounding of zero takes the other side of
            // the activation's mask than in fp32, and its gradient is then alpha times (or
            // 1/alpha times) the reference's: a difference of the activation, not of the
            // convolution, so gradients are compared without it (the fused mask is the
            // direct path's code, checked in `conv3x3_matches_candle_both_paths`).
            if alpha.is_some() {
                continue;
            }
            let r = rng.tensor(yr.dims());
            let gf = (&yf * &r).unwrap().sum_all().unwrap().backward().unwrap();
            let gr = (&yr * &r).unwrap().sum_all().unwrap().backward().unwrap();
            for (i, v) in vars.iter().enumerate() {
                let e = rel_err(gf.get(v).unwrap(), gr.get(v).unwrap());
                // The bias gradient sees the exact output gradient.
                let tol = if i == 2 { 1e-4 } else { 1e-2 };
                assert!(e <= tol, "{what}: gradient {i} error {e}");
            }
        }
    }
}

#[test]
fn conv3x3_matches_candle_both_paths() {
    note_untested();
    let mut rng = Rng::seeded();
    // (batch, cin, cout, h, w): odd channels, odd sizes, widths below and above one vector.
    for &(b, ci, co, h, w) in &[
        (1, 3, 5, 7, 9),
        (6, 5, 13, 13, 11),
        (2, 13, 8, 9, 17),
        (1, 8, 16, 5, 33),
        (6, 3, 2, 3, 19),
        (1, 7, 1, 1, 1),
        // Wide layers on small maps: the direct path's weight gradient goes through GEMMs.
        (2, 67, 65, 7, 17),
        (1, 64, 3, 5, 16),
    ] {
        for path in [ConvPath::Direct, ConvPath::Gemm] {
            for alpha in [None, Some(0.02)] {
                let vars = [
                    rng.var(&[b, ci, h, w]),
                    rng.var(&[co, ci, 3, 3]),
                    rng.var(&[co]),
                ];
                let what = format!("conv3x3 {path:?} alpha {alpha:?} {:?}", (b, ci, co, h, w));
                check(
                    &what,
                    &mut rng,
                    &vars,
                    |t| conv3x3_with(&t[0], &t[1], &t[2], alpha, path),
                    |t| {
                        let z = reference::conv3x3(&t[0], &t[1], &t[2])?;
                        match alpha {
                            Some(a) => reference::leaky_relu(&z, a),
                            None => Ok(z),
                        }
                    },
                );
            }
        }
    }
}

#[test]
fn conv3x3_skips_the_gradient_of_a_constant_input() {
    let mut rng = Rng::seeded();
    let x = rng.tensor(&[2, 3, 7, 18]);
    let w = rng.var(&[4, 3, 3, 3]);
    let b = rng.var(&[4]);
    let y = conv3x3_lrelu(&x, &w, &b, 0.02).unwrap();
    let g = y.sum_all().unwrap().backward().unwrap();
    assert!(g.get(&x).is_none());
    assert!(g.get(&w).is_some() && g.get(&b).is_some());
}

#[test]
fn conv_general_matches_candle() {
    let mut rng = Rng::seeded();
    // (batch, cin, cout, h, w, kh, kw, padding)
    for &(b, ci, co, h, w, kh, kw, p) in &[
        (1, 5, 13, 7, 9, 1, 1, 0),
        (6, 13, 5, 3, 4, 3, 4, 0),
        (2, 3, 7, 2, 2, 2, 2, 0),
        (1, 5, 3, 5, 7, 3, 3, 2),
        (6, 7, 9, 1, 1, 1, 1, 0),
        // Above gemm_conv::BATCH_MAX_P pixels per image: the per-image products.
        (2, 3, 5, 67, 63, 3, 3, 1),
        (2, 5, 3, 65, 65, 1, 1, 0),
    ] {
        let vars = [
            rng.var(&[b, ci, h, w]),
            rng.var(&[co, ci, kh, kw]),
            rng.var(&[co]),
        ];
        check(
            &format!("conv {:?}", (b, ci, co, h, w, kh, kw, p)),
            &mut rng,
            &vars,
            |t| conv(&t[0], &t[1], &t[2], p),
            |t| reference::conv(&t[0], &t[1], &t[2], p),
        );
    }
}

#[test]
fn conv_transpose_matches_candle() {
    let mut rng = Rng::seeded();
    // (batch, cin, cout, h, w, k, stride, padding): the decoder's two kinds.
    for &(b, ci, co, h, w, k, s, p) in &[
        (1, 5, 3, 3, 5, 4, 2, 1),
        (6, 13, 7, 5, 3, 4, 2, 1),
        (2, 5, 2, 3, 4, 16, 8, 4),
        (6, 3, 2, 1, 3, 16, 8, 4),
        // Above gemm_conv::TBATCH_MAX_P input pixels: the per-image products.
        (1, 3, 5, 17, 16, 4, 2, 1),
        (2, 3, 2, 16, 17, 16, 8, 4),
    ] {
        let vars = [
            rng.var(&[b, ci, h, w]),
            rng.var(&[ci, co, k, k]),
            rng.var(&[co]),
        ];
        check(
            &format!("conv_transpose {:?}", (b, ci, co, h, w, k, s, p)),
            &mut rng,
            &vars,
            |t| conv_transpose(&t[0], &t[1], &t[2], s, p),
            |t| reference::conv_transpose(&t[0], &t[1], &t[2], s, p),
        );
    }
}

#[test]
fn leaky_relu_and_gate_match_candle() {
    let mut rng = Rng::seeded();
    for &(b, c, h, w) in &[(1, 3, 7, 9), (6, 13, 13, 11), (6, 5, 1, 1)] {
        let x = [rng.var(&[b, c, h, w])];
        check(
            "leaky_relu",
            &mut rng,
            &x,
            |t| leaky_relu(&t[0], 0.02),
            |t| reference::leaky_relu(&t[0], 0.02),
        );
        let vars = [rng.var(&[b, c, h, w]), rng.var(&[b, c])];
        check(
            "gate",
            &mut rng,
            &vars,
            |t| gate(&t[0], &t[1]),
            |t| reference::gate(&t[0], &t[1]),
        );
    }
}

/// The direct loop: TF SAME 2x2/2 max pool and its gradient (all to the first maximum).
fn pool_loop(x: &[f32], g: &[f32], dims: (usize, usize, usize, usize)) -> (Vec<f32>, Vec<f32>) {
    let (b, c, h, w) = dims;
    let (ho, wo) = (h.div_ceil(2), w.div_ceil(2));
    let mut y = vec![0f32; b * c * ho * wo];
    let mut dx = vec![0f32; x.len()];
    for p in 0..b * c {
        for oy in 0..ho {
            for ox in 0..wo {
                let mut best = None::<usize>;
                for dy in 0..2 {
                    for dxx in 0..2 {
                        let (yy, xx) = (2 * oy + dy, 2 * ox + dxx);
                        if yy < h && xx < w {
                            let i = p * h * w + yy * w + xx;
                            if best.is_none_or(|bi| x[i] > x[bi]) {
                                best = Some(i);
                            }
                        }
                    }
                }
                let bi = best.unwrap();
                let o = p * ho * wo + oy * wo + ox;
                y[o] = x[bi];
                dx[bi] += g[o];
            }
        }
    }
    (y, dx)
}

#[test]
fn max_pool_matches_a_direct_loop() {
    let mut rng = Rng::seeded();
    for &dims in &[(1, 3, 7, 9), (6, 13, 13, 11), (6, 5, 8, 6), (1, 2, 1, 1)] {
        let (b, c, h, w) = dims;
        let x = rng.var(&[b, c, h, w]);
        let y = max_pool2x2(x.as_tensor()).unwrap();
        let g = rng.tensor(y.dims());
        let grads = (&y * &g).unwrap().sum_all().unwrap().backward().unwrap();
        let xs: Vec<f32> = x.flatten_all().unwrap().to_vec1().unwrap();
        let gs: Vec<f32> = g.flatten_all().unwrap().to_vec1().unwrap();
        let (ry, rdx) = pool_loop(&xs, &gs, dims);
        let ry = Tensor::from_vec(ry, y.dims(), &Device::Cpu).unwrap();
        let rdx = Tensor::from_vec(rdx, x.dims(), &Device::Cpu).unwrap();
        assert!(rel_err(&y, &ry) == 0.0, "max pool forward {dims:?}");
        assert!(
            rel_err(grads.get(&x).unwrap(), &rdx) <= TOL,
            "max pool grad {dims:?}"
        );
        // The stock formulation used as the baseline agrees too.
        let yr = reference::max_pool2x2(x.as_tensor()).unwrap();
        assert!(rel_err(&yr, &ry) == 0.0, "reference max pool {dims:?}");
    }
}

#[test]
fn gate_max_pool_matches_gate_then_pool() {
    let mut rng = Rng::seeded();
    for &(b, c, h, w) in &[(1, 3, 7, 9), (6, 13, 13, 11), (6, 5, 8, 6)] {
        // Gates of both signs: a negative gate turns the window's max into its min.
        let vars = [rng.var(&[b, c, h, w]), rng.var(&[b, c])];
        check(
            &format!("gate_max_pool2x2 {:?}", (b, c, h, w)),
            &mut rng,
            &vars,
            |t| gate_max_pool2x2(&t[0], &t[1]),
            |t| max_pool2x2(&gate(&t[0], &t[1])?),
        );
        check(
            &format!("gate_max_pool2x2 vs candle {:?}", (b, c, h, w)),
            &mut rng,
            &vars,
            |t| gate_max_pool2x2(&t[0], &t[1]),
            |t| reference::max_pool2x2(&reference::gate(&t[0], &t[1])?),
        );
    }
}

#[test]
fn bad_shapes_are_errors_not_panics() {
    let mut rng = Rng::seeded();
    let x = rng.tensor(&[1, 3, 5, 5]);
    assert!(conv3x3(&x, &rng.tensor(&[4, 2, 3, 3]), &rng.tensor(&[4])).is_err());
    assert!(conv3x3(&x, &rng.tensor(&[4, 3, 3, 3]), &rng.tensor(&[3])).is_err());
    assert!(conv(&x, &rng.tensor(&[4, 3, 7, 7]), &rng.tensor(&[4]), 0).is_err());
    assert!(conv_transpose(&x, &rng.tensor(&[2, 4, 4, 4]), &rng.tensor(&[4]), 2, 1).is_err());
    assert!(gate(&x, &rng.tensor(&[1, 2])).is_err());
    assert!(max_pool2x2(&rng.tensor(&[3, 5])).is_err());
    assert!(conv3x3_lrelu(&x, &rng.tensor(&[4, 3, 3, 3]), &rng.tensor(&[4]), -1.0).is_err());
}
