//! An evaluation for people: a readable table for the terminal, and a report folder with
//! `report.md` (tables, definitions, the paper's figures beside), `metrics.json`,
//! `confusion.png`, `learning_curves.png` (from a training run's event log) and
//! `examples.png` (needle | haystack | truth | prediction, as the paper's figure).
//!
//! Pictures are drawn with plotters (text, shapes, axes) into RGB buffers that the `image`
//! crate writes as PNG; the image crate only composes and tints pixels. The text font is
//! DejaVu Sans, bundled into the binary.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use image::{Rgb, RgbImage};
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};
use serde::{Deserialize, Serialize};

use super::run::{EvalOutcome, EvalReport, Example, GroupMetrics};
use super::EvalError;
use crate::domain::geometry::Map;
use crate::domain::metrics::Confusion;
use crate::domain::ClassTable;

/// The paper's reference figures (RoboCup@Work, RGB).
pub const PAPER_ONE_SHOT_ACCURACY: f64 = 0.731;
pub const PAPER_ONE_SHOT_IOU: f64 = 0.45;
pub const PAPER_ONE_SHOT_PICKUP: f64 = 0.8753;
pub const PAPER_RETRAINED_ACCURACY: f64 = 0.94;
pub const PAPER_RETRAINED_PICKUP: f64 = 0.9777;

const FONT_NAME: &str = "sans-serif";

fn register_font() {
    crate::plot::ensure_font();
}

fn plot_err<E: std::fmt::Display>(e: E) -> EvalError {
    EvalError::Plot(e.to_string())
}

fn pct(v: Option<f64>) -> String {
    v.map(|v| format!("{:.1} %", 100.0 * v))
        .unwrap_or_else(|| "–".into())
}

fn num(v: Option<f64>, digits: usize) -> String {
    v.map(|v| format!("{v:.digits$}"))
        .unwrap_or_else(|| "–".into())
}

/// One point of a learning curve: an `eval` event of a training run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CurvePoint {
    pub iteration: u64,
    pub accuracy: Option<f64>,
    pub iou: Option<f64>,
    pub baseline_accuracy: Option<f64>,
    pub switch: Option<f64>,
}

/// The learning curve of a run: every line of its `events.jsonl` with `"event": "eval"`
/// (what `needle train --eval-every N` writes through the eval hook; the metrics object is
/// [`EvalReport::summary`]). Unreadable lines are skipped; a missing file is an error.
pub fn read_curves(events: &Path) -> Result<Vec<CurvePoint>, EvalError> {
    let text = std::fs::read_to_string(events)
        .map_err(|e| EvalError::Io(format!("cannot read {}: {e}", events.display())))?;
    let mut out: Vec<CurvePoint> = text
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter(|v| v["event"] == "eval")
        .filter_map(|v| {
            let m = &v["metrics"];
            Some(CurvePoint {
                iteration: v["iteration"].as_u64()?,
                accuracy: m["accuracy"].as_f64(),
                iou: m["iou"].as_f64(),
                baseline_accuracy: m["baseline_accuracy"].as_f64(),
                switch: m["switch"].as_f64(),
            })
        })
        .collect();
    // A resumed run may repeat an iteration: keep the last record of each.
    out.reverse();
    let mut seen = std::collections::HashSet::new();
    out.retain(|p| seen.insert(p.iteration));
    out.sort_by_key(|p| p.iteration);
    Ok(out)
}

/// "  (95 % 61.2–74.0)" or nothing.
fn ci(v: Option<[f64; 2]>) -> String {
    v.map(|[lo, hi]| format!("  (95 % {:.1}–{:.1})", 100.0 * lo, 100.0 * hi))
        .unwrap_or_default()
}

