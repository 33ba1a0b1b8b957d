//! The models screen: the versions, the active one marked, with their metrics.

use ratatui::layout::{Constraint, Layout, Rect};
use ratatui::style::{Color, Modifier, Style, Stylize};
use ratatui::text::{Line, Span};
use ratatui::widgets::{Block, Cell, Paragraph, Row, Table, Wrap};
use ratatui::Frame;

use super::{metric, model_label};
use crate::store::{ModelRow, ModelState};
use crate::tui::app::App;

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

pub(super) fn draw(f: &mut Frame, app: &App, body: Rect) {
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
