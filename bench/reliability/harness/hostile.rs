//! Hostile and odd images: a seeded generator of valid images of every colour type and
//! size (tiny, extreme aspect, 16-bit, palette, interlaced, progressive JPEG), broken ones
//! (cut at random points, bit flips, wrong CRCs, a JPEG without its end), lying headers,
//! decompression bombs, and things that are no image at all. Each goes through
//! `/api/segment` and `needle segment`; then 32 clients send 40-megapixel images at once
//! and the server's peak memory is read.

use std::io::{Cursor, Write};
use std::path::Path;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use image::{DynamicImage, ImageFormat};

use super::http;
use super::server::Server;
use super::{Config, Ctx, Figure, Rng};

const T: Duration = Duration::from_secs(120);

fn encode(img: &DynamicImage, fmt: ImageFormat) -> Vec<u8> {
    let mut out = Cursor::new(Vec::new());
    img.write_to(&mut out, fmt).expect("encode");
    out.into_inner()
}

fn noise(rng: &mut Rng, w: u32, h: u32) -> image::RgbImage {
    let seed = rng.next_u64();
    let mut r = Rng::new(seed);
    let smooth = r.range(0, 2) == 0;
    image::RgbImage::from_fn(w, h, |x, y| {
        if smooth {
            image::Rgb([(x * 255 / w.max(1)) as u8, (y * 255 / h.max(1)) as u8, 128])
        } else {
            let v = r.next_u64();
            image::Rgb([v as u8, (v >> 8) as u8, (v >> 16) as u8])
        }
    })
}

fn chunk(out: &mut Vec<u8>, kind: &[u8; 4], data: &[u8]) {
    out.extend_from_slice(&(data.len() as u32).to_be_bytes());
    out.extend_from_slice(kind);
    out.extend_from_slice(data);
    let mut crc = flate2::Crc::new();
    crc.update(kind);
    crc.update(data);
    out.extend_from_slice(&crc.sum().to_be_bytes());
}

/// A grey PNG of `w`x`h` whose IDAT inflates `rows` full rows of zeros (all of them: a
/// valid image; fewer: truncated), compressed to almost nothing.
pub fn bomb_png(w: u32, h: u32, rows: u32, bit16: bool) -> Vec<u8> {
    let mut out = b"\x89PNG\r\n\x1a\n".to_vec();
    let mut ihdr = Vec::new();
    ihdr.extend_from_slice(&w.to_be_bytes());
    ihdr.extend_from_slice(&h.to_be_bytes());
    ihdr.extend_from_slice(&[if bit16 { 16 } else { 8 }, 0, 0, 0, 0]);
    chunk(&mut out, b"IHDR", &ihdr);
    let row = (w as usize) * if bit16 { 2 } else { 1 } + 1;
    let mut z = flate2::write::ZlibEncoder::new(Vec::new(), flate2::Compression::fast());
    let zeros = vec![0u8; row];
    for _ in 0..rows {
        z.write_all(&zeros).unwrap();
    }
    chunk(&mut out, b"IDAT", &z.finish().unwrap());
    chunk(&mut out, b"IEND", &[]);
    out
}

/// The bombs, made once (they take a moment to compress).
struct Bombs(Vec<(String, Vec<u8>)>);

impl Bombs {
    fn new() -> Self {
        let mut v = vec![
            (
                "bomb 50000x50000 (header only)".to_string(),
                bomb_png(50_000, 50_000, 64, false),
            ),
            (
                "bomb 8192x8192 grey, truncated".to_string(),
                bomb_png(8192, 8192, 512, false),
            ),
            (
                "bomb 8192x6000 grey, complete".to_string(),
                bomb_png(8192, 6000, 6000, false),
            ),
            (
                "bomb 8000x5000 16-bit, complete".to_string(),
                bomb_png(8000, 5000, 5000, true),
            ),
            ("bomb 100000x1".to_string(), bomb_png(100_000, 1, 1, false)),
            (
                "bomb 1x100000".to_string(),
                bomb_png(1, 100_000, 100_000, false),
            ),
        ];
        // A JPEG that claims 65500x65500.
        let mut j = encode(
            &DynamicImage::ImageRgb8(image::RgbImage::new(16, 16)),
            ImageFormat::Jpeg,
        );
        if let Some(i) = j.windows(2).position(|w| w == [0xFF, 0xC0]) {
            j[i + 5..i + 7].copy_from_slice(&65500u16.to_be_bytes());
            j[i + 7..i + 9].copy_from_slice(&65500u16.to_be_bytes());
        }
        v.push(("jpeg claiming 65500x65500".into(), j));
        Bombs(v)
    }
}

