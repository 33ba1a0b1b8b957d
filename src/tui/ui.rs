//! Drawing: every screen from the [`App`] it is given, which it only reads. The one thing it
//! keeps is [`Graphics`], a cache of the encoded live picture for sixel/kitty terminals
//! (a rendering detail, not app state).
//!
//! The frame is a top bar (screens, training progress), the screen's body, a status line
//! (messages, the web page's address, camera, fps, model) and a help bar with the keys of the
//! current screen. Everything fits 80x24 and grows with the terminal.

use std::sync::Arc;

use image::RgbImage;
use ratatui::layout::{Constraint, Layout, Rect};
use ratatui::style::{Color, Modifier, Style, Stylize};
use ratatui::text::{Line, Span};
use ratatui::widgets::{
    Block, Cell, Clear, Gauge, List, ListItem, Paragraph, Row, Sparkline, Table, Wrap,
};
use ratatui::Frame;
use ratatui_image::picker::{Picker, ProtocolType};
use ratatui_image::protocol::StatefulProtocol;
use ratatui_image::StatefulImage;

use super::app::{keys, App, BoxMode, Level, Screen, GLOBAL_KEYS};
use super::layout::image_split;
use super::picture::{self, class_color_term, HalfBlocks};
use crate::data::draw::store_class_color;
use crate::store::{LabelState, ModelRow, ModelState};

/// How the live picture reaches the terminal: half blocks (anywhere), or a graphics
/// protocol (sixel, kitty, iTerm2) that `Picker::from_query_stdio` found.
pub struct Graphics {
    picker: Option<Picker>,
    cached: Option<(usize, StatefulProtocol)>,
}

impl Graphics {
    /// Half blocks only (tests, `--graphics halfblocks`, terminals that answer no query).
    pub fn halfblocks() -> Self {
        Self {
            picker: None,
            cached: None,
        }
    }

    /// A graphics protocol when the picker found one, else half blocks.
    pub fn from_picker(p: Picker) -> Self {
        let picker = (p.protocol_type() != ProtocolType::Halfblocks).then_some(p);
        Self {
            picker,
            cached: None,
        }
    }

    pub fn name(&self) -> &'static str {
        match self.picker.as_ref().map(|p| p.protocol_type()) {
            Some(ProtocolType::Sixel) => "sixel",
            Some(ProtocolType::Kitty) => "kitty",
            Some(ProtocolType::Iterm2) => "iterm2",
            _ => "half blocks",
        }
    }
}

pub fn draw(f: &mut Frame, app: &App, gfx: &mut Graphics) {
    let [top, body, status, help] = Layout::vertical([
        Constraint::Length(1),
        Constraint::Min(0),
        Constraint::Length(1),
        Constraint::Length(1),
    ])
    .areas(f.area());
    draw_top(f, app, top);
    match app.screen {
        Screen::Live => draw_live(f, app, body, gfx),
        Screen::Capture => draw_capture(f, app, body),
        Screen::Labels => draw_labels(f, app, body),
        Screen::Training => draw_training(f, app, body),
        Screen::Models => draw_models(f, app, body),
    }
    draw_status(f, app, status);
    draw_help_bar(f, app, help);
    if app.help {
        draw_help(f, app);
    }
    if let Some(c) = &app.confirm {
        draw_confirm(f, &c.question());
    }
}

fn key_style() -> Style {
    Style::new().fg(Color::Black).bg(Color::Cyan)
}

fn draw_top(f: &mut Frame, app: &App, area: Rect) {
    let mut spans = vec![Span::styled(
        " needle ",
        Style::new().bold().fg(Color::Black).bg(Color::Yellow),
    )];
    for s in Screen::ALL {
        let text = format!(" {} {} ", s.key(), s.title());
        spans.push(if s == app.screen {
            Span::styled(text, Style::new().bold().reversed())
        } else {
            Span::raw(text)
        });
    }
    let t = &app.training;
    let right = if t.running {
        let pct = if t.total > 0 {
            t.iteration as f64 / t.total as f64 * 100.0
        } else {
            0.0
        };
        format!("training {pct:.0}% ")
    } else {
        String::new()
    };
    let [l, r] = Layout::horizontal([
        Constraint::Min(0),
        Constraint::Length(right.chars().count() as u16),
    ])
    .areas(area);
    f.render_widget(Line::from(spans), l);
    f.render_widget(Line::from(right).fg(Color::Yellow).right_aligned(), r);
}

