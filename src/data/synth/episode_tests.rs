//! Tests of episodes and the stream: determinism, held-out kinds, distinct kinds, the
//! episode rules, and the dataset writer.

use super::*;
use crate::data::Dataset;

/// A sheet of procedural kinds, one needle each, for looking at them:
/// `NEEDLE_SHEET=/tmp/kinds.png NEEDLE_SHEET_FROM=0 cargo test --release --lib -- --ignored kinds_sheet`
#[test]
#[ignore]
fn kinds_sheet() {
    let out = std::env::var("NEEDLE_SHEET").unwrap_or_else(|_| "/tmp/needle_kinds.png".into());
    let from: u32 = std::env::var("NEEDLE_SHEET_FROM")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(0);
    let zoom: u32 = std::env::var("NEEDLE_SHEET_ZOOM")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(1);
    let (rw, rh) = (480 * zoom, 360 * zoom);
    let (cw, ch, cols, rows) = (240u32, 180u32, 6u32, 4u32);
    let mut sheet = image::RgbImage::new(cw * cols, ch * rows);
    for k in 0..cols * rows {
        let id = from + k;
        let s = render_needle(KindRef::Procedural(id), rw, rh, false, 3);
        let p = procedural::kind(id);
        eprintln!("{id}: {} / {} half {:?}", p.family.name(), p.style, p.half);
        // Crop around the part.
        let (mut x0, mut y0, mut x1, mut y1) = (rw, rh, 0u32, 0u32);
        for (x, y, m) in s.mask.enumerate_pixels() {
            if m.0[0] > 0 {
                x0 = x0.min(x);
                y0 = y0.min(y);
                x1 = x1.max(x);
                y1 = y1.max(y);
            }
        }
        let (cx, cy) = ((x0 + x1) / 2, (y0 + y1) / 2);
        let sx = cx.saturating_sub(cw / 2).min(rw - cw);
        let sy = cy.saturating_sub(ch / 2).min(rh - ch);
        let crop = image::imageops::crop_imm(&s.rgb, sx, sy, cw, ch).to_image();
        image::imageops::replace(
            &mut sheet,
            &crop,
            ((k % cols) * cw) as i64,
            ((k / cols) * ch) as i64,
        );
    }
    sheet.save(out).unwrap();
}

/// Episodes side by side (needle | haystack), for looking at them:
/// `NEEDLE_SHEET=/tmp/eps.png cargo test --release --lib -- --ignored episodes_sheet`
#[test]
#[ignore]
fn episodes_sheet() {
    let out = std::env::var("NEEDLE_SHEET").unwrap_or_else(|_| "/tmp/needle_episodes.png".into());
    let from: u64 = std::env::var("NEEDLE_SHEET_FROM")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(0);
    let cfg = EpisodeConfig {
        width: 320,
        height: 240,
        ..EpisodeConfig::default()
    };
    let rows = 4u32;
    let mut sheet = image::RgbImage::new(640, 240 * rows);
    for k in 0..rows {
        let e = render_episode(&cfg, 1, from + k as u64);
        eprintln!(
            "{}: target {} absent {} random {} roles {:?} classes {:?}",
            from + k as u64,
            e.target,
            e.absent,
            e.random_colour,
            e.roles,
            e.haystack
                .objects
                .iter()
                .map(|o| &o.class)
                .collect::<Vec<_>>()
        );
        image::imageops::replace(&mut sheet, &e.needle.rgb, 0, (k * 240) as i64);
        image::imageops::replace(&mut sheet, &e.haystack.rgb, 320, (k * 240) as i64);
    }
    sheet.save(out).unwrap();
}

/// `cargo test --release --lib -- --ignored episode_speed --nocapture`
#[test]
#[ignore]
fn episode_speed() {
    for (w, h) in [(128, 96), (256, 192)] {
        for depth in [false, true] {
            let r = episode_rate(w, h, depth, 60);
            println!(
                "{w}x{h} depth {depth}: {:.1} episodes/s on 1 thread ({:.2} ms each), {:.1}/s streamed on {} threads",
                r.one_thread,
                1e3 / r.one_thread,
                r.stream,
                r.threads
            );
        }
    }
}

#[test]
#[ignore]
fn episode_profile() {
    let cfg = EpisodeConfig {
        width: 256,
        height: 192,
        depth: true,
        ..EpisodeConfig::default()
    };
    for i in 0..6 {
        std::hint::black_box(render_episode(&cfg, 1, i));
    }
}

