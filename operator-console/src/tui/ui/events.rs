//! The event log of the selected robot, scrollable with PgUp/PgDn.

use ratatui::layout::Rect;
use ratatui::style::Stylize;
use ratatui::text::{Line, Span};
use ratatui::widgets::Paragraph;
use ratatui::Frame;

use super::widgets::{severity_style, titled};
use crate::tui::app::{App, EventLine, Origin, RobotView};

/// `HH:MM:SS` (UTC) of a wire timestamp.
fn clock(stamp_ns: u64) -> String {
    let s = stamp_ns / 1_000_000_000;
    format!("{:02}:{:02}:{:02}", (s / 3600) % 24, (s / 60) % 60, s % 60)
}

fn event_line(e: &EventLine) -> Line<'static> {
    let origin = match e.origin {
        Origin::Agent => "",
        Origin::Console => "» ",
    };
    Line::from(vec![
        format!("{} ", clock(e.stamp_ns)).dark_gray(),
        Span::styled(format!("{origin}{} ", e.kind), severity_style(e.severity)),
        e.text.clone().into(),
    ])
}

pub(super) fn draw(frame: &mut Frame, area: Rect, app: &App, robot: Option<&RobotView>) {
    let events = robot.map(|r| &r.events);
    let total = events.map_or(0, |e| e.len());
    let visible = area.height.saturating_sub(2) as usize;
    let scroll = app.event_scroll.min(total.saturating_sub(visible));
    let mut title = vec![format!(" Events ({total}) ").bold()];
    if scroll > 0 {
        title.push(format!(" ↑{scroll} (PgDn) ").black().on_cyan());
    }
    let end = total - scroll;
    let start = end.saturating_sub(visible);
    let lines: Vec<Line> = events
        .map(|e| e.range(start..end).map(event_line).collect())
        .unwrap_or_default();
    frame.render_widget(Paragraph::new(lines).block(titled(title)), area);
}