fn model_label(id: Option<i64>, bundled: bool) -> String {
    match id {
        Some(id) => format!("model {id}"),
        None if bundled => "bundled model".into(),
        None => "no model".into(),
    }
}

fn draw_status(f: &mut Frame, app: &App, area: Rect) {
    let msg = app
        .status
        .as_ref()
        .map(|(_, m)| m.chars().count() as u16 + 2)
        .unwrap_or(0);
    let model = model_label(app.models.active, app.models.bundled);
    // The web page's address always shows; the model gives way to a long message.
    let right = match &app.web_url {
        Some(u) if msg + (u.len() + model.len() + 10) as u16 > area.width => format!(" web {u} "),
        Some(u) => format!(" web {u} │ {model} "),
        None => format!(" {model} "),
    };
    let rw = (right.chars().count() as u16).min(area.width);
    let [l, r] = Layout::horizontal([Constraint::Min(0), Constraint::Length(rw)]).areas(area);
    if let Some((level, msg)) = &app.status {
        let style = match level {
            Level::Info => Style::new().fg(Color::Green),
            Level::Warn => Style::new().fg(Color::Yellow),
            Level::Error => Style::new().fg(Color::White).bg(Color::Red),
        };
        f.render_widget(Line::from(Span::styled(format!(" {msg}"), style)), l);
    }
    f.render_widget(
        Line::from(right).style(Style::new().fg(Color::Black).bg(Color::Gray)),
        r,
    );
}

fn key_spans(list: &[(&str, &str)]) -> Vec<Span<'static>> {
    let mut spans = Vec::new();
    for (k, what) in list {
        spans.push(Span::styled(format!(" {k} "), key_style()));
        spans.push(Span::raw(format!(" {what} ")));
    }
    spans
}

fn key_width(k: &str, what: &str) -> u16 {
    (k.chars().count() + what.chars().count() + 4) as u16
}

fn draw_help_bar(f: &mut Frame, app: &App, area: Rect) {
    let mut list: Vec<(&str, &str)> = Vec::new();
    let mut tail: Vec<(&str, &str)> = Vec::new();
    if app.confirm.is_some() {
        list.extend([("y", "yes"), ("n", "no")]);
    } else if app.capture.as_ref().is_some_and(|c| c.naming.is_some())
        && app.screen == Screen::Capture
    {
        list.extend([("Enter", "confirm name"), ("Esc", "back to the box")]);
    } else {
        list.extend_from_slice(keys(app.screen));
        tail.extend([("?", "all keys"), ("q", "quit")]);
    }
    // As many of the screen's keys as fit, then always the way to see them all.
    let room = area
        .width
        .saturating_sub(tail.iter().map(|(k, w)| key_width(k, w)).sum());
    let mut used = 0;
    let mut shown = Vec::new();
    for (k, w) in list {
        let kw = key_width(k, w);
        if used + kw > room {
            break;
        }
        used += kw;
        shown.push((k, w));
    }
    shown.extend(tail);
    f.render_widget(Line::from(key_spans(&shown)), area);
}

fn draw_help(f: &mut Frame, app: &App) {
    let area = centered(f.area(), 76, 20);
    f.render_widget(Clear, area);
    let mut lines = Vec::new();
    for s in Screen::ALL {
        let mut spans = vec![Span::styled(
            format!("{} {:<9}", s.key(), s.title()),
            Style::new().bold(),
        )];
        spans.extend(key_spans(keys(s)));
        lines.push(Line::from(spans));
    }
    let mut g = vec![Span::styled("Anywhere   ", Style::new().bold())];
    g.extend(key_spans(GLOBAL_KEYS));
    g.extend(key_spans(&[("Ctrl-C", "quit now")]));
    lines.push(Line::from(g));
    lines.push(Line::from(""));
    lines.push(Line::from(format!(
        "Mouse: click a circle on the labels screen to select it. Graphics: {}.",
        app.graphics
    )));
    lines.push(Line::from("Press ? or Esc to close."));
    f.render_widget(
        Paragraph::new(lines)
            .wrap(Wrap { trim: false })
            .block(Block::bordered().title(" Keys ").border_style(Color::Cyan)),
        area,
    );
}