/// The controls' rows: one line per (control, group).
fn control_lines(r: &EvalReport) -> Vec<(String, String)> {
    r.controls
        .iter()
        .map(|c| {
            let name = match c.control.as_str() {
                "needle_shuffle" => "needle shuffle (another kind's needle)",
                "histogram_matcher" => "no-learning matcher (colour histogram)",
                "oracle_candidates" => "oracle candidates (the true parts)",
                "same_instance" => "same instance (needle cut from the haystack)",
                "step0_oracle_candidates" => "step 0: encoder features on the true parts",
                "step0_ungated_regions" => "step 0: encoder features on the ungated regions",
                other => other,
            };
            let group = match c.group.as_str() {
                "held_out" => "held-out kinds",
                "known" => "known kinds",
                _ => "all queries",
            };
            (
                format!("{name}, {group}"),
                format!("{}{} of {} queries", pct(c.accuracy), ci(c.ci95), c.queries),
            )
        })
        .collect()
}

fn group_rows(out: &mut String, name: &str, g: &GroupMetrics, md: bool) {
    let rows: Vec<(&str, String)> = vec![
        ("queries", g.queries.to_string()),
        (
            "accuracy (paper)",
            format!("{}{}", pct(g.accuracy), ci(g.accuracy_ci95)),
        ),
        ("accuracy (code)", pct(g.accuracy_code)),
        (
            "baseline accuracy (ungated)",
            format!("{}{}", pct(g.baseline_accuracy), ci(g.baseline_ci95)),
        ),
        (
            "baseline accuracy (code, ungated)",
            pct(g.baseline_accuracy_code),
        ),
        (
            "gap to baseline",
            g.gap
                .map(|v| format!("{:+.1} points", 100.0 * v))
                .unwrap_or("–".into()),
        ),
        ("soft IoU vs circles", num(g.soft_iou, 3)),
        ("hard IoU vs circles", num(g.hard_iou, 3)),
        ("baseline soft IoU", num(g.baseline_soft_iou, 3)),
        (
            "soft / hard IoU vs true masks",
            format!(
                "{} / {} ({} queries)",
                num(g.soft_iou_mask, 3),
                num(g.hard_iou_mask, 3),
                g.mask_queries
            ),
        ),
        ("best point on the queried kind", pct(g.point_hit)),
        ("  baseline (ungated)", pct(g.baseline_point_hit)),
        ("pickup error, network px", num(g.pickup_px, 2)),
        ("pickup error, image px", num(g.pickup_px_image, 2)),
        ("pickup error, cm", num(g.pickup_cm, 2)),
        (
            "pickup error of correct queries, cm",
            num(g.pickup_cm_correct, 2),
        ),
        ("pickup success", pct(g.pickup_success)),
    ];
    if md {
        let _ = writeln!(out, "\n### {name}\n\n| metric | value |\n|---|---|");
        for (k, v) in rows {
            let _ = writeln!(out, "| {} | {v} |", k.trim());
        }
    } else {
        let _ = writeln!(out, "\n{name}");
        for (k, v) in rows {
            let _ = writeln!(out, "  {k:<38} {v}");
        }
    }
}