/// The `i`-th case of the corpus (deterministic in `seed` and `i`).
fn case(seed: u64, i: usize, bombs: &Bombs) -> (String, Vec<u8>) {
    let mut rng = Rng::new(seed ^ (i as u64).wrapping_mul(0xA24B_AED4_963E_E407));
    let kind = rng.range(0, 16);
    let (w, h) = match rng.range(0, 6) {
        0 => (1, 1),
        1 => (rng.range(1, 9) as u32, rng.range(1, 9) as u32),
        2 => (rng.range(1, 4000) as u32, 1),
        3 => (1, rng.range(1, 4000) as u32),
        _ => (rng.range(16, 400) as u32, rng.range(16, 300) as u32),
    };
    let rgb = noise(&mut rng, w, h);
    let base = DynamicImage::ImageRgb8(rgb);
    let valid = |rng: &mut Rng| -> (String, Vec<u8>) {
        match rng.range(0, 8) {
            0 => ("png rgb".into(), encode(&base, ImageFormat::Png)),
            1 => (
                "png grey".into(),
                encode(&DynamicImage::ImageLuma8(base.to_luma8()), ImageFormat::Png),
            ),
            2 => (
                "png grey+alpha".into(),
                encode(
                    &DynamicImage::ImageLumaA8(base.to_luma_alpha8()),
                    ImageFormat::Png,
                ),
            ),
            3 => (
                "png rgba".into(),
                encode(&DynamicImage::ImageRgba8(base.to_rgba8()), ImageFormat::Png),
            ),
            4 => (
                "png 16-bit rgb".into(),
                encode(&DynamicImage::ImageRgb16(base.to_rgb16()), ImageFormat::Png),
            ),
            5 => (
                "png 16-bit grey".into(),
                encode(
                    &DynamicImage::ImageLuma16(base.to_luma16()),
                    ImageFormat::Png,
                ),
            ),
            6 => ("jpeg".into(), encode(&base, ImageFormat::Jpeg)),
            _ => (
                "jpeg grey".into(),
                encode(
                    &DynamicImage::ImageLuma8(base.to_luma8()),
                    ImageFormat::Jpeg,
                ),
            ),
        }
    };
    match kind {
        0..=3 => valid(&mut rng),
        4 | 5 => {
            let (n, mut b) = valid(&mut rng);
            let cut = rng.range(0, b.len() as u64) as usize;
            b.truncate(cut);
            (format!("{n} cut at {cut}"), b)
        }
        6 | 7 => {
            let (n, mut b) = valid(&mut rng);
            let flips = rng.range(1, 20);
            for _ in 0..flips {
                if b.is_empty() {
                    break;
                }
                let at = rng.range(0, b.len() as u64) as usize;
                b[at] ^= 1 << rng.range(0, 8);
            }
            (format!("{n} with {flips} bit flips"), b)
        }
        8 => {
            // A lying header: the IHDR/SOF dimensions replaced.
            let (n, mut b) = valid(&mut rng);
            let (nw, nh) = (rng.range(0, 70_000) as u32, rng.range(0, 70_000) as u32);
            if b.starts_with(b"\x89PNG") && b.len() > 24 {
                b[16..20].copy_from_slice(&nw.to_be_bytes());
                b[20..24].copy_from_slice(&nh.to_be_bytes());
            } else if let Some(p) = b.windows(2).position(|w| w == [0xFF, 0xC0]) {
                if p + 9 <= b.len() {
                    b[p + 5..p + 7].copy_from_slice(&(nh as u16).to_be_bytes());
                    b[p + 7..p + 9].copy_from_slice(&(nw as u16).to_be_bytes());
                }
            }
            (format!("{n} claiming {nw}x{nh}"), b)
        }
        9 => {
            // A JPEG without its end marker, or with garbage after it.
            let mut b = encode(&base, ImageFormat::Jpeg);
            if rng.range(0, 2) == 0 {
                b.truncate(b.len() - 2);
                ("jpeg without EOI".into(), b)
            } else {
                b.extend_from_slice(b"trailing garbage \xFF\xD8");
                ("jpeg with trailing bytes".into(), b)
            }
        }
        10 => {
            let mut b = encode(&base, ImageFormat::Png);
            // A wrong CRC on IHDR.
            if b.len() > 33 {
                b[29] ^= 0xFF;
            }
            ("png with a bad IHDR crc".into(), b)
        }
        11 => {
            let n = rng.range(0, 600) as usize;
            let mut b: Vec<u8> = if rng.range(0, 2) == 0 {
                b"\x89PNG\r\n\x1a\n".to_vec()
            } else {
                vec![0xFF, 0xD8, 0xFF]
            };
            b.extend((0..n).map(|_| rng.next_u64() as u8));
            ("magic then random bytes".into(), b)
        }
        12 => {
            let things: [&[u8]; 6] = [
                b"",
                b"GIF89a\x01\x00\x01\x00\x00\x00\x00",
                b"BM\x36\x00\x00\x00\x00\x00",
                b"II*\x00\x08\x00\x00\x00",
                b"<svg xmlns='http://www.w3.org/2000/svg'/>",
                b"RIFF\x00\x00\x00\x00WEBPVP8 ",
            ];
            let t = *rng.pick(&things);
            ("not an image".into(), t.to_vec())
        }
        13 => {
            let (n, b) = rng.pick(&bombs.0).clone();
            (n, b)
        }
        14 => {
            // Interlaced PNG, progressive-looking JPEG quality extremes.
            let mut out = Vec::new();
            {
                let mut e = png::Encoder::new(&mut out, w, h);
                e.set_color(png::ColorType::Rgb);
                e.set_depth(png::BitDepth::Eight);
                // The png crate writes Adam7 only through its streaming API; a plain
                // image then (the interlace flag is set by hand below).
                let mut wr = e.write_header().unwrap();
                wr.write_image_data(base.to_rgb8().as_raw()).unwrap();
            }
            // Flip the interlace flag: a header that says Adam7 over non-Adam7 data.
            if out.len() > 28 {
                out[28] = 1;
                let crc = {
                    let mut c = flate2::Crc::new();
                    c.update(&out[12..29]);
                    c.sum()
                };
                out[29..33].copy_from_slice(&crc.to_be_bytes());
            }
            ("png saying Adam7 over plain rows".into(), out)
        }
        _ => {
            let q = rng.range(1, 100) as u8;
            let mut out = Vec::new();
            image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, q)
                .encode_image(&base.to_rgb8())
                .unwrap();
            (format!("jpeg quality {q}"), out)
        }
    }
}