fn tiny(pool: Pool) -> EpisodeConfig {
    EpisodeConfig {
        width: 96,
        height: 72,
        depth: true,
        pool,
        switch_needles: true,
        ..EpisodeConfig::default()
    }
}

fn digest(s: &SynthScene) -> (Vec<u8>, Vec<u16>, Vec<u8>, String) {
    (
        s.rgb.as_raw().clone(),
        s.depth.clone().unwrap_or_default(),
        s.mask.as_raw().clone(),
        serde_json::to_string(&s.objects).unwrap(),
    )
}

type Digest = (Vec<u8>, Vec<u16>, Vec<u8>, String);

fn episode_digest(e: &Episode) -> (u64, String, Digest, Digest, Vec<(String, Digest)>, String) {
    (
        e.index,
        e.target.clone(),
        digest(&e.needle),
        digest(&e.haystack),
        e.switch_needles
            .iter()
            .map(|(c, s)| (c.clone(), digest(s)))
            .collect(),
        format!("{:?} {} {}", e.roles, e.absent, e.random_colour),
    )
}

#[test]
fn an_episode_is_a_pure_function_and_the_stream_repeats_it_on_any_thread_count() {
    let cfg = tiny(Pool::all(KindSet::Mixed { count: 200 }));
    let a = render_episode(&cfg, 5, 3);
    assert_eq!(
        episode_digest(&a),
        episode_digest(&render_episode(&cfg, 5, 3))
    );
    assert_ne!(
        a.haystack.rgb.as_raw(),
        render_episode(&cfg, 5, 4).haystack.rgb.as_raw()
    );
    assert_ne!(
        a.haystack.rgb.as_raw(),
        render_episode(&cfg, 6, 3).haystack.rgb.as_raw()
    );
    // Switch needles off changes nothing else.
    let plain = EpisodeConfig {
        switch_needles: false,
        ..cfg.clone()
    };
    let b = render_episode(&plain, 5, 3);
    assert!(b.switch_needles.is_empty());
    assert_eq!(digest(&a.needle), digest(&b.needle));
    assert_eq!(digest(&a.haystack), digest(&b.haystack));

    let want: Vec<_> = (0..8)
        .map(|i| episode_digest(&render_episode(&cfg, 5, i)))
        .collect();
    for threads in [1, 3] {
        let mut s = EpisodeStream::start(cfg.clone(), 5, threads);
        let got: Vec<_> = (0..8).map(|_| episode_digest(&s.next_episode())).collect();
        assert_eq!(got, want, "{threads} threads");
        assert_eq!(s.position(), 8);
    }
    let mut s = EpisodeStream::start_at(cfg.clone(), 5, 2, 4);
    assert_eq!(episode_digest(&s.next().unwrap()), want[4]);
    // Dropping a stream with renderers busy and waiting returns.
    let mut s = EpisodeStream::start(cfg, 5, 2);
    let _ = s.next_episode();
    drop(s);
}

fn kind_of(class: &str) -> KindRef {
    KindRef::parse_class(class)
        .unwrap_or_else(|| panic!("{class} is not a kind"))
        .0
}

#[test]
fn held_out_kinds_never_appear_in_training_episodes_and_only_they_in_evaluation_ones() {
    let set = KindSet::Mixed { count: 60 };
    let hold: KindSpec = "p00040-p00059,Axis,M20".parse().unwrap();
    let train = EpisodeConfig {
        width: 64,
        height: 48,
        depth: false,
        hard_share: 0.8,
        parts: (3, 10),
        ..tiny(Pool::new(set, None, Some(&hold), None).unwrap())
    };
    let eval = EpisodeConfig {
        pool: Pool::new(set, Some(&hold), None, None).unwrap(),
        ..train.clone()
    };
    let mut seen = std::collections::BTreeSet::new();
    for i in 0..250 {
        for (cfg, held) in [(&train, false), (&eval, true)] {
            let e = render_episode(cfg, 11, i);
            let mut classes = vec![e.target.clone()];
            for s in [&e.needle, &e.haystack]
                .into_iter()
                .chain(e.switch_needles.iter().map(|(_, s)| s))
            {
                classes.extend(s.objects.iter().map(|o| o.class.clone()));
            }
            classes.extend(e.switch_needles.iter().map(|(c, _)| c.clone()));
            for c in classes {
                let k = kind_of(&c);
                assert_eq!(hold.contains(k), held, "episode {i}: {c}");
                assert!(cfg.pool.contains(k));
                if !held {
                    seen.insert(k);
                }
            }
        }
    }
    // Training still sees nearly every kind it may.
    assert!(seen.len() >= 45, "{}", seen.len());
}

