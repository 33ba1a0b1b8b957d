//! Drawing: every screen from the [`App`] it is given, which it only reads. The one thing it
//! keeps is [`Graphics`], a cache of the encoded live picture for sixel/kitty terminals
//! (a rendering detail, not app state).
//!
//! The frame is a top bar (screens, training progress), the screen's body, a status line
//! (messages, the web page's address, camera, fps, model) and a help bar with the keys of the
//! current screen. Everything fits 80x24 and grows with the terminal.
//!
//! Here: the frame around a screen and what the screens share; each screen's body in its
//! module.

mod capture;
mod labels;
mod live;
mod models;
mod training;

use image::RgbImage;
use ratatui::layout::{Constraint, Layout, Rect};
use ratatui::style::{Color, Style, Stylize};
use ratatui::text::{Line, Span};
use ratatui::widgets::{Block, Clear, Paragraph, Wrap};
use ratatui::Frame;
use ratatui_image::picker::{Picker, ProtocolType};
use ratatui_image::protocol::StatefulProtocol;

use super::app::{keys, App, Level, Screen, GLOBAL_KEYS};
use super::picture::{self};
use crate::store::ModelRow;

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
        Screen::Live => live::draw(f, app, body, gfx),
        Screen::Capture => capture::draw(f, app, body),
        Screen::Labels => labels::draw(f, app, body),
        Screen::Training => training::draw(f, app, body),
        Screen::Models => models::draw(f, app, body),
    }
    draw_status(f, app, status);
    draw_help_bar(f, app, help);
    if app.help {
        draw_help(f, app);
    }
    if let Some(a) = &app.alert {
        draw_alert(f, a);
    }
    if let Some(c) = &app.confirm {
        draw_confirm(f, &c.question());
    }
}

fn draw_alert(f: &mut Frame, text: &str) {
    let area = centered(f.area(), 64, 8);
    f.render_widget(Clear, area);
    f.render_widget(
        Paragraph::new(vec![
            Line::from(text.to_string()),
            Line::from(""),
            Line::from(key_spans(&[("Enter", "dismiss"), ("Esc", "dismiss")])),
        ])
        .wrap(Wrap { trim: true })
        .block(
            Block::bordered()
                .title(" Failed ")
                .border_style(Style::new().fg(Color::Red).bold()),
        ),
        area,
    );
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
    // A store outage outranks the tabs: the operator must see that saves are refused.
    if let Some(line) = &app.store_line {
        let text = fit(&format!(" {line} "), area.width as usize);
        f.render_widget(
            Line::from(Span::styled(
                text,
                Style::new().bold().fg(Color::White).bg(Color::Red),
            )),
            area,
        );
        return;
    }
    let [l, r] = Layout::horizontal([
        Constraint::Min(0),
        Constraint::Length(right.chars().count() as u16),
    ])
    .areas(area);
    f.render_widget(Line::from(spans), l);
    f.render_widget(Line::from(right).fg(Color::Yellow).right_aligned(), r);
}

/// `s` in at most `n` characters: cut with a visible `…` when it is longer, so a cut name
/// never passes for a whole one ("quad_wash…", not "quad_washe").
fn fit(s: &str, n: usize) -> String {
    if s.chars().count() <= n {
        return s.to_string();
    }
    if n == 0 {
        return String::new();
    }
    let mut out: String = s.chars().take(n - 1).collect();
    out.push('…');
    out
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

const BEST: [u8; 3] = [255, 255, 0];
const OTHER: [u8; 3] = [0, 255, 255];
