//! Drawing. [`draw`] reads the [`App`] and paints a frame; it changes nothing and waits on
//! nothing, so a frame costs the same whatever the network does. One file per panel.

mod chunks;
mod events;
mod header;
mod help;
mod instruction;
mod joints;
mod notice;
mod picker;
mod policy;
mod recording;
mod robot;
mod widgets;

use ratatui::layout::{Constraint, Layout, Rect};
use ratatui::style::Stylize;
use ratatui::text::Line;
use ratatui::widgets::{Paragraph, Wrap};
use ratatui::Frame;

use super::app::{App, Screen};
use widgets::estop_label;

pub use joints::{gauge, joint_rows, JointRow};
pub use recording::{fmt_bytes, fmt_duration};
pub use widgets::{TRAINED, UNTRAINED};

/// Below this size only the e-stop reminder is drawn.
pub const MIN_WIDTH: u16 = 60;
pub const MIN_HEIGHT: u16 = 16;

/// Paints the whole screen.
pub fn draw(frame: &mut Frame, app: &App) {
    let area = frame.area();
    if area.width < MIN_WIDTH || area.height < MIN_HEIGHT {
        let text = vec![
            Line::from("terminal too small".bold()),
            Line::from(format!("need {MIN_WIDTH}x{MIN_HEIGHT}")),
            Line::from(vec![estop_label(), " still works".into()]),
        ];
        frame.render_widget(Paragraph::new(text).wrap(Wrap { trim: true }), area);
        return;
    }
    let [header_area, body, recording_area, input_area, notice_area, help_area] =
        Layout::vertical([
            Constraint::Length(1),
            Constraint::Min(6),
            Constraint::Length(1),
            Constraint::Length(3),
            Constraint::Length(1),
            Constraint::Length(1),
        ])
        .areas(area);
    header::draw(frame, header_area, app);
    match app.screen {
        Screen::Dashboard => draw_dashboard(frame, body, app),
        Screen::Robots => picker::draw(frame, body, app),
        Screen::Help => help::draw_screen(frame, body),
    }
    recording::draw(frame, recording_area, app);
    instruction::draw(frame, input_area, app);
    notice::draw(frame, notice_area, app);
    help::draw_bar(frame, help_area);
}

fn draw_dashboard(frame: &mut Frame, area: Rect, app: &App) {
    // The status panels want 12 rows; on short terminals they yield so joints and events show.
    let top_height = 12.min(area.height.saturating_sub(5)).max(3);
    let [top, bottom] =
        Layout::vertical([Constraint::Length(top_height), Constraint::Min(0)]).areas(area);
    let [robot_area, chunk_area, policy_area] = Layout::horizontal([
        Constraint::Ratio(1, 3),
        Constraint::Ratio(1, 3),
        Constraint::Ratio(1, 3),
    ])
    .areas(top);
    let [joints_area, events_area] =
        Layout::horizontal([Constraint::Percentage(55), Constraint::Percentage(45)]).areas(bottom);
    let robot = app.robot();
    robot::draw(frame, robot_area, app, robot);
    chunks::draw(
        frame,
        chunk_area,
        robot.and_then(|(_, r)| r.status.as_ref()),
    );
    policy::draw(frame, policy_area, app);
    joints::draw(frame, joints_area, robot.map(|(_, r)| r));
    events::draw(frame, events_area, app, robot.map(|(_, r)| r));
}
