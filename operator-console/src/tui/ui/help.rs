//! The keys: the help screen (F1) and the bar along the bottom.

use ratatui::layout::{Constraint, Rect};
use ratatui::style::{Color, Modifier, Style, Stylize};
use ratatui::text::Line;
use ratatui::widgets::{Cell, Paragraph, Row, Table};
use ratatui::Frame;

use super::widgets::{estop_label, titled};
use crate::tui::input::{CONTROL_KEYS, HELP};

pub(super) fn draw_screen(frame: &mut Frame, area: Rect) {
    let rows = HELP.iter().map(|(key, what)| {
        let style = if *key == "Esc" {
            Style::new().fg(Color::Red).add_modifier(Modifier::BOLD)
        } else {
            Style::new().add_modifier(Modifier::BOLD)
        };
        Row::new(vec![Cell::from(*key).style(style), Cell::from(*what)])
    });
    let table = Table::new(rows, [Constraint::Length(14), Constraint::Min(0)])
        .block(titled(vec![" Keys (F1 or Enter closes) ".bold()]));
    frame.render_widget(table, area);
}

pub(super) fn draw_bar(frame: &mut Frame, area: Rect) {
    let mut spans = vec![estop_label(), " ".into()];
    for (code, verb) in CONTROL_KEYS {
        spans.push(format!("{code} ").bold());
        spans.push(format!("{} ", verb.label().to_lowercase()).into());
    }
    spans.extend([
        "Tab ".bold(),
        "robots ".into(),
        "F1 ".bold(),
        "help ".into(),
        "F10 ".bold(),
        "quit".into(),
    ]);
    frame.render_widget(Paragraph::new(Line::from(spans)), area);
}
