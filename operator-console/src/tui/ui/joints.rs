//! The joints table: measured vs commanded per joint, with a gauge of its range.

use ratatui::layout::{Constraint, Rect};
use ratatui::style::{Color, Style, Stylize};
use ratatui::widgets::{Cell, Paragraph, Row, Table};
use ratatui::Frame;

use schemas::embodiment::Embodiment;
use schemas::messages::{JointCommand, JointState};

use super::widgets::titled;
use crate::tui::app::RobotView;

/// One joint's row: measured and commanded, both in state units when the embodiment is known.
#[derive(Debug, Clone, PartialEq)]
pub struct JointRow {
    pub name: String,
    pub measured: Option<f32>,
    pub commanded: Option<f32>,
    pub limits: Option<(f32, f32)>,
}

/// Pairs the latest joint state with the latest command, by joint name.
pub fn joint_rows(
    state: Option<&JointState>,
    command: Option<&JointCommand>,
    embodiment: Option<&Embodiment>,
) -> Vec<JointRow> {
    let mut names: Vec<String> = state.map(|s| s.names.clone()).unwrap_or_default();
    for name in command.map(|c| c.names.as_slice()).unwrap_or_default() {
        if !names.contains(name) {
            names.push(name.clone());
        }
    }
    let find = |names: &[String], values: &[f32], name: &str| {
        names
            .iter()
            .position(|n| n == name)
            .and_then(|i| values.get(i).copied())
    };
    names
        .into_iter()
        .map(|name| {
            let joint = embodiment.and_then(|e| e.joints.iter().find(|j| j.name == name));
            let measured = state.and_then(|s| find(&s.names, &s.position, &name));
            let commanded = command
                .and_then(|c| find(&c.names, &c.position, &name))
                .map(|c| joint.map_or(c, |j| j.command_to_state(c)));
            JointRow {
                limits: joint.map(|j| (j.position_min, j.position_max)),
                name,
                measured,
                commanded,
            }
        })
        .collect()
}

/// A text gauge of the joint's range: `●` where it is, `┃` where it is commanded to be.
pub fn gauge(row: &JointRow, width: usize) -> String {
    let Some((lo, hi)) = row.limits.filter(|(lo, hi)| hi > lo && width > 0) else {
        return String::new();
    };
    let at = |v: f32| {
        let x = ((v - lo) / (hi - lo)).clamp(0.0, 1.0);
        ((x * (width.saturating_sub(1)) as f32).round()) as usize
    };
    let mut cells = vec!['─'; width];
    if let Some(c) = row.commanded {
        cells[at(c)] = '┃';
    }
    if let Some(m) = row.measured {
        cells[at(m)] = '●';
    }
    cells.into_iter().collect()
}

pub(super) fn draw(frame: &mut Frame, area: Rect, robot: Option<&RobotView>) {
    let rows = robot
        .map(|r| joint_rows(r.joints.as_ref(), r.command.as_ref(), r.embodiment.as_ref()))
        .unwrap_or_default();
    let title = format!(" Joints: measured ● vs commanded ┃ ({}) ", rows.len());
    let block = titled(vec![title.bold()]);
    if rows.is_empty() {
        frame.render_widget(Paragraph::new("no joint state yet").block(block), area);
        return;
    }
    let gauge_width = (area.width as usize)
        .saturating_sub(2 + 14 + 9 * 3 + 4)
        .clamp(0, 40);
    let fmt = |v: Option<f32>| v.map_or("-".to_string(), |v| format!("{v:+.3}"));
    let table_rows = rows.iter().map(|row| {
        let error = match (row.measured, row.commanded) {
            (Some(m), Some(c)) => Some(c - m),
            _ => None,
        };
        let error_style = match error.map(f32::abs) {
            Some(e) if e > 0.2 => Style::new().fg(Color::Red),
            Some(e) if e > 0.05 => Style::new().fg(Color::Yellow),
            _ => Style::new(),
        };
        Row::new(vec![
            Cell::from(row.name.clone()),
            Cell::from(fmt(row.measured)),
            Cell::from(fmt(row.commanded)),
            Cell::from(fmt(error)).style(error_style),
            Cell::from(gauge(row, gauge_width)),
        ])
    });
    let table = Table::new(
        table_rows,
        [
            Constraint::Length(14),
            Constraint::Length(8),
            Constraint::Length(8),
            Constraint::Length(8),
            Constraint::Min(0),
        ],
    )
    .header(Row::new(vec!["joint", "measured", "command", "error", "range"]).dark_gray())
    .block(block);
    frame.render_widget(table, area);
}