/// The readable table `needle eval` prints without `--json`.
pub fn text_table(r: &EvalReport) -> String {
    let mut s = String::new();
    let s_ = &r.settings;
    let _ = writeln!(s, "model     {}", s_.model);
    let _ = writeln!(s, "data      {}", s_.data);
    let _ = writeln!(
        s,
        "protocol  {}{} (seed {}), {} queries in {} haystacks, {} needles",
        s_.mode,
        if s_.holdout.is_empty() {
            String::new()
        } else {
            format!(" {}", s_.holdout.join(","))
        },
        s_.seed,
        r.counts.queries,
        r.counts.haystacks,
        r.counts.needles
    );
    if let Some(g) = &r.one_shot {
        group_rows(&mut s, "one-shot (held-out kinds)", g, false);
        let _ = writeln!(
            s,
            "  paper: accuracy 73.1 %, IoU 0.45, pickup success 87.53 %"
        );
    }
    if let Some(g) = &r.known {
        let title = if r.one_shot.is_some() {
            "known kinds (same haystacks)"
        } else {
            "re-trained (all kinds known, 1/5 split)"
        };
        group_rows(&mut s, title, g, false);
        if r.one_shot.is_none() {
            let _ = writeln!(s, "  paper: accuracy 94 %, pickup success 97.77 %");
        }
    }
    let sw = &r.switch;
    let _ = writeln!(s, "\ncontrols");
    let _ = writeln!(
        s,
        "  switch test (best point on the queried kind)  {} of {} queries = {}{}   baseline (ungated) {}",
        sw.gated.hits,
        sw.gated.queries,
        pct(sw.share),
        ci(r.switch_ci95),
        pct(sw.baseline_share)
    );
    let _ = writeln!(
        s,
        "    held-out kinds {}, known kinds {}, haystacks with every kind found {}",
        pct(sw.held_out_share),
        pct(sw.known_share),
        pct(sw.all_hit_share)
    );
    if let Some(h) = &r.retrieval.held_out {
        let _ = writeln!(
            s,
            "  needle-vector retrieval, held-out kinds  {} (chance {}) over {} needles",
            pct(h.share),
            pct(h.chance),
            h.queries
        );
    }
    let a = &r.retrieval.all;
    let _ = writeln!(
        s,
        "  needle-vector retrieval, all needles     {} (chance {}) over {} needles",
        pct(a.share),
        pct(a.chance),
        a.queries
    );
    for (name, value) in control_lines(r) {
        let _ = writeln!(s, "  {name:<58} {value}");
    }
    if let Some(a) = &r.absent {
        let _ = writeln!(
            s,
            "  needle absent: nothing found in {} of {} haystacks = {}{}",
            a.rejected,
            a.episodes,
            pct(a.share),
            ci(a.ci95)
        );
    }
    if let Some(g) = r.main() {
        let _ = writeln!(
            s,
            "\nper class (paper's rule)     precision  recall  support"
        );
        for c in &g.per_class {
            let _ = writeln!(
                s,
                "  {:<26} {:>9}  {:>6}  {:>7}",
                c.class,
                num(c.precision, 2),
                num(c.recall, 2),
                c.support
            );
        }
    }
    s
}

fn confusion_md(out: &mut String, c: &Confusion, classes: &ClassTable) {
    let (rows, cols) = confusion_axes(c);
    let name = |i: usize| {
        if i == c.classes {
            "none".to_string()
        } else {
            classes
                .name(crate::domain::ClassId(i as u32))
                .unwrap_or("?")
                .to_string()
        }
    };
    let _ = write!(out, "\n| needle \\ predicted |");
    for &j in &cols {
        let _ = write!(out, " {} |", name(j));
    }
    let _ = write!(out, "\n|---|");
    for _ in &cols {
        let _ = write!(out, "---|");
    }
    for &i in &rows {
        let _ = write!(out, "\n| {} |", name(i));
        for &j in &cols {
            let _ = write!(out, " {} |", c.matrix[i][j]);
        }
    }
    let _ = writeln!(out);
}

/// Rows with samples, and columns that are predicted or are a row's class (plus "none"
/// when used): the paper's full 13 x 13 when everything is used.
fn confusion_axes(c: &Confusion) -> (Vec<usize>, Vec<usize>) {
    let rows: Vec<usize> = (0..c.classes)
        .filter(|&i| c.matrix[i].iter().sum::<u64>() > 0)
        .collect();
    let cols: Vec<usize> = (0..=c.classes)
        .filter(|&j| c.matrix.iter().any(|r| r[j] > 0) || (j < c.classes && rows.contains(&j)))
        .collect();
    (rows, cols)
}