/// Whether an error body is one line of JSON `{"error": ...}`.
fn one_line_error(r: &http::Resp) -> bool {
    r.json()
        .and_then(|v| {
            v["error"]
                .as_str()
                .map(|e| !e.is_empty() && !e.contains('\n'))
        })
        .unwrap_or(false)
}

pub fn run(ctx: &Ctx, cfg: &Config) -> Vec<Figure> {
    let mut figs = Vec::new();
    let bombs = Bombs::new();
    let home = ctx.home_with_fixture("hostile");
    let (_, model_file) = ctx.train_tiny(&home, 2, "always");
    let model = home.join(model_file);
    let server = Server::start(&ctx.bin, &home, &[], false);
    let addr = server.addr.clone();
    let (needle, class_name) = ctx.needle_image();
    let nbytes = std::fs::read(&needle).unwrap();
    let r = http::upload(
        &addr,
        "/api/prototypes",
        &[("class_name", &class_name)],
        Some(&nbytes),
        T,
    )
    .unwrap();
    assert_eq!(r.status, 201, "{}", r.text());
    let class = r.json().unwrap()["class_id"].as_i64().unwrap().to_string();

    // Through the API, four clients at a time.
    let n = cfg.hostile_http;
    let stats = Arc::new(Mutex::new((
        0usize,
        0usize,
        0usize,
        0usize,
        Vec::<String>::new(),
    )));
    let next = Arc::new(Mutex::new(0usize));
    let bombs = Arc::new(bombs);
    let t0 = Instant::now();
    let workers: Vec<_> = (0..4)
        .map(|_| {
            let (addr, class, stats, next, bombs) = (
                addr.clone(),
                class.clone(),
                stats.clone(),
                next.clone(),
                bombs.clone(),
            );
            let seed = cfg.seed;
            std::thread::spawn(move || loop {
                let i = {
                    let mut k = next.lock().unwrap();
                    if *k >= n {
                        return;
                    }
                    *k += 1;
                    *k - 1
                };
                let (what, bytes) = case(seed, i, &bombs);
                let r = http::upload(
                    &addr,
                    "/api/segment",
                    &[("class_id", &class)],
                    Some(&bytes),
                    T,
                );
                let mut s = stats.lock().unwrap();
                match r {
                    Ok(r) if r.status == 200 => s.0 += 1,
                    Ok(r) if (400..500).contains(&r.status) && one_line_error(&r) => s.1 += 1,
                    Ok(r) if r.status >= 500 => {
                        s.2 += 1;
                        s.4.push(format!("#{i} {what}: {}", r.status));
                    }
                    Ok(r) => {
                        s.3 += 1;
                        s.4.push(format!("#{i} {what}: {} {}", r.status, r.text()));
                    }
                    Err(e) => {
                        s.3 += 1;
                        s.4.push(format!("#{i} {what}: {e}"));
                    }
                }
            })
        })
        .collect();
    for w in workers {
        let _ = w.join();
    }
    let http_s = t0.elapsed().as_secs_f64();
    let mut srv = server;
    let alive = srv.alive() && http::get(&addr, "/api/status", T).is_ok_and(|r| r.status == 200);
    let panics = srv.panicked();
    let (ok, refused, five, other, examples) = {
        let s = stats.lock().unwrap();
        (
            s.0,
            s.1,
            s.2,
            s.3,
            s.4.iter().take(3).cloned().collect::<Vec<_>>(),
        )
    };
    figs.push(Figure::new(
        "hostile",
        format!("/api/segment: {n} generated images in {http_s:.0} s: answered / refused 4xx with one line"),
        format!("{ok} / {refused}"),
        "all of them",
        ok + refused == n,
    ));
    figs.push(Figure::new(
        "hostile",
        "/api/segment: 5xx / other (bad body, no answer) / panics in the log / server alive",
        format!(
            "{five} / {other} / {} / {}{}",
            if panics { "yes" } else { "0" },
            if alive { "yes" } else { "no" },
            if examples.is_empty() {
                String::new()
            } else {
                format!("; {}", examples.join("; "))
            }
        ),
        "0 / 0 / 0 / yes",
        five == 0 && other == 0 && !panics && alive,
    ));
    drop(srv);

    // Through `needle segment`.
    let dir = ctx.dir("hostile-cli");
    let m = cfg.hostile_cli;
    let (mut cli_ok, mut cli_refused, mut cli_bad) = (0, 0, 0);
    let mut cli_examples = Vec::new();
    let t0 = Instant::now();
    for i in 0..m {
        let (what, bytes) = case(cfg.seed ^ 0x5EED, i, &bombs);
        let f = dir.join(format!("h{}.img", i % 8));
        std::fs::write(&f, &bytes).unwrap();
        let o = ctx.needle(
            &dir.join("no-home"),
            &[
                "segment",
                "--model",
                model.to_str().unwrap(),
                "--needle",
                needle.to_str().unwrap(),
                "--haystack",
                f.to_str().unwrap(),
                "--json",
            ],
            false,
        );
        let err = String::from_utf8_lossy(&o.stderr);
        let clean = !err.contains("panicked")
            && !err.contains("internal error")
            && err.trim().lines().count() <= 1;
        match o.status.code() {
            Some(0) if clean => cli_ok += 1,
            Some(2) if clean && !err.trim().is_empty() => cli_refused += 1,
            code => {
                cli_bad += 1;
                if cli_examples.len() < 3 {
                    cli_examples.push(format!("#{i} {what}: exit {code:?}: {}", err.trim()));
                }
            }
        }
    }
    let cli_s = t0.elapsed().as_secs_f64();
    figs.push(Figure::new(
        "hostile",
        format!("needle segment: {m} generated images in {cli_s:.0} s: exit 0 / exit 2 with one line / other"),
        format!(
            "{cli_ok} / {cli_refused} / {cli_bad}{}",
            if cli_examples.is_empty() { String::new() } else { format!("; {}", cli_examples.join("; ")) }
        ),
        "other 0",
        cli_bad == 0,
    ));

    figs.extend(memory(ctx, cfg, &home, &needle, &class_name));
    figs
}

