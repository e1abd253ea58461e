//! The notice line: the last notice, and counts of bad samples and dropped updates.

use ratatui::layout::Rect;
use ratatui::style::Stylize;
use ratatui::text::{Line, Span};
use ratatui::widgets::Paragraph;
use ratatui::Frame;

use super::widgets::severity_style;
use crate::tui::app::App;

pub(super) fn draw(frame: &mut Frame, area: Rect, app: &App) {
    let mut spans = Vec::new();
    if let Some(n) = &app.notice {
        spans.push(Span::styled(n.text.clone(), severity_style(n.severity)));
    }
    let rejected: u64 = app.rejected.values().sum();
    if rejected > 0 || app.dropped_updates > 0 {
        spans.push(
            format!(
                "   [bad samples {rejected}, dropped updates {}]",
                app.dropped_updates
            )
            .yellow(),
        );
    }
    frame.render_widget(Paragraph::new(Line::from(spans)), area);
}
