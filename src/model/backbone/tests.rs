//! The backbone against the reference implementation's activations
//! (`tests/golden/backbone_reference.safetensors`, made by `bench/backbone/reference.py` with
//! PyPI's `efficientnet-lite-pytorch` 0.1.0 on the same weights), and the loader's checks.

use std::collections::HashMap;

use candle_core::{Device, Tensor};
use safetensors::{tensor::TensorView, SafeTensors};
use sha2::{Digest, Sha256};

use super::arch::{self, STAGE_CHANNELS, STAGE_STRIDES, STEM_OUT};
use super::weights::{self, from_bytes, WEIGHTS, WEIGHTS_SHA256};
use super::{folded, Backbone, FoldedBackbone, Path};
use crate::model::test_util::vec_f64;

const GOLDEN: &[u8] = include_bytes!(concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/tests/golden/backbone_reference.safetensors"
));

/// The reference script's input: crop `i` of size `s`,
/// x[c, h, w] = sin(0.37 (i+1)(c+1) + 0.11 (i+1) h) · cos(0.23 w + 0.7 c), in f64, then f32.
fn formula_input(s: usize, crops: &[usize]) -> Tensor {
    let mut v = Vec::with_capacity(crops.len() * 3 * s * s);
    for &i in crops {
        let i = i as f64;
        for c in 0..3 {
            let c = c as f64;
            for h in 0..s {
                for w in 0..s {
                    let x = (0.37 * (i + 1.0) * (c + 1.0) + 0.11 * (i + 1.0) * h as f64).sin()
                        * (0.23 * w as f64 + 0.7 * c).cos();
                    v.push(x as f32);
                }
            }
        }
    }
    Tensor::from_vec(v, (crops.len(), 3, s, s), &Device::Cpu).unwrap()
}

fn golden() -> HashMap<String, Tensor> {
    candle_core::safetensors::load_buffer(GOLDEN, &Device::Cpu).unwrap()
}

fn max_abs(v: &[f64]) -> f64 {
    v.iter().fold(0.0, |m, x| m.max(x.abs()))
}

/// Per stage: (max |needle − reference|, max |reference|).
fn compare(path: Path, key: &str, s: usize, crops: &[usize]) -> Vec<(f64, f64)> {
    let g = golden();
    let x = formula_input(s, crops);
    // The formula itself first, so that a drifted formula is not reported as a drifted net.
    let sub = x
        .index_select(
            &Tensor::arange_step(0u32, s as u32, 8, &Device::Cpu).unwrap(),
            2,
        )
        .unwrap()
        .index_select(
            &Tensor::arange_step(0u32, s as u32, 8, &Device::Cpu).unwrap(),
            3,
        )
        .unwrap();
    let want = vec_f64(&g[&format!("{key}.input_sub8")]);
    let got = vec_f64(&sub);
    assert_eq!(got.len(), want.len());
    let d = got
        .iter()
        .zip(&want)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    assert!(
        d <= 1e-6,
        "{key}: the formula input differs from the script's by {d}"
    );

    let bb = Backbone::bundled_on(&Device::Cpu, path).unwrap();
    assert_eq!(bb.path(), path);
    let outs = bb.forward_stages(&x).unwrap();
    ["stage2", "stage4", "stage6"]
        .iter()
        .zip(&outs)
        .enumerate()
        .map(|(i, (name, out))| {
            let r = &g[&format!("{key}.{name}")];
            let side = s.div_ceil(STAGE_STRIDES[i]);
            assert_eq!(out.dims(), &[crops.len(), STAGE_CHANNELS[i], side, side]);
            assert_eq!(out.dims(), r.dims(), "{key}.{name}");
            let (a, b) = (vec_f64(out), vec_f64(r));
            let diff = a
                .iter()
                .zip(&b)
                .map(|(x, y)| (x - y).abs())
                .fold(0.0, f64::max);
            (diff, max_abs(&b))
        })
        .collect()
}

/// The tolerance: max |diff| ≤ TOL · max |activation|, per stage. Measured on this machine
/// (candle 0.11.1, folded weights against the reference's unfolded f32 batch-norm): a worst
/// relative error of about 1.4e-6 (64x64, stage 2); 1e-4 leaves room for other CPUs' summation
/// orders and still fails for symmetric padding or PyTorch's default epsilon, which move the
/// outputs by several per cent.
const TOL: f64 = 1e-4;

