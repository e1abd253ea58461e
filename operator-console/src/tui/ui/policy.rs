//! The policy panel: the active service in detail, the others one line each.

use ratatui::layout::Rect;
use ratatui::style::Stylize;
use ratatui::text::Line;
use ratatui::widgets::Paragraph;
use ratatui::Frame;

use schemas::messages::{Counter, PolicyStatus};

use super::widgets::{label, titled, untrained_span};
use crate::tui::app::{App, PolicyView};

fn counters(list: &[Counter]) -> String {
    list.iter()
        .map(|c| format!("{} {}", c.name, c.value))
        .collect::<Vec<_>>()
        .join(", ")
}

pub(super) fn draw(frame: &mut Frame, area: Rect, app: &App) {
    let block = titled(vec![
        format!(" Policy services ({}) ", app.policies.len()).bold()
    ]);
    let Some((active, view)) = app.active_policy() else {
        frame.render_widget(Paragraph::new("no policy service seen").block(block), area);
        return;
    };
    let mut lines = policy_detail(
        active,
        view,
        app.is_stale(view.status_at),
        app.robot().map(|(name, _)| name),
    );
    for (name, other) in app.policies.iter().filter(|(n, _)| n.as_str() != active) {
        let mut spans = vec![
            if other.alive {
                "● ".green()
            } else {
                "○ ".red()
            },
            name.clone().into(),
        ];
        if let Some(s) = &other.status {
            spans.push(format!(" {} p50 {:.0} ms ", s.model_id, s.latency_p50_ms).into());
            if !s.trained {
                spans.push(untrained_span());
            }
        }
        lines.push(Line::from(spans));
    }
    frame.render_widget(Paragraph::new(lines).block(block), area);
}

fn policy_detail(
    name: &str,
    view: &PolicyView,
    stale: bool,
    robot: Option<&str>,
) -> Vec<Line<'static>> {
    let mut head = vec![
        if view.alive {
            "● ".green()
        } else {
            "○ ".red()
        },
        name.to_string().bold(),
    ];
    if stale && view.status.is_some() {
        head.push(" STALE ".black().on_yellow());
    }
    let mut lines = vec![Line::from(head)];
    let Some(s): Option<&PolicyStatus> = view.status.as_ref() else {
        lines.push(Line::from("waiting for its first status".dark_gray()));
        return lines;
    };
    lines.push(Line::from(vec![
        label("Model"),
        s.model_id.clone().into(),
        format!("  {} {}", s.device, s.dtype).dark_gray(),
    ]));
    lines.push(Line::from(vec![
        label("Weights"),
        if s.trained {
            "trained".green()
        } else {
            untrained_span()
        },
    ]));
    lines.push(Line::from(vec![
        label("Queue"),
        format!("{} (batch ≤ {})", s.queue_depth, s.max_batch).into(),
    ]));
    lines.push(Line::from(vec![
        label("Latency"),
        format!(
            "p50 {:.1} ms  p95 {:.1} ms",
            s.latency_p50_ms, s.latency_p95_ms
        )
        .into(),
    ]));
    let errors: u64 = s.errors.iter().map(|c| c.value).sum();
    lines.push(Line::from(vec![
        label("Served"),
        format!("{}", s.requests_served).into(),
        if errors > 0 {
            format!("  errors {errors} ({})", counters(&s.errors)).red()
        } else {
            "  no errors".dark_gray()
        },
    ]));
    // How this service has served the selected robot (deadline-aware serving).
    if let Some(r) = robot.and_then(|robot| s.robots.iter().find(|r| r.robot_id == robot)) {
        lines.push(Line::from(vec![
            label("Robot"),
            format!("{}: {} on time", r.robot_id, r.on_time).into(),
            if r.late > 0 {
                format!("  {} late", r.late).yellow()
            } else {
                "  0 late".dark_gray()
            },
            if r.refused > 0 {
                format!("  {} refused", r.refused).red()
            } else {
                "  0 refused".dark_gray()
            },
        ]));
    }
    if !s.caches.is_empty() {
        lines.push(Line::from(vec![
            label("Caches"),
            counters(&s.caches).into(),
        ]));
    }
    lines
}
