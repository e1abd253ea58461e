//! Spans and blocks every panel uses: the e-stop and mode badges, the untrained marker,
//! labels, bordered blocks, severity colours.

use ratatui::style::{Color, Modifier, Style};
use ratatui::text::{Line, Span};
use ratatui::widgets::Block;

use schemas::messages::{AgentStatus, Mode, Severity};

/// The loud marker for a policy running random weights.
pub const UNTRAINED: &str = "UNTRAINED (random weights)";
/// The marker for a policy serving trained weights, before its model id.
pub const TRAINED: &str = "TRAINED";

pub(super) fn estop_label() -> Span<'static> {
    Span::styled(
        " Esc E-STOP ",
        Style::new()
            .fg(Color::White)
            .bg(Color::Red)
            .add_modifier(Modifier::BOLD),
    )
}

fn mode_of(status: &AgentStatus) -> Mode {
    Mode::try_from(status.mode).unwrap_or(Mode::Unspecified)
}

/// The robot's mode as a coloured badge; a latched e-stop overrides everything.
pub(super) fn mode_span(status: Option<&AgentStatus>) -> Span<'static> {
    let Some(status) = status else {
        return Span::styled(" NO STATUS ", Style::new().fg(Color::DarkGray));
    };
    if status.estop_latched {
        return Span::styled(
            " E-STOP LATCHED (F7 reset) ",
            Style::new()
                .fg(Color::White)
                .bg(Color::Red)
                .add_modifier(Modifier::BOLD),
        );
    }
    let (text, color) = match mode_of(status) {
        Mode::Unspecified => ("UNKNOWN", Color::DarkGray),
        Mode::Idle => ("IDLE", Color::Gray),
        Mode::Running => ("RUNNING", Color::Green),
        Mode::Paused => ("PAUSED", Color::Yellow),
        Mode::Stopped => ("STOPPED", Color::Gray),
        Mode::Estop => ("E-STOP", Color::Red),
        Mode::Homing => ("HOMING", Color::Cyan),
    };
    Span::styled(
        format!(" {text} "),
        Style::new()
            .fg(Color::Black)
            .bg(color)
            .add_modifier(Modifier::BOLD),
    )
}

pub(super) fn untrained_span() -> Span<'static> {
    Span::styled(
        format!(" {UNTRAINED} "),
        Style::new()
            .fg(Color::White)
            .bg(Color::Magenta)
            .add_modifier(Modifier::BOLD | Modifier::SLOW_BLINK),
    )
}

pub(super) fn trained_span() -> Span<'static> {
    Span::styled(
        format!(" {TRAINED} "),
        Style::new()
            .fg(Color::Black)
            .bg(Color::Green)
            .add_modifier(Modifier::BOLD),
    )
}

pub(super) fn label(text: &str) -> Span<'static> {
    Span::styled(format!("{text:<9}"), Style::new().fg(Color::DarkGray))
}

pub(super) fn titled(title: Vec<Span<'static>>) -> Block<'static> {
    Block::bordered().title(Line::from(title))
}

pub(super) fn severity_style(severity: Severity) -> Style {
    match severity {
        Severity::Error => Style::new().fg(Color::Red).add_modifier(Modifier::BOLD),
        Severity::Warning => Style::new().fg(Color::Yellow),
        Severity::Info | Severity::Unspecified => Style::new(),
    }
}