fn assert_matches(path: Path, key: &str, s: usize, crops: &[usize]) {
    for (i, (diff, scale)) in compare(path, key, s, crops).into_iter().enumerate() {
        assert!(scale > 1.0, "stage {i}: a degenerate reference ({scale})");
        assert!(
            diff <= TOL * scale,
            "{path:?} {s}x{s} stage output {i}: max |diff| {diff} against max |a| {scale}"
        );
    }
}

#[test]
fn candle_forward_matches_the_reference() {
    assert_matches(Path::Candle, "s64", 64, &[0, 1]);
    assert_matches(Path::Candle, "s96", 96, &[2]);
}

/// The fast kernels on the real weights (on their scalar code where the CPU lacks AVX2, with
/// a note), through the public NCHW API.
#[test]
fn fast_forward_matches_the_reference() {
    if !crate::model::kernels::avx2::avx2_fma_detected() {
        eprintln!("NOTE: no AVX2+FMA here: the fast backbone runs its scalar code");
    }
    assert_matches(Path::Fast, "s64", 64, &[0, 1]);
    assert_matches(Path::Fast, "s96", 96, &[2]);
}

#[test]
fn the_embedded_weights_have_lite0s_shapes_and_are_finite_and_cached() {
    let f = folded().unwrap();
    assert!(
        std::ptr::eq(f, folded().unwrap()),
        "parsed once per process"
    );
    let stem = &f.stem;
    assert_eq!(
        (stem.out_ch, stem.in_ch, stem.kernel, stem.stride),
        (STEM_OUT, 3, 3, 2)
    );
    assert!(stem.relu6 && !stem.depthwise);
    let specs = arch::blocks();
    assert_eq!(f.blocks.len(), specs.len());
    let mut n = stem.weight.len() + stem.bias.len();
    for (b, spec) in f.blocks.iter().zip(&specs) {
        assert_eq!(b.spec, *spec);
        assert_eq!(b.expand.is_some(), spec.hidden != spec.input);
        let convs = b.expand.iter().chain([&b.depthwise, &b.project]);
        for c in convs {
            assert_eq!(c.weight.len(), c.out_ch * c.in_ch * c.kernel * c.kernel);
            assert_eq!(c.bias.len(), c.out_ch);
            assert!(c.weight.iter().chain(&c.bias).all(|x| x.is_finite()));
            n += c.weight.len() + c.bias.len();
        }
        let d = &b.depthwise;
        assert_eq!(
            (d.out_ch, d.in_ch, d.kernel, d.stride),
            (spec.hidden, 1, spec.kernel, spec.stride)
        );
        assert!(d.depthwise && d.relu6);
        let p = &b.project;
        assert_eq!((p.out_ch, p.in_ch, p.kernel), (spec.out, spec.hidden, 1));
        assert!(!p.relu6 && !p.depthwise);
    }
    // Lite0 up to stage 6: 2,919,392 convolution weights and, once folded, one bias for each
    // of the 19,728 batch-normed channels (the file's 2,998,304 values hold four vectors each).
    assert_eq!(n, 2_919_392 + 19_728);
    assert!(
        f.stem.weight.iter().any(|x| x.abs() > 0.1),
        "weights look empty"
    );
}