/// A crude look at one object: a colour histogram of its pixels, and the shape of its
/// mask (size, elongation, how much of its ellipse it fills, holes).
fn descriptor(s: &SynthScene, id: u8) -> ([f32; 27], [f32; 4]) {
    let (w, h) = (s.mask.width() as usize, s.mask.height() as usize);
    let m = s.mask.as_raw();
    let rgb = s.rgb.as_raw();
    let mut hist = [0.0f32; 27];
    let (mut n, mut sx, mut sy) = (0.0f64, 0.0f64, 0.0f64);
    let (mut x0, mut y0, mut x1, mut y1) = (w, h, 0, 0);
    for (p, &v) in m.iter().enumerate() {
        if v == id {
            let (x, y) = (p % w, p / w);
            let b = |c: u8| (c as usize * 3 / 256).min(2);
            hist[b(rgb[p * 3]) * 9 + b(rgb[p * 3 + 1]) * 3 + b(rgb[p * 3 + 2])] += 1.0;
            n += 1.0;
            sx += x as f64;
            sy += y as f64;
            (x0, y0, x1, y1) = (x0.min(x), y0.min(y), x1.max(x), y1.max(y));
        }
    }
    let n = n.max(1.0);
    hist.iter_mut().for_each(|v| *v /= n as f32);
    let (mx, my) = (sx / n, sy / n);
    let (mut cxx, mut cyy, mut cxy) = (0.0f64, 0.0f64, 0.0f64);
    for (p, &v) in m.iter().enumerate() {
        if v == id {
            let (dx, dy) = ((p % w) as f64 - mx, (p / w) as f64 - my);
            cxx += dx * dx;
            cyy += dy * dy;
            cxy += dx * dy;
        }
    }
    let (a, b, c) = (cxx / n, cyy / n, cxy / n);
    let t = ((a - b) * (a - b) / 4.0 + c * c).sqrt();
    let (l1, l2) = ((a + b) / 2.0 + t, ((a + b) / 2.0 - t).max(0.05));
    let fill = n / (4.0 * std::f64::consts::PI * (l1 * l2).sqrt());
    // Holes: background pockets inside the box that do not reach its border.
    let (bw, bh) = (x1 + 1 - x0.min(x1), y1 + 1 - y0.min(y1));
    let mut seen = vec![false; bw * bh];
    let mut holes = 0;
    for start in 0..bw * bh {
        let (sx0, sy0) = (start % bw + x0, start / bw + y0);
        if seen[start] || m[sy0 * w + sx0] == id {
            continue;
        }
        let (mut stack, mut border, mut size) = (vec![start], false, 0);
        seen[start] = true;
        while let Some(q) = stack.pop() {
            size += 1;
            let (qx, qy) = (q % bw, q / bw);
            if qx == 0 || qy == 0 || qx == bw - 1 || qy == bh - 1 {
                border = true;
            }
            for (nx, ny) in [
                (qx.wrapping_sub(1), qy),
                (qx + 1, qy),
                (qx, qy.wrapping_sub(1)),
                (qx, qy + 1),
            ] {
                if nx < bw && ny < bh && !seen[ny * bw + nx] && m[(ny + y0) * w + nx + x0] != id {
                    seen[ny * bw + nx] = true;
                    stack.push(ny * bw + nx);
                }
            }
        }
        if !border && size >= 2 {
            holes += 1;
        }
    }
    (
        hist,
        [
            (n as f32).ln(),
            ((l1 / l2).sqrt() as f32).ln(),
            fill as f32,
            holes.min(6) as f32,
        ],
    )
}

fn distance(a: &([f32; 27], [f32; 4]), b: &([f32; 27], [f32; 4])) -> f32 {
    let colour: f32 = a.0.iter().zip(&b.0).map(|(x, y)| (x - y).abs()).sum();
    let s = (a.1[0] - b.1[0]).abs() * 0.5
        + (a.1[1] - b.1[1]).abs()
        + (a.1[2] - b.1[2]).abs() * 2.0
        + (a.1[3] - b.1[3]).abs().min(3.0) * 0.3;
    colour + s
}

