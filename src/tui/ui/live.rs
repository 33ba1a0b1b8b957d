//! The live screen: the frame with the selected prototype's belief, the instances found and
//! the model that found them.

use std::sync::Arc;

use ratatui::layout::{Constraint, Layout, Rect};
use ratatui::style::{Color, Style, Stylize};
use ratatui::text::{Line, Span};
use ratatui::widgets::{Block, List, ListItem, Paragraph, Wrap};
use ratatui::Frame;
use ratatui_image::StatefulImage;

use super::{fit, model_label, placeholder, small, Graphics, BEST, OTHER};
use crate::tui::app::App;
use crate::tui::layout::image_split;
use crate::tui::picture::{self, class_color_term, HalfBlocks};

pub(super) fn draw(f: &mut Frame, app: &App, body: Rect, gfx: &mut Graphics) {
    let (img_area, side) = image_split(body);
    // First in the title, so a narrow terminal cuts the camera's name, not this.
    let held = if app.live.frozen {
        " · FROZEN (f: live, n: next)"
    } else {
        ""
    };
    let title = match (&app.live.camera, &app.live.status) {
        // The camera's own rate, its dropped frames and the newest frame's age.
        (Some(c), Some(st)) if st.lost.is_none() => format!(" Live{held} · {c} · {} ", st.line()),
        (Some(c), _) => format!(" Live{held} · {c} · {:.1} fps ", app.live.fps),
        (None, _) => format!(" Live{held} "),
    };
    let block = Block::bordered().title(title);
    let inner = block.inner(img_area);
    f.render_widget(block, img_area);
    // A lost camera says so at once, over whatever frame was last seen.
    let lost = app.live.status.as_ref().and_then(|s| s.lost.clone());
    let det = app.shown_detection();
    match &app.live.picture {
        None => placeholder(
            f,
            inner,
            if app.live.camera.is_some() {
                "waiting for the first frame…"
            } else {
                "no camera: start needle tui with --camera"
            },
        ),
        Some(pic) => {
            let pts: Vec<(f64, f64)> = det
                .map(|d| {
                    d.instances
                        .iter()
                        .map(|i| (i.x as f64, i.y as f64))
                        .collect()
                })
                .unwrap_or_default();
            // (A graphics protocol draws over the cells: not under the help or a question.)
            let picker = gfx
                .picker
                .as_ref()
                .filter(|_| !app.help && app.confirm.is_none() && app.alert.is_none());
            if let Some(p) = picker {
                let key = Arc::as_ptr(pic) as usize;
                if gfx.cached.as_ref().map(|c| c.0) != Some(key) {
                    let mut big = (**pic).clone();
                    let arm = (big.width() as i64 / 40).max(3);
                    for (k, &(x, y)) in pts.iter().enumerate() {
                        let c = if k == 0 { BEST } else { OTHER };
                        for o in [-1.0, 0.0, 1.0] {
                            picture::cross(&mut big, x + o, y, arm, c);
                            picture::cross(&mut big, x, y + o, arm, c);
                        }
                    }
                    gfx.cached = Some((
                        key,
                        p.new_resize_protocol(image::DynamicImage::ImageRgb8(big)),
                    ));
                }
                if let Some((_, proto)) = gfx.cached.as_mut() {
                    f.render_stateful_widget(StatefulImage::default(), inner, proto);
                }
            } else if let Some((mut s, sx, sy)) = small(pic, inner) {
                let arm = (s.width() as i64 / 30).max(1);
                for (k, &(x, y)) in pts.iter().enumerate().rev() {
                    let c = if k == 0 { BEST } else { OTHER };
                    picture::cross(&mut s, x * sx, y * sy, arm, c);
                }
                f.render_widget(HalfBlocks(&s), inner);
            }
            if let Some(e) = app.live.error() {
                f.render_widget(
                    Line::from(format!(" {e} "))
                        .fg(Color::Yellow)
                        .bg(Color::Black),
                    Rect::new(inner.x, inner.bottom().saturating_sub(1), inner.width, 1),
                );
            }
        }
    }
    if let Some(l) = lost {
        f.render_widget(
            Line::from(format!(" {l} ")).fg(Color::White).bg(Color::Red),
            Rect::new(inner.x, inner.y, inner.width, 1.min(inner.height)),
        );
    }
    // The side panel: prototypes, then what the model found.
    let np = app.prototypes.len().clamp(1, 6) as u16 + 2;
    let [protos, found] =
        Layout::vertical([Constraint::Length(np), Constraint::Min(3)]).areas(side);
    let shown = det.map(|d| d.class_id);
    let items: Vec<ListItem> = if app.prototypes.is_empty() {
        vec![ListItem::new("none yet: c captures one").fg(Color::DarkGray)]
    } else {
        app.prototypes
            .iter()
            .map(|p| {
                let mark = if Some(p.class_id) == shown {
                    "▶ "
                } else {
                    "  "
                };
                ListItem::new(Line::from(vec![
                    Span::raw(mark),
                    Span::styled("■ ", class_color_term(p.class_id)),
                    Span::raw(fit(&p.class_name, side.width.saturating_sub(6) as usize)),
                ]))
            })
            .collect()
    };
    f.render_widget(
        List::new(items).block(Block::bordered().title(" Prototypes ")),
        protos,
    );
    let seg = app.live.segmentation();
    let mut lines = Vec::new();
    if let Some(s) = seg {
        lines.push(Line::from(vec![
            Span::styled(
                model_label(s.model_id, s.model_id.is_none()),
                Style::new().bold(),
            ),
            Span::raw(format!(" · {:.0} ms", s.elapsed_ms)),
        ]));
    }
    let room = side.width.saturating_sub(2) as usize;
    match det {
        Some(d) if d.instances.is_empty() => lines.push(
            Line::from(format!(
                "{}: not found",
                fit(&d.class_name, room.saturating_sub(11))
            ))
            .fg(Color::DarkGray),
        ),
        Some(d) => {
            let found = format!(": {} found", d.instances.len());
            lines.push(Line::from(format!(
                "{}{found}",
                fit(&d.class_name, room.saturating_sub(found.chars().count()))
            )));
            lines.push(Line::from(" #  pickup (x, y)  score").fg(Color::DarkGray));
            for (k, i) in d.instances.iter().enumerate() {
                let c = if k == 0 { BEST } else { OTHER };
                lines.push(Line::from(vec![
                    Span::styled(format!("{:>2}", k + 1), Color::Rgb(c[0], c[1], c[2])),
                    Span::raw(format!("  ({:>4.0}, {:>4.0})  {:.2}", i.x, i.y, i.score)),
                ]));
            }
        }
        None => {}
    }
    if let Some(d) = det {
        lines.push(
            Line::from(format!(
                "score above {:.2} ([ ] changes it)",
                app.threshold_of(d.class_id)
            ))
            .fg(Color::DarkGray),
        );
    }
    if app.live.stats.frames_dropped > 0 {
        lines.push(
            Line::from(format!(
                "{} frames skipped: they came in while one was being segmented",
                app.live.stats.frames_dropped
            ))
            .fg(Color::DarkGray),
        );
    }
    if app.live.frozen && app.live.held_back > 0 {
        lines.push(
            Line::from(format!(
                "{} newer result{} held back",
                app.live.held_back,
                if app.live.held_back == 1 { "" } else { "s" }
            ))
            .fg(Color::DarkGray),
        );
    }
    f.render_widget(
        Paragraph::new(lines)
            .wrap(Wrap { trim: false })
            .block(Block::bordered().title(" Found ")),
        found,
    );
}