/// report.md.
pub fn markdown(r: &EvalReport, classes: &ClassTable, pictures: &[&str]) -> String {
    let mut s = String::from("# needle evaluation\n\n");
    let st = &r.settings;
    let _ = writeln!(s, "| setting | value |\n|---|---|");
    for (k, v) in [
        ("model", st.model.clone()),
        ("data", st.data.clone()),
        ("protocol", st.mode.clone()),
        (
            "held out",
            if st.holdout.is_empty() {
                "–".into()
            } else {
                st.holdout.join(", ")
            },
        ),
        ("seed", st.seed.to_string()),
        (
            "preset / channels / input",
            format!(
                "{} / {} / {}x{}",
                st.preset, st.channels, st.input[0], st.input[1]
            ),
        ),
        ("threshold", st.threshold.to_string()),
        (
            "queries (held-out / known)",
            format!(
                "{} ({} / {})",
                r.counts.queries, r.counts.held_out_queries, r.counts.known_queries
            ),
        ),
        (
            "haystacks (used / available)",
            format!("{} / {}", r.counts.haystacks, r.counts.haystacks_available),
        ),
        ("needles", r.counts.needles.to_string()),
        (
            "kinds skipped (no needle)",
            r.counts.skipped_kinds.to_string(),
        ),
    ] {
        let _ = writeln!(s, "| {k} | {v} |");
    }
    let _ = writeln!(
        s,
        "\n## Headline, beside the paper\n\n| figure | this model | paper |\n|---|---|---|"
    );
    if let Some(g) = &r.one_shot {
        let _ = writeln!(
            s,
            "| one-shot accuracy (held-out kinds) | {} | 73.1 % |",
            pct(g.accuracy)
        );
        let _ = writeln!(
            s,
            "| needle-agnostic baseline | {} | – |",
            pct(g.baseline_accuracy)
        );
        let _ = writeln!(s, "| one-shot IoU (soft) | {} | 0.45 |", num(g.soft_iou, 3));
        let _ = writeln!(
            s,
            "| one-shot pickup success | {} | 87.53 % |",
            pct(g.pickup_success)
        );
        if let Some(k) = &r.known {
            let _ = writeln!(
                s,
                "| known kinds, same haystacks: accuracy | {} (baseline {}) | – |",
                pct(k.accuracy),
                pct(k.baseline_accuracy)
            );
        }
    } else if let Some(k) = &r.known {
        let _ = writeln!(
            s,
            "| re-trained accuracy (1/5 split) | {} | 94 % |",
            pct(k.accuracy)
        );
        let _ = writeln!(
            s,
            "| needle-agnostic baseline | {} | – |",
            pct(k.baseline_accuracy)
        );
        let _ = writeln!(
            s,
            "| re-trained pickup success | {} | 97.77 % |",
            pct(k.pickup_success)
        );
    }
    let _ = writeln!(
        s,
        "| switch test | {} (baseline {}) | – |",
        pct(r.switch.share),
        pct(r.switch.baseline_share)
    );
    if let Some(h) = &r.retrieval.held_out {
        let _ = writeln!(
            s,
            "| needle-vector retrieval, held-out kinds | {} (chance {}) | – |",
            pct(h.share),
            pct(h.chance)
        );
    }
    let _ = writeln!(
        s,
        "| needle-vector retrieval, all needles | {} (chance {}) | – |",
        pct(r.retrieval.all.share),
        pct(r.retrieval.all.chance)
    );
    for (name, value) in control_lines(r) {
        let _ = writeln!(s, "| {name} | {value} | – |");
    }
    if let Some(a) = &r.absent {
        let _ = writeln!(
            s,
            "| needle absent: nothing found | {}{} of {} haystacks | – |",
            pct(a.share),
            ci(a.ci95),
            a.episodes
        );
    }

    let _ = writeln!(s, "\n## Metrics");
    if let Some(g) = &r.one_shot {
        group_rows(&mut s, "One-shot: held-out kinds", g, true);
    }
    if let Some(g) = &r.known {
        let t = if r.one_shot.is_some() {
            "Known kinds in the same haystacks"
        } else {
            "All kinds known (re-training split)"
        };
        group_rows(&mut s, t, g, true);
    }
    let sw = &r.switch;
    let _ = writeln!(
        s,
        "\n### Switch test\n\n| | gated | ungated baseline |\n|---|---|---|\n| queries on their kind | {} of {} = {} | {} of {} = {} |\n| held-out kinds' queries | {} | |\n| known kinds' queries | {} | |\n| haystacks with every kind found | {} | {} |",
        sw.gated.hits, sw.gated.queries, pct(sw.share),
        sw.ungated.hits, sw.ungated.queries, pct(sw.baseline_share),
        pct(sw.held_out_share), pct(sw.known_share),
        pct(sw.all_hit_share), pct(sw.ungated.all_hit_share()),
    );
    if let Some(g) = r.main() {
        let _ = writeln!(s, "\n## Per class (paper's Table 1 layout)\n\n| class | precision | recall | support |\n|---|---|---|---|");
        for c in &g.per_class {
            let _ = writeln!(
                s,
                "| {} | {} | {} | {} |",
                c.class,
                num(c.precision, 2),
                num(c.recall, 2),
                c.support
            );
        }
        let _ = writeln!(
            s,
            "\nConfusion matrix (rows: needle class, columns: predicted):"
        );
        confusion_md(&mut s, &g.confusion, classes);
    }
    if !pictures.is_empty() {
        let _ = writeln!(s, "\n## Pictures\n");
        for p in pictures {
            let _ = writeln!(s, "![{p}]({p})\n");
        }
    }
    let _ = writeln!(s, "\n## Definitions\n");
    for (k, v) in &r.definitions {
        let _ = writeln!(s, "- **{k}**: {v}");
    }
    s
}

