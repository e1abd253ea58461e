//! The robot picker screen (Tab): robots to select, and the policy services seen.

use ratatui::layout::{Constraint, Layout, Rect};
use ratatui::style::{Modifier, Style, Stylize};
use ratatui::text::Line;
use ratatui::widgets::{Paragraph, Row, Table};
use ratatui::Frame;

use super::widgets::{mode_span, titled, untrained_span};
use crate::tui::app::App;

pub(super) fn draw(frame: &mut Frame, area: Rect, app: &App) {
    let [robots_area, policies_area] =
        Layout::vertical([Constraint::Percentage(60), Constraint::Percentage(40)]).areas(area);
    let names = app.robot_names();
    let rows = names.iter().enumerate().map(|(i, name)| {
        let view = &app.robots[name];
        let marker = if Some(name) == app.selected.as_ref() {
            "* "
        } else {
            "  "
        };
        let (mode, hz, body) = match &view.status {
            Some(s) => (
                mode_span(Some(s)).content.trim().to_string(),
                format!("{:.1} Hz", s.loop_hz),
                s.embodiment.clone(),
            ),
            None => ("-".into(), "-".into(), "-".into()),
        };
        let row = Row::new(vec![
            format!("{marker}{name}"),
            if view.alive { "alive" } else { "gone" }.to_string(),
            mode,
            hz,
            body,
        ]);
        if i == app.picker {
            row.style(Style::new().add_modifier(Modifier::REVERSED))
        } else {
            row
        }
    });
    let robots = Table::new(
        rows,
        [
            Constraint::Length(20),
            Constraint::Length(7),
            Constraint::Length(16),
            Constraint::Length(10),
            Constraint::Min(0),
        ],
    )
    .header(Row::new(vec!["robot", "", "mode", "loop", "embodiment"]).dark_gray())
    .block(titled(vec![
        " Robots: Up/Down, Enter selects, Tab back ".bold()
    ]));
    frame.render_widget(robots, robots_area);
    let lines: Vec<Line> = app
        .policies
        .iter()
        .map(|(name, view)| {
            let mut spans = vec![
                if view.alive {
                    "● ".green()
                } else {
                    "○ ".red()
                },
                name.clone().bold(),
            ];
            if let Some(s) = &view.status {
                spans.push(format!("  {} on {} {}  ", s.model_id, s.device, s.dtype).into());
                spans.push(if s.trained {
                    "trained".green()
                } else {
                    untrained_span()
                });
            }
            Line::from(spans)
        })
        .collect();
    frame.render_widget(
        Paragraph::new(lines).block(titled(vec![" Policy services ".bold()])),
        policies_area,
    );
}
