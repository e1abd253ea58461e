//! The instruction input line.

use ratatui::layout::Rect;
use ratatui::style::{Color, Style, Stylize};
use ratatui::text::Line;
use ratatui::widgets::{Block, Paragraph};
use ratatui::Frame;

use crate::tui::app::{App, Screen};

pub(super) fn draw(frame: &mut Frame, area: Rect, app: &App) {
    let title = match &app.selected {
        Some(robot) => format!(" Instruction for {robot} (Enter sends) "),
        None => " Instruction (select a robot first: Tab) ".to_string(),
    };
    let focused = app.screen == Screen::Dashboard;
    let text = Line::from(vec![
        "> ".bold(),
        app.input.clone().into(),
        if focused {
            "▏".slow_blink()
        } else {
            "".into()
        },
    ]);
    let block = Block::bordered().title(title);
    let block = if focused {
        block.border_style(Style::new().fg(Color::Cyan))
    } else {
        block
    };
    frame.render_widget(Paragraph::new(text).block(block), area);
}