#[test]
fn two_kinds_differ_more_than_two_renderings_of_one_kind() {
    let ids: Vec<u32> = (0..36).map(|i| i * 109 + 7).collect();
    let desc: Vec<_> = ids
        .iter()
        .map(|&id| {
            let k = KindRef::Procedural(id);
            [1, 2].map(|seed| descriptor(&render_needle(k, 192, 144, false, seed), 1))
        })
        .collect();
    let (mut ok, mut pairs, mut within, mut between) = (0, 0, 0.0, 0.0);
    for i in 0..desc.len() {
        for j in i + 1..desc.len() {
            let wi = distance(&desc[i][0], &desc[i][1]);
            let wj = distance(&desc[j][0], &desc[j][1]);
            let b = distance(&desc[i][0], &desc[j][1]);
            pairs += 1;
            within += (wi + wj) * 0.5;
            between += b;
            if b > wi.max(wj) {
                ok += 1;
            }
        }
    }
    let share = ok as f32 / pairs as f32;
    let ratio = between / within;
    eprintln!("pairs {pairs}: separated {share:.3}, between/within {ratio:.2}");
    assert!(share > 0.85, "only {share} of kind pairs are told apart");
    assert!(ratio > 2.0, "between/within distance ratio {ratio}");
}

#[test]
fn episodes_follow_the_rules() {
    let cfg = EpisodeConfig {
        absent_share: 0.2,
        random_colour_share: 0.25,
        hard_share: 0.6,
        ..tiny(Pool::all(KindSet::Mixed { count: 300 }))
    };
    let n = 200;
    let (mut absent, mut random, mut two, mut same_shape, mut same_colour) = (0, 0, 0, 0, 0);
    // Colour gaps of haystack instances to the needle's part, by role.
    let mut gaps: std::collections::BTreeMap<&str, (f32, usize)> = Default::default();
    for i in 0..n {
        let e = render_episode(&cfg, 21, i);
        let (w, h) = (cfg.width as usize, cfg.height as usize);
        // The needle: one whole part of the target kind, clear of the edge.
        assert_eq!(e.needle.objects.len(), 1, "episode {i}");
        assert_eq!(e.needle.objects[0].class, e.target);
        let margin = ((0.03 * w as f32).max(2.0)).floor() as usize;
        for (p, &m) in e.needle.mask.as_raw().iter().enumerate() {
            assert!(m <= 1);
            if m == 1 {
                let (x, y) = (p % w, p / w);
                assert!(
                    x >= margin && y >= margin && x < w - margin && y < h - margin,
                    "episode {i}: needle pixel {x},{y} at the edge"
                );
            }
        }
        let hay = &e.haystack;
        assert!(
            (cfg.parts.0..=cfg.parts.1).contains(&hay.objects.len()),
            "episode {i}: {} parts",
            hay.objects.len()
        );
        assert_eq!(e.roles.len(), hay.objects.len());
        let targets = e.roles.iter().filter(|r| **r == Role::Target).count();
        assert_eq!(e.absent, targets == 0);
        assert!(targets <= 2);
        absent += e.absent as usize;
        random += e.random_colour as usize;
        two += (targets == 2) as usize;
        let variant = format!("{}.v", e.target);
        let needle_col = mean_colour(&e.needle, 1);
        for (k, (o, r)) in hay.objects.iter().zip(&e.roles).enumerate() {
            match r {
                Role::Target => assert_eq!(o.class, e.target),
                Role::SameShape => {
                    assert!(o.class.starts_with(&variant), "{}", o.class);
                    assert!(
                        !e.random_colour,
                        "episode {i}: same shape in a random-colour episode"
                    );
                }
                Role::SameColour | Role::Distractor => {
                    assert!(
                        o.class != e.target && !o.class.starts_with(&variant),
                        "{}",
                        o.class
                    )
                }
            }
            if !e.random_colour {
                let name = match r {
                    Role::Target => "target",
                    Role::SameShape => "same shape",
                    Role::SameColour => "same colour",
                    Role::Distractor => "distractor",
                };
                let g = gaps.entry(name).or_default();
                g.0 += colour_distance(mean_colour(hay, k as u8 + 1), needle_col);
                g.1 += 1;
            }
        }
        same_shape += e.roles.contains(&Role::SameShape) as usize;
        same_colour += e.roles.contains(&Role::SameColour) as usize;
        // Switch needles: one per other class, each showing that class alone.
        let mut others: Vec<&str> = hay
            .objects
            .iter()
            .map(|o| o.class.as_str())
            .filter(|c| *c != e.target)
            .collect();
        others.sort();
        others.dedup();
        let mut keys: Vec<&str> = e.switch_needles.iter().map(|(c, _)| c.as_str()).collect();
        keys.sort();
        assert_eq!(keys, others, "episode {i}");
        for (c, s) in &e.switch_needles {
            assert_eq!(s.objects.len(), 1);
            assert_eq!(&s.objects[0].class, c);
        }
    }
    let share = |k: usize| k as f32 / n as f32;
    assert!((0.12..0.3).contains(&share(absent)), "absent {absent}");
    assert!(
        (0.15..0.36).contains(&share(random)),
        "random colour {random}"
    );
    assert!(
        two >= 20 && same_shape >= 20 && same_colour >= 20,
        "{two} {same_shape} {same_colour}"
    );
    let mean = |k: &str| gaps[k].0 / gaps[k].1 as f32;
    eprintln!(
        "colour gaps to the needle: {:?}",
        gaps.keys().map(|k| (k, mean(k))).collect::<Vec<_>>()
    );
    // Hard distractors relate to the target as they should, on average over lighting.
    assert!(mean("same colour") < 0.7 * mean("distractor"));
    assert!(mean("target") < 0.7 * mean("same shape"));
}

