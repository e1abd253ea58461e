//! The top line: robot, mode, active policy (loudly when untrained), Foxglove view.

use ratatui::layout::Rect;
use ratatui::style::Stylize;
use ratatui::text::Line;
use ratatui::widgets::Paragraph;
use ratatui::Frame;

use super::widgets::{mode_span, trained_span, untrained_span};
use crate::tui::app::App;

pub(super) fn draw(frame: &mut Frame, area: Rect, app: &App) {
    let mut spans = vec![" RDT console ".bold().reversed(), " ".into()];
    match app.robot() {
        Some((name, view)) => {
            let dot = if view.alive {
                "●".green()
            } else {
                "○".red()
            };
            spans.extend([
                "robot ".into(),
                name.to_string().bold(),
                " ".into(),
                dot,
                " ".into(),
            ]);
            spans.push(mode_span(view.status.as_ref()));
        }
        None => spans.push("no robot selected (Tab)".yellow()),
    }
    if let Some((name, view)) = app.active_policy() {
        spans.push(format!("  policy {name} ").into());
        match &view.status {
            Some(s) if !s.trained => spans.push(untrained_span()),
            Some(s) => spans.extend([trained_span(), format!(" {}", s.model_id).green()]),
            None => spans.push("(no status)".dark_gray()),
        }
    }
    if let Some(fox) = &app.foxglove {
        spans.push(format!("  foxglove {} ({} clients)", fox.url, fox.clients).cyan());
    }
    frame.render_widget(Paragraph::new(Line::from(spans)), area);
}
