use super::render::{haystack_count, render, MIN_VISIBLE};
use super::*;
use crate::domain::{ClassTable, Rng};

fn small() -> SynthConfig {
    SynthConfig {
        width: 320,
        height: 240,
        ..SynthConfig::default()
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

#[test]
fn same_scene_same_bytes_other_seed_other_image() {
    let cfg = small();
    let a = render_scene(&cfg, 7, 3);
    let b = render_scene(&cfg, 7, 3);
    assert_eq!(digest(&a), digest(&b));
    let c = render_scene(&cfg, 8, 3);
    assert_ne!(a.rgb.as_raw(), c.rgb.as_raw());
    let d = render_scene(&cfg, 7, 4);
    assert_ne!(a.rgb.as_raw(), d.rgb.as_raw());
}

#[test]
fn write_dataset_twice_gives_identical_files_that_open() {
    let cfg = SynthConfig {
        width: 160,
        height: 120,
        ..SynthConfig::default()
    };
    let (d1, d2) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let mut calls = Vec::new();
    let m1 = write_dataset(d1.path(), &cfg, 5, 6, &mut |d, t| calls.push((d, t))).unwrap();
    let m2 = write_dataset(d2.path(), &cfg, 5, 6, &mut |_, _| {}).unwrap();
    assert_eq!(m1, m2);
    assert_eq!(calls.first(), Some(&(0, 6)));
    assert_eq!(calls.last(), Some(&(6, 6)));
    assert_eq!(m1.source, "needle synth --seed 5 --scenes 6");
    assert_eq!(m1.scenes[1].id, "000001");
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
    assert_eq!(ds.meta.scenes.len(), 6);
    assert_eq!(ds.classes, ClassTable::robocup());
    let limits = crate::data::DecodeLimits::default();
    let s = &ds.meta.scenes[0];
    let rgb = crate::data::image_io::read_rgb(&ds.path(&s.rgb), &limits).unwrap();
    assert_eq!(rgb.dimensions(), (160, 120));
    let (w, h, depth) =
        crate::data::image_io::read_depth(&ds.path(s.depth.as_ref().unwrap()), &limits).unwrap();
    assert_eq!((w, h), (160, 120));
    assert!(depth
        .iter()
        .filter(|&&d| d > 0)
        .all(|&d| (250..700).contains(&d)));
    let mask = crate::data::image_io::read_image(&ds.path(s.mask.as_ref().unwrap()), &limits)
        .unwrap()
        .to_luma8();
    assert_eq!(
        mask.as_raw().iter().copied().max().unwrap_or(0) as usize,
        s.objects.len()
    );
}

#[test]
fn haystack_counts_follow_a_long_tailed_spread() {
    let mut rng = Rng::new(11);
    let mut hist = [0usize; 13];
    for _ in 0..20_000 {
        hist[haystack_count(&mut rng)] += 1;
    }
    assert_eq!(hist[0] + hist[1], 0);
    assert!((2..=12).all(|n| hist[n] > 0), "{hist:?}");
    let few: usize = hist[2..=4].iter().sum();
    assert!(few as f32 > 0.7 * 20_000.0, "{hist:?}");
    assert!(hist[2] > hist[3] && hist[3] > hist[4] && hist[4] > hist[6]);
}

#[test]
fn classes_cover_needles_and_haystacks_and_truth_matches_the_mask() {
    let cfg = small();
    let mut needle_classes = [0usize; 13];
    let mut hay_classes = [0usize; 13];
    let mut counts = Vec::new();
    let table = ClassTable::robocup();
    for i in 0..150 {
        let r = render(&cfg.sanitized(), 21, i);
        let s = &r.scene;
        let n = s.objects.len();
        assert!((1..=12).contains(&n));
        let mut area = vec![0u32; n + 1];
        let mut sum = vec![(0.0f64, 0.0f64); n + 1];
        for (p, &m) in s.mask.as_raw().iter().enumerate() {
            assert!(
                (m as usize) <= n,
                "scene {i}: mask value {m} with {n} objects"
            );
            area[m as usize] += 1;
            sum[m as usize].0 += (p % 320) as f64;
            sum[m as usize].1 += (p / 320) as f64;
        }
        for (k, o) in s.objects.iter().enumerate() {
            let id = table.id(&o.class).unwrap().index();
            if n == 1 {
                needle_classes[id] += 1;
            } else {
                hay_classes[id] += 1;
            }
            let a = area[k + 1];
            assert!(a > 0, "scene {i} object {k} has no pixels");
            assert!(
                a as f32 >= 0.25 * r.full_area[k] as f32,
                "scene {i} object {k}"
            );
            assert!(a as f32 >= MIN_VISIBLE * r.full_area[k] as f32 * 0.999);
            // The pickup point is the visible centre of gravity...
            let (cx, cy) = (sum[k + 1].0 / a as f64, sum[k + 1].1 / a as f64);
            assert!((cx as f32 - o.x).abs() < 0.01 && (cy as f32 - o.y).abs() < 0.01);
            // ...and lies on, or within a label radius of, the object's own pixels.
            let near = s.mask.enumerate_pixels().any(|(x, y, m)| {
                m.0[0] as usize == k + 1 && (x as f32 - o.x).hypot(y as f32 - o.y) < o.radius
            });
            assert!(
                near,
                "scene {i} object {k} ({}) pickup far from its mask",
                o.class
            );
            assert_eq!(o.radius, 15.0 * 320.0 / 256.0);
            let d = o.depth_mm.unwrap();
            assert!((300.0..650.0).contains(&d), "{d}");
        }
        if n > 1 {
            counts.push(n);
        }
    }
    assert!(
        needle_classes.iter().all(|&c| c > 0),
        "needles {needle_classes:?}"
    );
    assert!(
        hay_classes.iter().all(|&c| c > 0),
        "haystacks {hay_classes:?}"
    );
    assert!(counts.len() > 50 && counts.len() < 100, "{}", counts.len());
    assert_eq!(counts.iter().min(), Some(&2));
    assert!(*counts.iter().max().unwrap() >= 7, "{counts:?}");
    let few = counts.iter().filter(|&&n| n <= 4).count();
    assert!(few as f32 > 0.6 * counts.len() as f32, "{counts:?}");
}

/// Median depth of the part's pixels against the table right around it.
fn relief(s: &SynthScene, w: usize) -> f32 {
    let d = s.depth.as_ref().unwrap();
    let m = s.mask.as_raw();
    let (mut xs, mut ys) = (Vec::new(), Vec::new());
    for (p, &v) in m.iter().enumerate() {
        if v == 1 {
            xs.push(p % w);
            ys.push(p / w);
        }
    }
    let (x0, x1) = (*xs.iter().min().unwrap(), *xs.iter().max().unwrap());
    let (y0, y1) = (*ys.iter().min().unwrap(), *ys.iter().max().unwrap());
    let (mut part, mut table) = (Vec::new(), Vec::new());
    let h = m.len() / w;
    for y in y0.saturating_sub(12)..(y1 + 12).min(h) {
        for x in x0.saturating_sub(12)..(x1 + 12).min(w) {
            let p = y * w + x;
            if d[p] == 0 {
                continue;
            }
            match m[p] {
                1 => part.push(d[p]),
                0 => table.push(d[p]),
                _ => {}
            }
        }
    }
    let med = |v: &mut Vec<u16>| {
        v.sort_unstable();
        v[v.len() / 2] as f32
    };
    med(&mut table) - med(&mut part)
}

#[test]
fn distance_tube_hides_in_depth_while_profiles_stand_out() {
    let cfg = SynthConfig {
        needle_share: 1.0,
        ..small()
    };
    let (mut tubes, mut profiles) = (0, 0);
    for i in 0..120 {
        let s = render_scene(&cfg, 3, i);
        assert_eq!(s.objects.len(), 1);
        match s.objects[0].class.as_str() {
            "Distance_Tube" => {
                let r = relief(&s, 320);
                assert!(r < 4.0, "tube relief {r}");
                tubes += 1;
            }
            "F20_20_B" | "F20_20_G" => {
                let r = relief(&s, 320);
                assert!(r >= 15.0, "profile relief {r}");
                profiles += 1;
            }
            _ => {}
        }
    }
    assert!(tubes >= 3 && profiles >= 3, "{tubes} {profiles}");
}

#[test]
fn odd_configs_do_not_panic() {
    for cfg in [
        SynthConfig {
            width: 0,
            height: 0,
            needle_share: f32::NAN,
            depth: false,
        },
        SynthConfig {
            width: 37,
            height: 5000,
            needle_share: -3.0,
            depth: true,
        },
    ] {
        let s = render_scene(&cfg, u64::MAX, u64::MAX);
        assert!(s.rgb.width() >= 32 && s.rgb.height() <= 4096);
        assert_eq!(s.depth.is_some(), cfg.depth);
    }
    let none = SynthConfig {
        needle_share: 0.0,
        ..small()
    };
    assert!((0..10).all(|i| render_scene(&none, 1, i).objects.len() >= 2));
}

/// `cargo test --release -- --ignored synth_speed --nocapture`
#[test]
#[ignore]
fn synth_speed() {
    let cfg = SynthConfig::default();
    let n = 40;
    let t = std::time::Instant::now();
    for i in 0..n {
        std::hint::black_box(render_scene(&cfg, 1, i));
    }
    let one = t.elapsed().as_secs_f64();
    println!(
        "render_scene 640x480, 1 thread: {:.1} scenes/s ({:.1} ms each)",
        n as f64 / one,
        one * 1e3 / n as f64
    );
    let dir = tempfile::tempdir().unwrap();
    let t = std::time::Instant::now();
    write_dataset(dir.path(), &cfg, 1, n as usize, &mut |_, _| {}).unwrap();
    let all = t.elapsed().as_secs_f64();
    let threads = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1);
    println!(
        "write_dataset 640x480 with PNGs, {threads} threads: {:.1} scenes/s",
        n as f64 / all
    );
}

/// Regenerates the README pictures: `cargo test --release -- --ignored write_examples`
#[test]
#[ignore]
fn write_examples() {
    let cfg = SynthConfig::default();
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("datasets/examples");
    std::fs::create_dir_all(&dir).unwrap();
    let table = ClassTable::robocup();
    let find = |want: &dyn Fn(&SynthScene) -> bool| {
        (0..500u64)
            .map(|i| (i, render_scene(&cfg, 1, i)))
            .find(|(_, s)| want(s))
            .unwrap()
    };
    let (ni, needle) = find(&|s| s.objects.len() == 1 && s.objects[0].class == "Motor");
    needle.rgb.save(dir.join("needle.png")).unwrap();
    let (hi, hay) = find(&|s| (5..=7).contains(&s.objects.len()));
    let mut img = hay.rgb.clone();
    let circles: Vec<_> = hay
        .objects
        .iter()
        .map(|o| crate::domain::Circle {
            class: table.id(&o.class).unwrap(),
            x: o.x,
            y: o.y,
            radius: o.radius,
        })
        .collect();
    crate::data::draw::draw_circles(&mut img, &circles);
    img.save(dir.join("haystack_labeled.png")).unwrap();
    println!(
        "needle = scene {ni}, haystack = scene {hi}: {:?}",
        hay.objects.iter().map(|o| &o.class).collect::<Vec<_>>()
    );
}

/// A 4x3 grid of half-size scenes for looking at the variety:
/// `NEEDLE_SHEET=/tmp/sheet.png NEEDLE_SHEET_FROM=0 cargo test --release -- --ignored contact_sheet`
#[test]
#[ignore]
fn contact_sheet() {
    let out = std::env::var("NEEDLE_SHEET").unwrap_or_else(|_| "/tmp/needle_sheet.png".into());
    let from: u64 = std::env::var("NEEDLE_SHEET_FROM")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(0);
    let cfg = SynthConfig::default();
    let mut sheet = image::RgbImage::new(320 * 4, 240 * 3);
    for k in 0..12u64 {
        let s = render_scene(&cfg, 1, from + k);
        let mut view = s.rgb.clone();
        if std::env::var("NEEDLE_SHEET_DEPTH").is_ok() {
            // Height above the farthest reading, 0..60 mm as black..white; holes red.
            let d = s.depth.as_ref().unwrap();
            let far = d.iter().copied().max().unwrap_or(0) as f32;
            for (p, px) in view.pixels_mut().enumerate() {
                px.0 = if d[p] == 0 {
                    [255, 0, 0]
                } else {
                    let g = ((far - d[p] as f32) / 60.0 * 255.0).clamp(0.0, 255.0) as u8;
                    [g, g, g]
                };
            }
        }
        let small = image::imageops::resize(&view, 320, 240, image::imageops::FilterType::Triangle);
        image::imageops::replace(
            &mut sheet,
            &small,
            (k % 4) as i64 * 320,
            (k / 4) as i64 * 240,
        );
    }
    sheet.save(out).unwrap();
}