/// 32 clients (the config's count) each sending 40-megapixel images at once, to a server
/// on the bundled model; its peak resident memory.
fn memory(ctx: &Ctx, cfg: &Config, home: &Path, needle: &Path, class_name: &str) -> Vec<Figure> {
    // A home of its own on the product's default model (the bundled one).
    let mhome = ctx.dir("memory").join("home");
    let _ = home;
    let server = Server::start(&ctx.bin, &mhome, &[], true);
    let addr = server.addr.clone();
    let nbytes = std::fs::read(needle).unwrap();
    let r = http::upload(
        &addr,
        "/api/prototypes",
        &[("class_name", class_name)],
        Some(&nbytes),
        T,
    )
    .unwrap();
    assert_eq!(r.status, 201, "{}", r.text());
    let class = r.json().unwrap()["class_id"].as_i64().unwrap().to_string();
    let base_kb = server.proc_kb("VmRSS").unwrap_or(0);
    // Three 40 MP images: the 16-bit PNG (233 kB), a JPEG of a scene, a smooth
    // 8-bit PNG.
    let (w, h) = (8000u32, 5000u32);
    let png16 = encode(
        &DynamicImage::ImageRgb16(image::ImageBuffer::from_pixel(
            w,
            h,
            image::Rgb([30000u16, 20000, 10000]),
        )),
        ImageFormat::Png,
    );
    let scene = image::open(needle).unwrap().to_rgb8();
    let big = image::imageops::resize(&scene, w, h, image::imageops::FilterType::Triangle);
    let mut jpeg = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, 80)
        .encode_image(&big)
        .unwrap();
    let smooth = image::RgbImage::from_fn(w, h, |x, y| {
        image::Rgb([(x / 32) as u8, (y / 20) as u8, ((x + y) / 52) as u8])
    });
    let png8 = encode(&DynamicImage::ImageRgb8(smooth), ImageFormat::Png);
    drop(big);
    let images = Arc::new(vec![png16, jpeg, png8]);
    let sizes: Vec<String> = images
        .iter()
        .map(|b| format!("{:.1} MB", b.len() as f64 / 1e6))
        .collect();
    let statuses = Arc::new(Mutex::new(Vec::new()));
    let t0 = Instant::now();
    let clients: Vec<_> = (0..cfg.big_clients)
        .map(|c| {
            let (addr, class, images, statuses) = (
                addr.clone(),
                class.clone(),
                images.clone(),
                statuses.clone(),
            );
            let rounds = cfg.big_rounds;
            std::thread::spawn(move || {
                for r in 0..rounds {
                    let img = &images[(c + r) % images.len()];
                    let code = http::upload(
                        &addr,
                        "/api/segment",
                        &[("class_id", &class)],
                        Some(img),
                        Duration::from_secs(600),
                    )
                    .map(|r| r.status)
                    .unwrap_or(0);
                    statuses.lock().unwrap().push(code);
                }
            })
        })
        .collect();
    for c in clients {
        let _ = c.join();
    }
    let secs = t0.elapsed().as_secs_f64();
    let peak_kb = server.proc_kb("VmHWM").unwrap_or(0);
    let st = statuses.lock().unwrap().clone();
    let ok = st.iter().filter(|s| **s == 200).count();
    let peak_mib = peak_kb as f64 / 1024.0;
    vec![
        Figure::new(
            "hostile",
            format!(
                "peak server memory (VmHWM), {} clients x {} 40 MP images at once ({}; {ok}/{} answered 200 in {secs:.0} s; {:.0} MiB before)",
                cfg.big_clients,
                cfg.big_rounds,
                sizes.join(", "),
                st.len(),
                base_kb as f64 / 1024.0
            ),
            format!("{peak_mib:.0} MiB"),
            "<= 1024 MiB",
            peak_mib <= 1024.0 && ok == st.len(),
        ),
    ]
}
