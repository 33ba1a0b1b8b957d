//! The labels screen: the frame with its circles, the queue and the editor's state.

use ratatui::layout::Rect;
use ratatui::style::{Color, Modifier, Style, Stylize};
use ratatui::text::{Line, Span};
use ratatui::widgets::{Block, Paragraph};
use ratatui::Frame;

use super::{placeholder, small};
use crate::data::draw::store_class_color;
use crate::store::LabelState;
use crate::tui::app::App;
use crate::tui::layout::image_split;
use crate::tui::picture::{self, class_color_term, HalfBlocks};

fn state_style(s: LabelState) -> Style {
    match s {
        LabelState::Confirmed => Style::new().fg(Color::Green),
        LabelState::Draft => Style::new().fg(Color::Yellow),
        LabelState::None => Style::new().fg(Color::DarkGray),
    }
}

pub(super) fn draw(f: &mut Frame, app: &App, body: Rect) {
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