fn draw_confirm(f: &mut Frame, question: &str) {
    let area = centered(f.area(), 60, 6);
    f.render_widget(Clear, area);
    f.render_widget(
        Paragraph::new(vec![
            Line::from(question.to_string()),
            Line::from(""),
            Line::from(key_spans(&[("y", "yes"), ("n", "no")])),
        ])
        .wrap(Wrap { trim: true })
        .block(
            Block::bordered()
                .title(" Confirm ")
                .border_style(Color::Yellow),
        ),
        area,
    );
}

fn centered(area: Rect, w: u16, h: u16) -> Rect {
    let w = w.min(area.width);
    let h = h.min(area.height);
    Rect::new(
        area.x + (area.width - w) / 2,
        area.y + (area.height - h) / 2,
        w,
        h,
    )
}

/// The picture at half-block size for `inner`, and its scale from frame pixels.
fn small(img: &RgbImage, inner: Rect) -> Option<(RgbImage, f64, f64)> {
    let (fw, fh) = img.dimensions();
    let (pw, ph) = picture::fit(inner.width, inner.height, fw, fh);
    if pw == 0 || ph == 0 {
        return None;
    }
    Some((
        picture::scaled(img, pw, ph),
        pw as f64 / fw as f64,
        ph as f64 / fh as f64,
    ))
}

fn placeholder(f: &mut Frame, inner: Rect, text: &str) {
    let y = inner.y + inner.height / 2;
    f.render_widget(
        Paragraph::new(text.to_string())
            .centered()
            .wrap(Wrap { trim: true })
            .fg(Color::DarkGray),
        Rect::new(
            inner.x,
            y.min(inner.bottom().saturating_sub(1)),
            inner.width,
            2.min(inner.height),
        ),
    );
}

const BEST: [u8; 3] = [255, 255, 0];
const OTHER: [u8; 3] = [0, 255, 255];