fn save_rgb(path: &Path, w: u32, h: u32, buf: Vec<u8>) -> Result<(), EvalError> {
    let img = RgbImage::from_raw(w, h, buf).ok_or_else(|| EvalError::Plot("buffer size".into()))?;
    let mut bytes = Vec::new();
    img.write_to(
        &mut std::io::Cursor::new(&mut bytes),
        image::ImageFormat::Png,
    )
    .map_err(plot_err)?;
    crate::data::write_atomic(path, &bytes).map_err(|e| EvalError::Io(e.to_string()))
}

/// The confusion matrix as a picture: cells shaded by the row share, with their counts.
pub fn confusion_png(
    path: &Path,
    c: &Confusion,
    classes: &ClassTable,
    title: &str,
) -> Result<(), EvalError> {
    register_font();
    let (rows, cols) = confusion_axes(c);
    let cell = 44i32;
    let (left, top) = (150i32, 150i32);
    let w = (left + cell * cols.len().max(1) as i32 + 30) as u32;
    let h = (top + cell * rows.len().max(1) as i32 + 60) as u32;
    let mut buf = vec![255u8; (w * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(plot_err)?;
        let font = |sz: i32| (FONT_NAME, sz).into_font();
        let name = |i: usize| {
            if i == c.classes {
                "none".to_string()
            } else {
                classes
                    .name(crate::domain::ClassId(i as u32))
                    .unwrap_or("?")
                    .to_string()
            }
        };
        root.draw(&Text::new(title.to_string(), (10, 10), font(18)))
            .map_err(plot_err)?;
        root.draw(&Text::new("predicted →", (left, top - 20), font(13)))
            .map_err(plot_err)?;
        root.draw(&Text::new("needle class ↓", (10, top - 20), font(13)))
            .map_err(plot_err)?;
        for (cj, &j) in cols.iter().enumerate() {
            let x = left + cj as i32 * cell + cell / 2;
            let style = font(12).transform(FontTransform::Rotate270).color(&BLACK);
            root.draw(&Text::new(name(j), (x - 6, top - 28), style))
                .map_err(plot_err)?;
        }
        for (ri, &i) in rows.iter().enumerate() {
            let y = top + ri as i32 * cell;
            let total: u64 = c.matrix[i].iter().sum();
            let style = font(12)
                .color(&BLACK)
                .pos(Pos::new(HPos::Right, VPos::Center));
            root.draw(&Text::new(name(i), (left - 6, y + cell / 2), style))
                .map_err(plot_err)?;
            for (cj, &j) in cols.iter().enumerate() {
                let x = left + cj as i32 * cell;
                let v = c.matrix[i][j];
                let share = if total > 0 {
                    v as f64 / total as f64
                } else {
                    0.0
                };
                let shade = (255.0 * (1.0 - 0.85 * share)) as u8;
                let fill = if i == j {
                    RGBColor(shade, 255 - (255 - shade) / 3, shade)
                } else {
                    RGBColor(255, shade, shade)
                };
                root.draw(&Rectangle::new(
                    [(x, y), (x + cell, y + cell)],
                    fill.filled(),
                ))
                .map_err(plot_err)?;
                root.draw(&Rectangle::new(
                    [(x, y), (x + cell, y + cell)],
                    BLACK.mix(0.3),
                ))
                .map_err(plot_err)?;
                if v > 0 {
                    let style = font(13)
                        .color(&BLACK)
                        .pos(Pos::new(HPos::Center, VPos::Center));
                    root.draw(&Text::new(
                        v.to_string(),
                        (x + cell / 2, y + cell / 2),
                        style,
                    ))
                    .map_err(plot_err)?;
                }
            }
        }
        root.present().map_err(plot_err)?;
    }
    save_rgb(path, w, h, buf)
}

type Series = (&'static str, RGBColor, fn(&CurvePoint) -> Option<f64>);

/// Accuracy, IoU, the baseline and the switch share per iteration.
pub fn curves_png(path: &Path, points: &[CurvePoint], title: &str) -> Result<(), EvalError> {
    register_font();
    let (w, h) = (900u32, 500u32);
    let mut buf = vec![255u8; (w * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(plot_err)?;
        let max_it = points.iter().map(|p| p.iteration).max().unwrap_or(1).max(1);
        let mut chart = ChartBuilder::on(&root)
            .caption(title, (FONT_NAME, 20))
            .margin(15)
            .x_label_area_size(45)
            .y_label_area_size(55)
            .build_cartesian_2d(0u64..max_it, 0f64..1f64)
            .map_err(plot_err)?;
        chart
            .configure_mesh()
            .x_desc("iteration")
            .y_desc("share / IoU")
            .label_style((FONT_NAME, 13))
            .draw()
            .map_err(plot_err)?;
        let series: [Series; 4] = [
            ("accuracy", BLUE, |p| p.accuracy),
            ("IoU (soft)", RED, |p| p.iou),
            (
                "baseline accuracy (ungated)",
                RGBColor(120, 120, 120),
                |p| p.baseline_accuracy,
            ),
            ("switch test", RGBColor(0, 150, 0), |p| p.switch),
        ];
        for (name, color, f) in series {
            let pts: Vec<(u64, f64)> = points
                .iter()
                .filter_map(|p| f(p).map(|v| (p.iteration, v.clamp(0.0, 1.0))))
                .collect();
            if pts.is_empty() {
                continue;
            }
            chart
                .draw_series(LineSeries::new(pts.clone(), color.stroke_width(2)))
                .map_err(plot_err)?
                .label(name)
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
                });
            chart
                .draw_series(pts.iter().map(|&p| Circle::new(p, 3, color.filled())))
                .map_err(plot_err)?;
        }
        chart
            .configure_series_labels()
            .label_font((FONT_NAME, 13))
            .border_style(BLACK)
            .background_style(WHITE.mix(0.85))
            .position(SeriesLabelPosition::LowerRight)
            .draw()
            .map_err(plot_err)?;
        root.present().map_err(plot_err)?;
    }
    save_rgb(path, w, h, buf)
}

/// The haystack with the belief map tinted on it (alpha = belief · 0.6; `data::draw::tint`).
pub fn tinted(rgb: &RgbImage, map: &Map, color: [u8; 3]) -> RgbImage {
    crate::data::draw::tint(rgb, &map.data, (map.width, map.height), color)
}

fn upscale(rgb: &[u8], w: usize, h: usize, s: u32) -> RgbImage {
    let img = RgbImage::from_raw(w as u32, h as u32, rgb.to_vec())
        .unwrap_or_else(|| RgbImage::new(w.max(1) as u32, h.max(1) as u32));
    image::imageops::resize(
        &img,
        w as u32 * s,
        h as u32 * s,
        image::imageops::FilterType::Nearest,
    )
}

fn upscale_map(m: &Map, s: usize) -> Map {
    let (w, h) = (m.width * s, m.height * s);
    let mut data = vec![0f32; w * h];
    for y in 0..h {
        for x in 0..w {
            data[y * w + x] = m
                .data
                .get((y / s) * m.width + x / s)
                .copied()
                .unwrap_or(0.0);
        }
    }
    Map {
        width: w,
        height: h,
        data,
    }
}

/// The paper's figure: one row per example, needle | haystack | truth | prediction (the
/// belief map with its pickup point, a yellow cross in a ring, and the best point).
pub fn examples_png(path: &Path, r: &EvalReport, examples: &[Example]) -> Result<(), EvalError> {
    register_font();
    let Some(first) = examples.first() else {
        return Err(EvalError::Plot("no examples to draw".into()));
    };
    let (tw, th) = (first.map.width, first.map.height);
    let scale = if tw <= 160 { 2 } else { 1 };
    let (cw, ch) = ((tw * scale) as u32, (th * scale) as u32);
    let pad = 8u32;
    let header = 30u32;
    let label = 22u32;
    let w = 4 * cw + 5 * pad;
    let h = header + examples.len() as u32 * (label + ch + pad);
    let mut canvas = RgbImage::from_pixel(w, h, Rgb([255, 255, 255]));
    for (row, ex) in examples.iter().enumerate() {
        let y0 = header + row as u32 * (label + ch + pad) + label;
        let (nw, nh) = ex.needle_size;
        let needle = upscale(&ex.needle_rgb, nw, nh, scale as u32);
        let hay = upscale(&ex.haystack_rgb, tw, th, scale as u32);
        let truth = tinted(&hay, &upscale_map(&ex.truth, scale), [0, 220, 0]);
        let mut pred = tinted(&hay, &upscale_map(&ex.map, scale), [255, 0, 0]);
        let q = &r.queries[ex.query];
        let mut pts = Vec::new();
        if let Some([x, y]) = q.gated.pickup {
            pts.push((x * scale as f32, y * scale as f32));
        }
        if let Some([x, y]) = q.gated.best_point {
            pts.push((x * scale as f32, y * scale as f32));
        }
        crate::data::draw::draw_points(&mut pred, &pts, 6).map_err(plot_err)?;
        for (k, tile) in [needle, hay, truth, pred].iter().enumerate() {
            let x0 = pad + k as u32 * (cw + pad);
            image::imageops::overlay(&mut canvas, tile, x0 as i64, y0 as i64);
        }
    }
    let mut buf = canvas.into_raw();
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        let font = |sz: i32| (FONT_NAME, sz).into_font();
        for (k, t) in ["needle", "haystack", "truth", "prediction"]
            .iter()
            .enumerate()
        {
            let x = (pad + k as u32 * (cw + pad)) as i32;
            root.draw(&Text::new(t.to_string(), (x, 8), font(15)))
                .map_err(plot_err)?;
        }
        for (row, ex) in examples.iter().enumerate() {
            let q = &r.queries[ex.query];
            let y = (header + row as u32 * (label + ch + pad) + 3) as i32;
            let verdict = if q.gated.correct { "correct" } else { "wrong" };
            let kind = match q.kind {
                super::QueryKind::HeldOut => "held-out",
                super::QueryKind::Known => "known",
            };
            let text = format!(
                "{} ({kind}) in {}: {verdict}, predicted {}, IoU {:.2}",
                q.class,
                q.haystack,
                q.gated.predicted.as_deref().unwrap_or("none"),
                q.gated.soft_iou
            );
            let color = if q.gated.correct {
                RGBColor(0, 120, 0)
            } else {
                RGBColor(180, 0, 0)
            };
            root.draw(&Text::new(text, (pad as i32, y), font(13).color(&color)))
                .map_err(plot_err)?;
        }
        root.present().map_err(plot_err)?;
    }
    save_rgb(path, w, h, buf)
}