/// The file's tensors as (name, dtype, shape, bytes), to build variants from.
fn tensors() -> Vec<(String, safetensors::Dtype, Vec<usize>, Vec<u8>)> {
    let st = SafeTensors::deserialize(WEIGHTS).unwrap();
    let mut v: Vec<_> = st
        .tensors()
        .into_iter()
        .map(|(k, t)| (k, t.dtype(), t.shape().to_vec(), t.data().to_vec()))
        .collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

fn serialize(t: &[(String, safetensors::Dtype, Vec<usize>, Vec<u8>)]) -> (Vec<u8>, String) {
    let views: Vec<(String, TensorView)> = t
        .iter()
        .map(|(k, d, s, b)| (k.clone(), TensorView::new(*d, s.clone(), b).unwrap()))
        .collect();
    let bytes = safetensors::serialize(views, None).unwrap();
    let sha = Sha256::digest(&bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect();
    (bytes, sha)
}

fn err(bytes: &[u8], sha: &str) -> String {
    match from_bytes(bytes, sha, "test") {
        Ok(_) => panic!("accepted a bad file"),
        Err(e) => e.to_string(),
    }
}

#[test]
fn a_damaged_or_wrong_file_is_a_clear_error() {
    // One flipped byte: the hash check refuses it before anything is parsed.
    let mut bad = WEIGHTS.to_vec();
    let last = bad.len() - 1;
    bad[last] ^= 1;
    let e = err(&bad, WEIGHTS_SHA256);
    assert!(e.contains("sha256") && e.contains(WEIGHTS_SHA256), "{e}");

    // Files whose hash is right but whose content is not Lite0's.
    let all = tensors();
    let (bytes, sha) = serialize(&all);
    assert!(
        from_bytes(&bytes, &sha, "test").is_ok(),
        "the re-serialised file loads"
    );

    let missing: Vec<_> = all
        .iter()
        .filter(|t| t.0 != "_blocks.7._bn1.running_var")
        .cloned()
        .collect();
    let (bytes, sha) = serialize(&missing);
    let e = err(&bytes, &sha);
    assert!(e.contains("239 tensors"), "{e}");

    let mut renamed = all.clone();
    let i = renamed
        .iter()
        .position(|t| t.0 == "_blocks.7._bn1.running_var")
        .unwrap();
    renamed[i].0 = "_blocks.7._bn1.running_varx".into();
    let (bytes, sha) = serialize(&renamed);
    let e = err(&bytes, &sha);
    assert!(e.contains("no tensor _blocks.7._bn1.running_var"), "{e}");

    let mut reshaped = all.clone();
    let i = reshaped
        .iter()
        .position(|t| t.0 == "_blocks.3._depthwise_conv.weight")
        .unwrap();
    reshaped[i].2 = vec![144, 1, 25, 1];
    let (bytes, sha) = serialize(&reshaped);
    let e = err(&bytes, &sha);
    assert!(
        e.contains("_blocks.3._depthwise_conv.weight has shape [144, 1, 25, 1]"),
        "{e}"
    );

    let mut nan = all.clone();
    let i = nan.iter().position(|t| t.0 == "_conv_stem.weight").unwrap();
    nan[i].3[..4].copy_from_slice(&f32::NAN.to_le_bytes());
    let (bytes, sha) = serialize(&nan);
    let e = err(&bytes, &sha);
    assert!(
        e.contains("_conv_stem.weight holds a value that is not finite"),
        "{e}"
    );

    let e = err(b"not safetensors", &serialize(&[]).1);
    assert!(e.contains("sha256"), "{e}");
}

#[test]
fn batch_norm_is_folded_with_the_ports_epsilon() {
    // The stem's channel 0, by hand from the unfolded file.
    let st = SafeTensors::deserialize(WEIGHTS).unwrap();
    let get = |k: &str| -> Vec<f32> {
        st.tensor(k)
            .unwrap()
            .data()
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect()
    };
    let (w, g, b, m, v) = (
        get("_conv_stem.weight"),
        get("_bn0.weight"),
        get("_bn0.bias"),
        get("_bn0.running_mean"),
        get("_bn0.running_var"),
    );
    let f = folded().unwrap();
    for o in [0, 5, 31] {
        let scale = g[o] as f64 / (v[o] as f64 + 1e-3).sqrt();
        assert!((f.stem.bias[o] as f64 - (b[o] as f64 - m[o] as f64 * scale)).abs() < 1e-6);
        for j in 0..27 {
            let want = w[o * 27 + j] as f64 * scale;
            assert!((f.stem.weight[o * 27 + j] as f64 - want).abs() <= 1e-6 * want.abs().max(1e-3));
        }
    }
    assert_eq!(weights::BN_EPS, 1e-3);
}

#[test]
fn forward_gives_ceil_shapes_and_refuses_bad_input() {
    let f = FoldedBackbone::random(7);
    for path in [Path::Candle, Path::Fast] {
        let bb = Backbone::new(&f, &Device::Cpu, path).unwrap();
        let x = Tensor::zeros((2, 3, 50, 70), candle_core::DType::F32, &Device::Cpu).unwrap();
        let [a, b, c] = bb.forward_stages(&x).unwrap();
        assert_eq!(a.dims(), &[2, 40, 7, 9]);
        assert_eq!(b.dims(), &[2, 112, 4, 5]);
        assert_eq!(c.dims(), &[2, 320, 2, 3]);
        for bad in [
            Tensor::zeros((1, 4, 32, 32), candle_core::DType::F32, &Device::Cpu).unwrap(),
            Tensor::zeros((3, 32, 32), candle_core::DType::F32, &Device::Cpu).unwrap(),
            Tensor::zeros((1, 3, 0, 32), candle_core::DType::F32, &Device::Cpu).unwrap(),
            Tensor::zeros((1, 3, 32, 32), candle_core::DType::F64, &Device::Cpu).unwrap(),
        ] {
            let e = bb.forward_stages(&bad).unwrap_err().to_string();
            assert!(e.contains("backbone input"), "{path:?}: {e}");
        }
    }
}

/// The two passes agree on random weights, odd and non-square sizes, batches that split by
/// crops and by rows (the fast pass's two schedules).
#[test]
fn fast_and_candle_passes_agree() {
    let f = FoldedBackbone::random(3);
    let fast = Backbone::new(&f, &Device::Cpu, Path::Fast).unwrap();
    let slow = Backbone::new(&f, &Device::Cpu, Path::Candle).unwrap();
    for &(n, h, w) in &[(1, 33, 33), (3, 40, 24), (4, 17, 65)] {
        let x = formula_input(h.max(w), &(0..n).collect::<Vec<_>>())
            .narrow(2, 0, h)
            .unwrap()
            .narrow(3, 0, w)
            .unwrap()
            .contiguous()
            .unwrap();
        let a = fast.forward_stages(&x).unwrap();
        let b = slow.forward_stages(&x).unwrap();
        for (i, (a, b)) in a.iter().zip(&b).enumerate() {
            assert_eq!(a.dims(), b.dims());
            let (a, b) = (vec_f64(a), vec_f64(b));
            let d = a
                .iter()
                .zip(&b)
                .map(|(x, y)| (x - y).abs())
                .fold(0.0, f64::max);
            let scale = max_abs(&b).max(1.0);
            assert!(
                d <= 1e-4 * scale,
                "{n}x{h}x{w} stage {i}: max |diff| {d} of {scale}"
            );
        }
    }
}

/// Which pass `bundled` picks follows the CPU and `NEEDLE_KERNELS`: run directly, and again
/// in a child process of this test binary with `NEEDLE_KERNELS=candle` (read once per
/// process, so the switch can only be tested in a fresh one).
#[test]
fn needle_kernels_candle_forces_the_candle_pass() {
    let bb = Backbone::bundled(&Device::Cpu).unwrap();
    let forced = std::env::var("NEEDLE_KERNELS").as_deref() == Ok("candle");
    let want = if forced || !crate::model::kernels::avx2::avx2_fma_detected() {
        Path::Candle
    } else {
        Path::Fast
    };
    assert_eq!(bb.path(), want, "NEEDLE_KERNELS forced: {forced}");
    if forced {
        // The candle pass is what runs, and it still gives the reference's activations.
        assert_matches(Path::Candle, "s96", 96, &[2]);
        let x = formula_input(64, &[0]);
        let [a, ..] = bb.forward_stages(&x).unwrap();
        assert_eq!(a.dims(), &[1, 40, 8, 8]);
        return;
    }
    let out = std::process::Command::new(std::env::current_exe().unwrap())
        .args([
            "--exact",
            "model::backbone::tests::needle_kernels_candle_forces_the_candle_pass",
            "--test-threads=1",
        ])
        .env("NEEDLE_KERNELS", "candle")
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success() && text.contains("1 passed"),
        "the child with NEEDLE_KERNELS=candle failed:\n{text}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// `bench/backbone.sh`'s needle half: the backbone's forward on each work of
/// [`crate::bench::BACKBONE_WORKS`], one JSON line per path (`BACKBONE {...}`).
/// `NEEDLE_BENCH_RUNS` timed runs (default 15); `NEEDLE_BENCH_CANDLE=0` skips candle's pass.
#[test]
#[ignore = "a benchmark: bench/backbone.sh runs it"]
fn bench_backbone() {
    let runs = std::env::var("NEEDLE_BENCH_RUNS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(15);
    let mut paths = vec![Path::detect()];
    if paths[0] != Path::Candle && std::env::var("NEEDLE_BENCH_CANDLE").as_deref() != Ok("0") {
        paths.push(Path::Candle);
    }
    for r in crate::bench::backbone(runs, &paths).unwrap() {
        println!("BACKBONE {}", serde_json::to_string(&r).unwrap());
    }
}