fn draw_live(f: &mut Frame, app: &App, body: Rect, gfx: &mut Graphics) {
    let (img_area, side) = image_split(body);
    let title = match (&app.live.camera, &app.live.status) {
        // The camera's own rate, its dropped frames and the newest frame's age.
        (Some(c), Some(st)) if st.lost.is_none() => format!(" Live · {c} · {} ", st.line()),
        (Some(c), _) => format!(" Live · {c} · {:.1} fps ", app.live.fps),
        (None, _) => " Live ".into(),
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
                .filter(|_| !app.help && app.confirm.is_none());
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
                    Span::raw(p.class_name.clone()),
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
    match det {
        Some(d) if d.instances.is_empty() => {
            lines.push(Line::from(format!("{}: not found", d.class_name)).fg(Color::DarkGray))
        }
        Some(d) => {
            lines.push(Line::from(format!(
                "{}: {} found",
                d.class_name,
                d.instances.len()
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
    if app.live.stats.frames_dropped > 0 {
        lines.push(
            Line::from(format!("{} frames skipped", app.live.stats.frames_dropped))
                .fg(Color::DarkGray),
        );
    }
    f.render_widget(
        Paragraph::new(lines).block(Block::bordered().title(" Found ")),
        found,
    );
}

fn draw_capture(f: &mut Frame, app: &App, body: Rect) {
    let (img_area, side) = image_split(body);
    let block = Block::bordered().title(" Capture · frozen frame ");
    let inner = block.inner(img_area);
    f.render_widget(block, img_area);
    let Some(c) = &app.capture else {
        placeholder(f, inner, "no frame frozen: c on the live screen");
        return;
    };
    let color = match (&c.naming, c.mode) {
        (Some(_), _) => [0, 255, 255],
        (None, BoxMode::Move) => [255, 255, 0],
        (None, BoxMode::Size) => [255, 0, 255],
    };
    if let Some((mut s, sx, sy)) = small(&c.frame.rgb, inner) {
        let b = c.crop;
        picture::rect(
            &mut s,
            (b.x as f64 * sx).round() as i64,
            (b.y as f64 * sy).round() as i64,
            (b.width as f64 * sx).round().max(1.0) as i64,
            (b.height as f64 * sy).round().max(1.0) as i64,
            color,
        );
        f.render_widget(HalfBlocks(&s), inner);
    }
    let mode = match c.mode {
        BoxMode::Move => "move",
        BoxMode::Size => "size",
    };
    let mut lines = vec![
        Line::from(format!(
            "box {}x{} at ({}, {})",
            c.crop.width, c.crop.height, c.crop.x, c.crop.y
        )),
        Line::from(vec![
            Span::raw("arrows: "),
            Span::styled(mode, Style::new().bold()),
        ]),
        Line::from(""),
    ];
    match &c.naming {
        None => lines.push(Line::from("Enter: name the part")),
        Some(name) => {
            lines.push(Line::from("class name:"));
            lines.push(Line::from(vec![Span::styled(
                format!("{name}▏"),
                Style::new().bold().fg(Color::Cyan),
            )]));
            lines.push(Line::from(""));
            let known: Vec<&str> = app
                .classes
                .iter()
                .map(|c| c.name.as_str())
                .take(12)
                .collect();
            if !known.is_empty() {
                lines.push(Line::from("known:").fg(Color::DarkGray));
                lines.push(Line::from(known.join(", ")).fg(Color::DarkGray));
            }
        }
    }
    if c.busy {
        lines.push(Line::from("saving…").fg(Color::Yellow));
    }
    f.render_widget(
        Paragraph::new(lines)
            .wrap(Wrap { trim: true })
            .block(Block::bordered().title(" New prototype ")),
        side,
    );
}

fn state_style(s: LabelState) -> Style {
    match s {
        LabelState::Confirmed => Style::new().fg(Color::Green),
        LabelState::Draft => Style::new().fg(Color::Yellow),
        LabelState::None => Style::new().fg(Color::DarkGray),
    }
}

fn draw_labels(f: &mut Frame, app: &App, body: Rect) {
    let (img_area, side) = image_split(body);
    let l = &app.labels;
    let title = match (&l.current, l.queue.len()) {
        (Some(e), n) => format!(" Labels · frame {}/{n} · image {} ", l.pos + 1, e.image_id),
        (None, _) => " Labels ".into(),
    };
    let block = Block::bordered().title(title);
    let inner = block.inner(img_area);
    f.render_widget(block, img_area);
    let Some(e) = &l.current else {
        let text = if l.loading.is_some() || !l.loaded {
            "loading…"
        } else {
            "no kept frames yet: keep some on the live screen (k)"
        };
        placeholder(f, inner, text);
        f.render_widget(Block::bordered().title(" Circles "), side);
        return;
    };
    if let Some((mut s, sx, sy)) = small(&e.frame.rgb, inner) {
        for (i, c) in e.circles.iter().enumerate() {
            if Some(i) != e.selected {
                picture::ring(
                    &mut s,
                    c.x * sx,
                    c.y * sy,
                    (c.radius * sx).max(1.0),
                    store_class_color(c.class_id),
                );
            }
        }
        if let Some(c) = e.selected.and_then(|i| e.circles.get(i)) {
            let (x, y, r) = (c.x * sx, c.y * sy, (c.radius * sx).max(1.0));
            picture::ring(&mut s, x, y, r, [255, 255, 255]);
            picture::ring(&mut s, x, y, r + 1.0, store_class_color(c.class_id));
            picture::cross(&mut s, x, y, 1, [255, 255, 255]);
        }
        f.render_widget(HalfBlocks(&s), inner);
    }
    let mut lines = vec![Line::from(vec![
        Span::styled(e.state.as_str(), state_style(e.state)),
        Span::raw(format!(" · v{}", e.base_version)),
        Span::raw(match e.confidence {
            Some(c) => format!(" · conf {c:.2}"),
            None => String::new(),
        }),
        Span::raw(if e.dirty { " · edited" } else { "" }),
    ])];
    if let Some(m) = e.draft_model_id {
        lines.push(Line::from(format!("draft by model {m}")).fg(Color::DarkGray));
    }
    if let Some(v) = e.changed_elsewhere {
        lines.push(
            Line::from(format!("changed elsewhere: v{v}"))
                .style(Style::new().fg(Color::White).bg(Color::Red)),
        );
        lines.push(Line::from("r: load theirs, u: yours back").fg(Color::Yellow));
    }
    if e.circles.is_empty() {
        lines.push(Line::from("no circles: a adds one").fg(Color::DarkGray));
    }
    for (i, c) in e.circles.iter().enumerate() {
        let sel = Some(i) == e.selected;
        let name = app.class_name(c.class_id);
        let line = Line::from(vec![
            Span::raw(if sel { "▶" } else { " " }),
            Span::styled("● ", class_color_term(c.class_id)),
            Span::raw(format!(
                "{:<10.10} ({:>3.0},{:>3.0}) r{:.0}",
                name, c.x, c.y, c.radius
            )),
        ]);
        lines.push(if sel {
            line.add_modifier(Modifier::BOLD | Modifier::REVERSED)
        } else {
            line
        });
    }
    if e.saving {
        lines.push(Line::from("saving…").fg(Color::Yellow));
    }
    f.render_widget(
        Paragraph::new(lines).block(Block::bordered().title(" Circles ")),
        side,
    );
}

fn fmt_eta(s: f32) -> String {
    if !s.is_finite() || s <= 0.0 {
        return "–".into();
    }
    let s = s.round() as u64;
    if s >= 3600 {
        format!("{}h{:02}m", s / 3600, (s % 3600) / 60)
    } else {
        format!("{}m{:02}s", s / 60, s % 60)
    }
}

fn draw_training(f: &mut Frame, app: &App, body: Rect) {
    let t = &app.training;
    let [info, gauge, sparks, outcome] = Layout::vertical([
        Constraint::Length(2),
        Constraint::Length(3),
        Constraint::Length(8),
        Constraint::Min(4),
    ])
    .areas(body);
    let state = if t.running {
        format!("run {} training", t.run_id.unwrap_or_default())
    } else if t.starting {
        "starting…".into()
    } else {
        "idle".into()
    };
    f.render_widget(
        Paragraph::new(vec![
            Line::from(vec![
                Span::styled(format!(" {state}"), Style::new().bold()),
                Span::raw(format!(" · next run: {} iterations (+/-)", t.iterations)),
            ]),
            Line::from(format!(" {}", t.last)).fg(Color::DarkGray),
        ]),
        info,
    );
    let ratio = if t.total > 0 {
        (t.iteration as f64 / t.total as f64).clamp(0.0, 1.0)
    } else {
        0.0
    };
    f.render_widget(
        Gauge::default()
            .block(Block::bordered().title(" Progress "))
            .gauge_style(Style::new().fg(Color::Green).bg(Color::DarkGray))
            .ratio(ratio)
            .label(format!(
                "iteration {}/{} · {:.1} it/s · ETA {}",
                t.iteration,
                t.total,
                t.per_second,
                fmt_eta(t.eta_seconds)
            )),
        gauge,
    );
    let [r1, r2] = Layout::vertical([Constraint::Length(4), Constraint::Length(4)]).areas(sparks);
    let cells = {
        let [a, b] =
            Layout::horizontal([Constraint::Ratio(1, 2), Constraint::Ratio(1, 2)]).areas(r1);
        let [c, d] =
            Layout::horizontal([Constraint::Ratio(1, 2), Constraint::Ratio(1, 2)]).areas(r2);
        [a, b, c, d]
    };
    for (k, area) in cells.into_iter().enumerate() {
        let hist = &t.losses[k];
        let last = t.last_losses[k]
            .map(|v| format!("{v:.3}"))
            .unwrap_or_else(|| "–".into());
        // The method names its loss slots in the run's first event; a slot it leaves unnamed
        // (or a run started before that event was seen) is numbered.
        let name = match t.loss_names[k].as_str() {
            "" => format!("loss {}", k + 1),
            n => n.to_string(),
        };
        let title = format!(" {name} {last} ");
        let block = Block::bordered().title(title);
        let w = block.inner(area).width as usize;
        let start = hist.len().saturating_sub(w);
        let vals: Vec<f32> = hist.iter().skip(start).copied().collect();
        let (lo, hi) = vals
            .iter()
            .fold((f32::MAX, f32::MIN), |(a, b), &v| (a.min(v), b.max(v)));
        let data: Vec<u64> = vals
            .iter()
            .map(|&v| {
                if hi > lo {
                    (1.0 + (v - lo) / (hi - lo) * 99.0) as u64
                } else {
                    50
                }
            })
            .collect();
        f.render_widget(
            Sparkline::default()
                .block(block)
                .data(&data)
                .max(100)
                .style(crate::tui::picture::class_color_term(k as i64 + 1)),
            area,
        );
    }
    // The outcome: the gate's decision, the candidate and the active model side by side.
    let mut lines = Vec::new();
    match &t.outcome {
        None => lines.push(Line::from(" no run finished in this session yet").fg(Color::DarkGray)),
        Some(o) => {
            let verdict = match o.promoted {
                Some(true) => Span::styled(
                    " PROMOTED ",
                    Style::new().bold().fg(Color::Black).bg(Color::Green),
                ),
                Some(false) => Span::styled(
                    " REJECTED ",
                    Style::new().bold().fg(Color::White).bg(Color::Red),
                ),
                None => Span::styled(" judging… ", Style::new().fg(Color::Yellow)),
            };
            lines.push(Line::from(vec![
                verdict,
                Span::raw(format!(
                    " model {}",
                    o.model_id.map_or("?".into(), |i| i.to_string())
                )),
                Span::raw(format!(" · {}", o.reason)),
            ]));
            let cand = o
                .model_id
                .and_then(|id| app.models.rows.iter().find(|m| m.id == id));
            let prev_id = o
                .previous
                .or(app.models.active.filter(|a| Some(*a) != o.model_id));
            let prev = prev_id.and_then(|id| app.models.rows.iter().find(|m| m.id == id));
            let fmt = |v: Option<f64>| v.map_or("–".to_string(), |v| format!("{v:.4}"));
            let judged = |m: &Option<serde_json::Value>, k: &str| {
                fmt(m.as_ref().and_then(|m| m.get(k)).and_then(|v| v.as_f64()))
            };
            let mut rows = vec![Row::new(vec![
                Cell::from("accuracy"),
                Cell::from(fmt(o.candidate_score)),
                Cell::from(fmt(o.active_score)),
            ])];
            for (label, key) in [
                ("baseline (no needle)", "baseline_accuracy"),
                ("switch test", "switch"),
                ("soft IoU", "iou"),
                ("pickup success", "pickup_success"),
            ] {
                rows.push(Row::new(vec![
                    Cell::from(label),
                    Cell::from(judged(&o.candidate_metrics, key)),
                    Cell::from(judged(&o.active_metrics, key)),
                ]));
            }
            rows.extend([
                Row::new(vec![
                    Cell::from("iterations"),
                    Cell::from(cand.map_or("–".into(), |m| metric(m, "iterations"))),
                    Cell::from(prev.map_or("–".into(), |m| metric(m, "iterations"))),
                ]),
                Row::new(vec![
                    Cell::from("final losses"),
                    Cell::from(cand.map_or("–".into(), |m| metric(m, "final_losses"))),
                    Cell::from(prev.map_or("–".into(), |m| metric(m, "final_losses"))),
                ]),
            ]);
            let header = Row::new(vec![
                Cell::from(""),
                Cell::from(format!(
                    "candidate {}",
                    o.model_id.map_or("?".into(), |i| i.to_string())
                )),
                Cell::from(match prev_id {
                    Some(id) => format!("previous {id}"),
                    None => "active".into(),
                }),
            ])
            .style(Style::new().bold());
            let [l1, tbl] = Layout::vertical([Constraint::Length(1), Constraint::Min(0)])
                .areas(Block::bordered().inner(outcome));
            f.render_widget(Block::bordered().title(" Outcome "), outcome);
            f.render_widget(Paragraph::new(lines), l1);
            f.render_widget(
                Table::new(
                    rows,
                    [
                        Constraint::Length(21),
                        Constraint::Fill(1),
                        Constraint::Fill(1),
                    ],
                )
                .header(header),
                tbl,
            );
            return;
        }
    }
    f.render_widget(
        Paragraph::new(lines).block(Block::bordered().title(" Outcome ")),
        outcome,
    );
}

/// One metric of a model's metrics JSON, short.
fn metric(m: &ModelRow, key: &str) -> String {
    match m.metrics.get(key) {
        None | Some(serde_json::Value::Null) => "–".into(),
        Some(serde_json::Value::Number(n)) => match n.as_f64() {
            Some(v) if v.fract() == 0.0 => format!("{v:.0}"),
            Some(v) => format!("{v:.4}"),
            None => n.to_string(),
        },
        Some(serde_json::Value::Array(a)) => a
            .iter()
            .map(|v| v.as_f64().map_or("–".into(), |v| format!("{v:.3}")))
            .collect::<Vec<_>>()
            .join(" "),
        Some(v) => v.to_string(),
    }
}

/// A short summary of the metrics: the numbers at the top level.
fn metrics_summary(m: &ModelRow) -> String {
    let Some(obj) = m.metrics.as_object() else {
        return String::new();
    };
    let mut parts = Vec::new();
    for (k, v) in obj {
        if k == "iterations" || k == "train_seconds" {
            continue;
        }
        if v.is_number() || v.is_array() {
            parts.push(format!("{k} {}", metric(m, k)));
        }
    }
    parts.join(" · ")
}

fn state_color(s: ModelState) -> Color {
    match s {
        ModelState::Active => Color::Green,
        ModelState::Candidate => Color::Yellow,
        ModelState::Retired => Color::Gray,
        ModelState::Rejected => Color::Red,
    }
}

fn draw_models(f: &mut Frame, app: &App, body: Rect) {
    let m = &app.models;
    let [list, detail] = Layout::vertical([Constraint::Min(4), Constraint::Length(6)]).areas(body);
    let header = Row::new(vec!["", "id", "state", "iter", "metrics"]).style(Style::new().bold());
    let rows: Vec<Row> = m
        .rows
        .iter()
        .enumerate()
        .map(|(i, r)| {
            let active = Some(r.id) == m.active;
            let row = Row::new(vec![
                Cell::from(if active { "●" } else { " " }).fg(Color::Green),
                Cell::from(r.id.to_string()),
                Cell::from(r.state.as_str()).fg(state_color(r.state)),
                Cell::from(metric(r, "iterations")),
                Cell::from(metrics_summary(r)),
            ]);
            if i == m.selected {
                row.add_modifier(Modifier::REVERSED)
            } else {
                row
            }
        })
        .collect();
    let title = format!(" Models · active: {} ", model_label(m.active, m.bundled));
    if m.rows.is_empty() {
        f.render_widget(
            Paragraph::new(if m.loaded {
                "no trained models in this workspace yet: start one on the training screen (4, t)"
            } else {
                "loading…"
            })
            .fg(Color::DarkGray)
            .wrap(Wrap { trim: true })
            .block(Block::bordered().title(title)),
            list,
        );
    } else {
        f.render_widget(
            Table::new(
                rows,
                [
                    Constraint::Length(1),
                    Constraint::Length(4),
                    Constraint::Length(9),
                    Constraint::Length(6),
                    Constraint::Fill(1),
                ],
            )
            .header(header)
            .block(Block::bordered().title(title)),
            list,
        );
    }
    let mut lines = Vec::new();
    if let Some(r) = m.rows.get(m.selected) {
        lines.push(Line::from(vec![
            Span::styled(format!("model {}", r.id), Style::new().bold()),
            Span::raw(format!(
                " · {} · run {}",
                r.state,
                r.training_run_id.map_or("–".into(), |i| i.to_string())
            )),
        ]));
        lines.push(Line::from(format!("file {}", r.file)).fg(Color::DarkGray));
        if let Some(reason) = &r.reason {
            lines.push(Line::from(reason.clone()));
        }
        let hint = match r.state {
            _ if Some(r.id) == m.active => "this model serves now",
            ModelState::Candidate => "p promotes it",
            ModelState::Retired => "p promotes it again, b rolls back to it",
            ModelState::Rejected => "rejected by the gate",
            ModelState::Active => "",
        };
        lines.push(Line::from(hint).fg(Color::Cyan));
    }
    f.render_widget(
        Paragraph::new(lines)
            .wrap(Wrap { trim: true })
            .block(Block::bordered().title(" Selected ")),
        detail,
    );
}
