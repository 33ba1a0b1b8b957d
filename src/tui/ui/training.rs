//! The training screen: the run's gauge, its loss sparklines and the gate's outcome.

use ratatui::layout::{Constraint, Layout, Rect};
use ratatui::style::{Color, Style, Stylize};
use ratatui::text::{Line, Span};
use ratatui::widgets::{Block, Cell, Gauge, Paragraph, Row, Sparkline, Table};
use ratatui::Frame;

use super::metric;
use crate::tui::app::App;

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

pub(super) fn draw(f: &mut Frame, app: &App, body: Rect) {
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
