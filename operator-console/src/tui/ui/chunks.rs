//! The chunk panel: round trips, requests, and the last chunk's service stages as bars.

use ratatui::layout::Rect;
use ratatui::style::{Color, Style, Stylize};
use ratatui::text::{Line, Span};
use ratatui::widgets::Paragraph;
use ratatui::Frame;

use schemas::messages::{AgentStatus, StageTimings};

use super::widgets::{label, titled};

fn fmt_ms_ns(ns: u64) -> String {
    format!("{:.1}", ns as f64 / 1e6)
}

/// The service-side stages of a chunk, in pipeline order.
fn stages(t: &StageTimings) -> [(&'static str, u64); 6] {
    [
        ("queue", t.queue_ns),
        ("decode", t.decode_ns),
        ("preproc", t.preprocess_ns),
        ("image", t.image_encode_ns),
        ("language", t.language_encode_ns),
        ("sample", t.sample_ns),
    ]
}

fn bar(value: u64, max: u64, width: usize) -> String {
    if max == 0 {
        return String::new();
    }
    let filled = ((value as f64 / max as f64) * width as f64).round() as usize;
    "█".repeat(filled.min(width))
}

pub(super) fn draw(frame: &mut Frame, area: Rect, status: Option<&AgentStatus>) {
    let block = titled(vec![" Chunk round trip ".bold()]);
    let Some(s) = status else {
        frame.render_widget(Paragraph::new("no status").block(block), area);
        return;
    };
    let mut lines = vec![
        Line::from(vec![
            label("RTT"),
            format!("p50 {:.1} ms  p95 {:.1} ms", s.rtt_p50_ms, s.rtt_p95_ms).bold(),
        ]),
        Line::from(vec![
            label("Requests"),
            format!("{} sent", s.requests_sent).into(),
            styled_count(s.requests_failed, " failed"),
            styled_count(s.requests_timed_out, " timed out"),
        ]),
        Line::from(vec![
            label("Chunks"),
            format!("{} accepted", s.chunks_accepted).into(),
            styled_count(s.chunks_rejected, " rejected"),
        ]),
    ];
    match &s.last_timings {
        Some(t) => {
            let service = if s.last_service_id.is_empty() {
                "service".to_string()
            } else {
                s.last_service_id.clone()
            };
            lines.push(Line::from(vec![
                label("Last"),
                format!("{service}: total {} ms", fmt_ms_ns(t.total_ns)).into(),
            ]));
            let width = (area.width as usize).saturating_sub(2 + 9 + 8).clamp(1, 30);
            let max = stages(t).iter().map(|(_, v)| *v).max().unwrap_or(0);
            for (name, ns) in stages(t) {
                lines.push(Line::from(vec![
                    Span::styled(format!(" {name:<8}"), Style::new().fg(Color::DarkGray)),
                    format!("{:>6} ", fmt_ms_ns(ns)).into(),
                    bar(ns, max, width).cyan(),
                ]));
            }
        }
        None => lines.push(Line::from("no chunk accepted yet".dark_gray())),
    }
    frame.render_widget(Paragraph::new(lines).block(block), area);
}

fn styled_count(n: u64, what: &str) -> Span<'static> {
    let text = format!(", {n}{what}");
    if n > 0 {
        text.yellow()
    } else {
        text.into()
    }
}
