//! The capture screen: the frozen frame, the box and the name being typed.

use ratatui::layout::Rect;
use ratatui::style::{Color, Style, Stylize};
use ratatui::text::{Line, Span};
use ratatui::widgets::{Block, Paragraph, Wrap};
use ratatui::Frame;

use super::{placeholder, small};
use crate::tui::app::{App, BoxMode};
use crate::tui::layout::image_split;
use crate::tui::picture::{self, HalfBlocks};

pub(super) fn draw(f: &mut Frame, app: &App, body: Rect) {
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
