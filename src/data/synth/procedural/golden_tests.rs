//! The golden of every procedural kind: kinds `p00000` to `p03999`, each as its surface
//! sampled on a grid (exact bits of every field the renderer reads) and as a small needle
//! rendering through the whole scene pipeline, hashed per block of 100 kinds and over all.
//! The RoboCup@Work parts have their own bit-for-bit check (`tests/synth.rs`, the committed
//! fixture); this one is for refactors of the procedural code, which must not move a pixel.
//!
//! When a change of the look is meant, run with `NEEDLE_PRINT_GOLDEN=1 --nocapture` and
//! paste the printed table here, in a commit of its own that says why.

use sha2::{Digest, Sha256};

use super::super::{render_needle, KindRef};
use super::*;

/// Surface samples per side of a kind's box.
const GRID: usize = 24;
/// The needle rendering's size: small, so that 4000 of them take about a second.
const W: u32 = 48;
const H: u32 = 36;
const SEED: u64 = 24;
const KINDS: u32 = 4000;
const BLOCK: u32 = 100;

/// sha256 of blocks p00000-p00099, p00100-p00199, ... (hex, first 16 digits).
const BLOCKS: [&str; 40] = [
    "b122c2972f97b012",
    "a0e8db0eebe418a7",
    "c1c458cf242f31f8",
    "158afc62ef897de4",
    "f0b58670b7a4d027",
    "3fffded159381187",
    "34795d92d4df1fd6",
    "43800f563f35c2c2",
    "8a12bba563d777d0",
    "8b4a8bf4b0ab131b",
    "01c7eb21d4d574f6",
    "98dabf31217e7c5f",
    "ed9e9537a5fa11e6",
    "1b202379c14ecc5d",
    "ad5b94cb3a17466a",
    "97f6864a14e0e229",
    "c74fa4d1b5cb3a13",
    "fec3d7cbd8bc25d6",
    "50845225b208c431",
    "9b62f3dc17962a12",
    "b53fc9d316061c4e",
    "68d47db51f77078c",
    "0e0bcb4eb621c2dd",
    "2bfb54d2c92ec001",
    "85443c3173be4077",
    "6fcceaa3803fc545",
    "6f882bb3138f274a",
    "30f321875be7bd42",
    "e648ec8fc5c79cc6",
    "da16c5d74994b714",
    "c9438f3e8f576abe",
    "cbdd00378565b30d",
    "9537215a06c5a1f7",
    "d134a74a791352cf",
    "06cda28abf62949b",
    "d3f7536d35ce5dc9",
    "ef9071dc1f56443d",
    "47f7cb911c1d9b84",
    "d7f5c7d321a164ad",
    "88ac8f4c125622ad",
];
/// sha256 over the 40 full block hashes.
const ALL: &str = "52366fff0c7ad400e70d91c12da1e0ef4686f3f9ed6b1a8a522ac522a51aaddd";

fn push_material(h: &mut Sha256, m: &Material) {
    for c in m.albedo {
        h.update(c.to_bits().to_le_bytes());
    }
    h.update(m.spec.to_bits().to_le_bytes());
    h.update(m.shininess.to_le_bytes());
    h.update(m.brushed.to_bits().to_le_bytes());
    h.update(m.env.to_bits().to_le_bytes());
}

/// Everything the renderers read of kind `id`, as bytes into `h`.
fn push_kind(h: &mut Sha256, id: u32) {
    let k = kind(id);
    h.update(id.to_le_bytes());
    h.update(k.family.name().as_bytes());
    h.update(k.style.as_bytes());
    let p = &k.palette;
    for m in [
        p.main,
        p.second,
        p.deco,
        p.bright,
        k.variant(1),
        k.variant(2),
    ] {
        push_material(h, &m);
    }
    for c in p.ink {
        h.update(c.to_bits().to_le_bytes());
    }
    for x in [k.half[0], k.half[1], k.top] {
        h.update(x.to_bits().to_le_bytes());
    }
    let [hu, hv] = k.half;
    for j in 0..GRID {
        for i in 0..GRID {
            // Cell centres across the box and a little beyond it (the anti-aliased rim).
            let u = hu * 1.1 * ((i as f32 + 0.5) / GRID as f32 * 2.0 - 1.0);
            let v = hv * 1.1 * ((j as f32 + 0.5) / GRID as f32 * 2.0 - 1.0);
            h.update(k.outline(u, v).to_bits().to_le_bytes());
            match k.eval(u, v, 0.5) {
                None => h.update([0u8]),
                Some(s) => {
                    h.update([1u8, s.slot as u8]);
                    for x in [s.sd, s.shade, s.spec_k, s.n[0], s.n[1], s.n[2], s.height] {
                        h.update(x.to_bits().to_le_bytes());
                    }
                    h.update(s.cyl.map_or(u32::MAX, f32::to_bits).to_le_bytes());
                }
            }
        }
    }
    let s = render_needle(KindRef::Procedural(id), W, H, false, SEED);
    h.update(s.rgb.as_raw());
    h.update(s.mask.as_raw());
    for o in &s.objects {
        h.update(o.class.as_bytes());
        for x in [o.x, o.y, o.radius] {
            h.update(x.to_bits().to_le_bytes());
        }
    }
}

fn hex(d: &[u8]) -> String {
    d.iter().map(|b| format!("{b:02x}")).collect()
}

/// The 40 block hashes, on every core (each block is independent).
fn block_hashes() -> Vec<[u8; 32]> {
    let blocks = (KINDS / BLOCK) as usize;
    let threads = std::thread::available_parallelism()
        .map_or(2, |n| n.get())
        .min(blocks);
    let mut out = vec![[0u8; 32]; blocks];
    std::thread::scope(|s| {
        for (t, chunk) in out.chunks_mut(blocks.div_ceil(threads)).enumerate() {
            let first = t * blocks.div_ceil(threads);
            s.spawn(move || {
                for (k, slot) in chunk.iter_mut().enumerate() {
                    let b = (first + k) as u32;
                    let mut h = Sha256::new();
                    for id in b * BLOCK..(b + 1) * BLOCK {
                        push_kind(&mut h, id);
                    }
                    *slot = h.finalize().into();
                }
            });
        }
    });
    out
}

#[test]
fn every_procedural_kind_renders_as_committed() {
    let blocks = block_hashes();
    let mut all = Sha256::new();
    for b in &blocks {
        all.update(b);
    }
    let all = hex(&all.finalize());
    let got: Vec<String> = blocks.iter().map(|b| hex(&b[..8])).collect();
    if std::env::var_os("NEEDLE_PRINT_GOLDEN").is_some() {
        println!("const BLOCKS: [&str; 40] = {got:#?};\nconst ALL: &str = {all:?};");
    }
    let changed: Vec<String> = got
        .iter()
        .zip(BLOCKS)
        .enumerate()
        .filter(|(_, (g, want))| g.as_str() != *want)
        .map(|(i, _)| {
            let lo = i as u32 * BLOCK;
            format!("{}-{}", kind_name(lo), kind_name(lo + BLOCK - 1))
        })
        .collect();
    assert!(
        changed.is_empty() && all == ALL,
        "procedural kinds render differently in {} of 40 blocks: {}",
        changed.len(),
        changed.join(", ")
    );
}