fn mean_colour(s: &SynthScene, id: u8) -> [f32; 3] {
    let (mut sum, mut n) = ([0.0f32; 3], 0.0f32);
    for (p, &m) in s.mask.as_raw().iter().enumerate() {
        if m == id {
            for (c, v) in sum.iter_mut().enumerate() {
                *v += s.rgb.as_raw()[p * 3 + c] as f32 / 255.0;
            }
            n += 1.0;
        }
    }
    sum.map(|v| v / n.max(1.0))
}

/// Colour distance that ignores overall brightness (the needle and haystack are lit
/// differently): chromaticity plus a little log-brightness.
fn colour_distance(a: [f32; 3], b: [f32; 3]) -> f32 {
    let sa = a.iter().sum::<f32>().max(0.02);
    let sb = b.iter().sum::<f32>().max(0.02);
    let chroma: f32 = (0..3).map(|c| (a[c] / sa - b[c] / sb).abs()).sum();
    chroma + 0.3 * (sa / sb).ln().abs()
}

#[test]
fn episode_datasets_open_and_repeat_byte_for_byte() {
    let cfg = EpisodeConfig {
        width: 64,
        height: 48,
        ..tiny(Pool::all(KindSet::Mixed { count: 50 }))
    };
    let (d1, d2) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let m1 = write_episodes(d1.path(), &cfg, 3, 5, &mut |_, _| {}).unwrap();
    let m2 = write_episodes(d2.path(), &cfg, 3, 5, &mut |_, _| {}).unwrap();
    assert_eq!(m1, m2);
    let read = |d: &std::path::Path, rel: &str| std::fs::read(d.join(rel)).unwrap();
    assert_eq!(
        read(d1.path(), "dataset.json"),
        read(d2.path(), "dataset.json")
    );
    for s in &m1.scenes {
        for rel in [Some(&s.rgb), s.depth.as_ref(), s.mask.as_ref()]
            .into_iter()
            .flatten()
        {
            assert_eq!(read(d1.path(), rel), read(d2.path(), rel), "{rel}");
        }
    }
    let ds = Dataset::open(d1.path()).unwrap();
    assert_eq!(ds.meta.episodes.len(), 5);
    let e = render_episode(&cfg, 3, 2);
    let meta = &ds.meta.episodes[2];
    assert_eq!(meta.target, e.target);
    assert_eq!(meta.switch_needles.len(), e.switch_needles.len());
    let hay = ds
        .meta
        .scenes
        .iter()
        .find(|s| s.id == meta.haystack)
        .unwrap();
    assert_eq!(hay.objects, e.haystack.objects);
    assert_eq!(meta.roles.len(), hay.objects.len());
    assert!(
        m1.source.starts_with("needle synth --episodes 5 --seed 3"),
        "{}",
        m1.source
    );
    assert!(ds.classes.len() >= 2);
    let bad = EpisodeConfig {
        parts: (5, 2),
        ..cfg
    };
    let err = write_episodes(d1.path(), &bad, 3, 1, &mut |_, _| {}).unwrap_err();
    assert!(err.to_string().contains("parts per haystack"), "{err}");
}

/// Draws a ring of radius r round (x, y), 2 px thick.
fn ring(img: &mut image::RgbImage, x: f32, y: f32, r: f32, c: [u8; 3]) {
    let (w, h) = img.dimensions();
    for py in 0..h {
        for px in 0..w {
            let d = (px as f32 - x).hypot(py as f32 - y);
            if (d - r).abs() < 1.2 {
                img.put_pixel(px, py, image::Rgb(c));
            }
        }
    }
}