/// Writes the report folder; returns the files written.
pub fn write_dir(
    dir: &Path,
    out: &EvalOutcome,
    classes: &ClassTable,
    curves: Option<&[CurvePoint]>,
) -> Result<Vec<PathBuf>, EvalError> {
    std::fs::create_dir_all(dir)
        .map_err(|e| EvalError::Io(format!("cannot create {}: {e}", dir.display())))?;
    let r = &out.report;
    let mut files = Vec::new();
    let mut pictures = Vec::new();
    if let Some(g) = r.main() {
        let p = dir.join("confusion.png");
        let title = if r.one_shot.is_some() {
            "Confusion, held-out kinds (paper's rule)"
        } else {
            "Confusion, all kinds (paper's rule)"
        };
        confusion_png(&p, &g.confusion, classes, title)?;
        pictures.push("confusion.png");
        files.push(p);
    }
    if let Some(c) = curves.filter(|c| !c.is_empty()) {
        let p = dir.join("learning_curves.png");
        curves_png(&p, c, "Evaluation during training")?;
        pictures.push("learning_curves.png");
        files.push(p);
    }
    if !out.examples.is_empty() {
        let p = dir.join("examples.png");
        examples_png(&p, r, &out.examples)?;
        pictures.push("examples.png");
        files.push(p);
    }
    let json = serde_json::to_vec_pretty(r).map_err(|e| EvalError::Io(e.to_string()))?;
    let p = dir.join("metrics.json");
    crate::data::write_atomic(&p, &json).map_err(|e| EvalError::Io(e.to_string()))?;
    files.push(p);
    let p = dir.join("report.md");
    crate::data::write_atomic(&p, markdown(r, classes, &pictures).as_bytes())
        .map_err(|e| EvalError::Io(e.to_string()))?;
    files.push(p);
    Ok(files)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::domain::ClassId;

    #[test]
    fn curves_come_from_eval_events_last_record_wins() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("events.jsonl");
        std::fs::write(
            &p,
            concat!(
                "{\"event\":\"started\",\"preset\":\"cpu\"}\n",
                "{\"event\":\"eval\",\"iteration\":500,\"metrics\":{\"accuracy\":0.5,\"iou\":0.2}}\n",
                "not json\n",
                "{\"event\":\"eval\",\"iteration\":1000,\"metrics\":{\"accuracy\":0.6,\"iou\":0.3,\"switch\":0.7}}\n",
                "{\"event\":\"eval\",\"iteration\":500,\"metrics\":{\"accuracy\":0.55,\"iou\":null}}\n",
            ),
        )
        .unwrap();
        let c = read_curves(&p).unwrap();
        assert_eq!(c.len(), 2);
        assert_eq!(
            (c[0].iteration, c[0].accuracy, c[0].iou),
            (500, Some(0.55), None)
        );
        assert_eq!(c[1].switch, Some(0.7));
        assert!(read_curves(&dir.path().join("missing.jsonl")).is_err());
        let png = dir.path().join("c.png");
        curves_png(&png, &c, "test").unwrap();
        assert!(image::open(&png).is_ok());
    }

    #[test]
    fn confusion_picture_and_table() {
        let dir = tempfile::tempdir().unwrap();
        let t = ClassTable::robocup();
        let mut c = Confusion::new(13);
        c.add(ClassId(3), Some(ClassId(3)));
        c.add(ClassId(3), Some(ClassId(6)));
        c.add(ClassId(6), None);
        let p = dir.path().join("confusion.png");
        confusion_png(&p, &c, &t, "test").unwrap();
        let img = image::open(&p).unwrap().to_rgb8();
        // some cell got shaded, and the text drew dark pixels
        assert!(img.pixels().any(|p| p.0[0] < 80 && p.0[1] < 80));
        let mut s = String::new();
        confusion_md(&mut s, &c, &t);
        assert!(s.contains("Distance_Tube") && s.contains("none") && s.contains("| 1 |"));
        let (rows, cols) = confusion_axes(&c);
        assert_eq!(rows, vec![3, 6]);
        assert_eq!(cols, vec![3, 6, 13]);
    }

    #[test]
    fn tint_and_points() {
        let mut img = RgbImage::from_pixel(20, 10, Rgb([0, 0, 0]));
        let mut m = Map::zeros(20, 10);
        m.data[0] = 1.0;
        let t = tinted(&img, &m, [255, 0, 0]);
        assert_eq!(t.get_pixel(0, 0).0[0], 153);
        assert_eq!(t.get_pixel(1, 0).0[0], 0);
        // an empty map leaves the image alone
        assert_eq!(tinted(&img, &Map::zeros(3, 3), [255, 0, 0]), img);
        crate::data::draw::draw_points(&mut img, &[(10.0, 5.0), (50.0, 50.0)], 3).unwrap();
        let lit = (6..15).flat_map(|x| (1..10).map(move |y| (x, y)));
        assert!(lit
            .into_iter()
            .any(|(x, y)| img.get_pixel(x, y).0 != [0, 0, 0]));
    }
}
