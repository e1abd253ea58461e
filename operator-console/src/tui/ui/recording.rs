//! The recording line: file, size, messages, duration and drops, or why it is not recording.

use ratatui::layout::Rect;
use ratatui::style::Stylize;
use ratatui::text::Line;
use ratatui::widgets::Paragraph;
use ratatui::Frame;

use crate::tui::app::{App, RecordingState};

/// Bytes as B / KiB / MiB / GiB.
pub fn fmt_bytes(bytes: u64) -> String {
    let b = bytes as f64;
    if b >= 1024.0 * 1024.0 * 1024.0 {
        format!("{:.2} GiB", b / (1024.0 * 1024.0 * 1024.0))
    } else if b >= 1024.0 * 1024.0 {
        format!("{:.1} MiB", b / (1024.0 * 1024.0))
    } else if b >= 1024.0 {
        format!("{:.1} KiB", b / 1024.0)
    } else {
        format!("{bytes} B")
    }
}

/// Duration as `h:mm:ss` or `m:ss`.
pub fn fmt_duration(d: std::time::Duration) -> String {
    let s = d.as_secs();
    if s >= 3600 {
        format!("{}:{:02}:{:02}", s / 3600, (s / 60) % 60, s % 60)
    } else {
        format!("{}:{:02}", s / 60, s % 60)
    }
}

pub(super) fn draw(frame: &mut Frame, area: Rect, app: &App) {
    let line = match &app.recording {
        RecordingState::Off => Line::from(vec!["REC ".dark_gray(), "off".dark_gray()]),
        RecordingState::Failed(why) => Line::from(vec![
            " REC FAILED ".white().on_red().bold(),
            format!(" {why}").red(),
        ]),
        RecordingState::Waiting => Line::from(vec![
            "REC ".yellow(),
            "starts when a robot is selected".yellow(),
        ]),
        RecordingState::Active(s) => {
            let mut spans = vec![
                " ● REC ".white().on_red().bold(),
                format!(
                    " {}  {}  {} msgs  {}",
                    s.file.display(),
                    fmt_bytes(s.bytes),
                    s.messages,
                    fmt_duration(std::time::Duration::from_secs_f64(s.duration_s.max(0.0)))
                )
                .into(),
                if s.dropped > 0 {
                    format!("  drops {}", s.dropped).red().bold()
                } else {
                    "  drops 0".dark_gray()
                },
            ];
            if let Some(error) = &s.error {
                spans.push(format!("  WRITER STOPPED: {error}").red().bold());
            }
            Line::from(spans)
        }
    };
    frame.render_widget(Paragraph::new(line), area);
}