/// Regenerates the README pictures of procedural kinds and episodes:
/// `cargo test --release --lib -- --ignored write_episode_examples`
#[test]
#[ignore]
fn write_episode_examples() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("datasets/examples");
    std::fs::create_dir_all(&dir).unwrap();
    // One kind of each family, then more of the varied ones.
    let mut picks: Vec<u32> = Vec::new();
    for f in procedural::Family::ALL {
        if let Some(id) =
            (0..400).find(|&id| procedural::kind(id).family == f && !picks.contains(&id))
        {
            picks.push(id);
        }
    }
    for f in [
        procedural::Family::Shaft,
        procedural::Family::Nut,
        procedural::Family::Bracket,
        procedural::Family::Gear,
    ] {
        if let Some(id) = (0..400)
            .rev()
            .find(|&id| procedural::kind(id).family == f && !picks.contains(&id))
        {
            picks.push(id);
        }
    }
    let (cw, ch, cols) = (192u32, 144u32, 5u32);
    let rows = (picks.len() as u32).div_ceil(cols);
    let mut sheet = image::RgbImage::new(cw * cols, ch * rows);
    for (k, &id) in picks.iter().enumerate() {
        let s = render_needle(KindRef::Procedural(id), 960, 720, false, 5);
        let (mut x0, mut y0, mut x1, mut y1) = (960u32, 720u32, 0u32, 0u32);
        for (x, y, m) in s.mask.enumerate_pixels() {
            if m.0[0] > 0 {
                (x0, y0, x1, y1) = (x0.min(x), y0.min(y), x1.max(x), y1.max(y));
            }
        }
        // Crop round the part with some table, and shrink it to the cell.
        let side = ((x1 - x0).max((y1 - y0) * 4 / 3) + 40).clamp(cw, 900);
        let (sw, sh) = (side, side * 3 / 4);
        let sx = ((x0 + x1) / 2).saturating_sub(sw / 2).min(960 - sw);
        let sy = ((y0 + y1) / 2).saturating_sub(sh / 2).min(720 - sh);
        let crop = image::imageops::crop_imm(&s.rgb, sx, sy, sw, sh).to_image();
        let cell = image::imageops::resize(&crop, cw, ch, image::imageops::FilterType::Triangle);
        let k = k as u32;
        image::imageops::replace(
            &mut sheet,
            &cell,
            ((k % cols) * cw) as i64,
            ((k / cols) * ch) as i64,
        );
        let p = procedural::kind(id);
        println!("{}: {} / {}", p.name(), p.family.name(), p.style);
    }
    sheet.save(dir.join("procedural_kinds.png")).unwrap();

    // An episode with hard distractors, and a random-colour one.
    let cfg = EpisodeConfig {
        width: 320,
        height: 240,
        parts: (5, 8),
        ..EpisodeConfig::default()
    };
    let hard = (0..500)
        .map(|i| render_episode(&cfg, 7, i))
        .find(|e| {
            e.roles.contains(&Role::SameShape)
                && e.roles.contains(&Role::SameColour)
                && e.roles.iter().filter(|r| **r == Role::Target).count() == 2
        })
        .unwrap();
    let random = (0..500)
        .map(|i| render_episode(&cfg, 8, i))
        .find(|e| e.random_colour && !e.absent && e.roles.contains(&Role::SameColour))
        .unwrap();
    let mut sheet = image::RgbImage::new(640, 480);
    for (row, e) in [&hard, &random].into_iter().enumerate() {
        let mut hay = e.haystack.rgb.clone();
        for (o, r) in e.haystack.objects.iter().zip(&e.roles) {
            let c = match r {
                Role::Target => [40, 230, 60],
                Role::SameShape => [255, 150, 0],
                Role::SameColour => [255, 40, 220],
                Role::Distractor => continue,
            };
            ring(&mut hay, o.x, o.y, o.radius * 1.4, c);
        }
        image::imageops::replace(&mut sheet, &e.needle.rgb, 0, row as i64 * 240);
        image::imageops::replace(&mut sheet, &hay, 320, row as i64 * 240);
        println!(
            "episode {} (seed {}): target {}, {:?}",
            e.index,
            7 + row,
            e.target,
            e.haystack
                .objects
                .iter()
                .zip(&e.roles)
                .map(|(o, r)| format!("{} {r:?}", o.class))
                .collect::<Vec<_>>()
        );
    }
    sheet.save(dir.join("episode.png")).unwrap();
}
