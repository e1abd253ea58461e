//! Drawing. [`draw`] reads the [`App`] and paints a frame; it changes nothing and waits on
//! nothing, so a frame costs the same whatever the network does.

use ratatui::layout::{Constraint, Layout, Rect};
use ratatui::style::{Color, Modifier, Style, Stylize};
use ratatui::text::{Line, Span};
use ratatui::widgets::{Block, Cell, Paragraph, Row, Table, Wrap};
use ratatui::Frame;

use schemas::embodiment::Embodiment;
use schemas::messages::{
    AgentStatus, Counter, JointCommand, JointState, Mode, PolicyStatus, Severity, StageTimings,
};

use super::app::{App, EventLine, Origin, PolicyView, RecordingState, RobotView, Screen};
use super::input::{CONTROL_KEYS, HELP};

/// Below this size only the e-stop reminder is drawn.
pub const MIN_WIDTH: u16 = 60;
pub const MIN_HEIGHT: u16 = 16;

/// The loud marker for a policy running random weights.
pub const UNTRAINED: &str = "UNTRAINED (random weights)";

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
    let [header, body, recording, input, notice, help] = Layout::vertical([
        Constraint::Length(1),
        Constraint::Min(6),
        Constraint::Length(1),
        Constraint::Length(3),
        Constraint::Length(1),
        Constraint::Length(1),
    ])
    .areas(area);
    draw_header(frame, header, app);
    match app.screen {
        Screen::Dashboard => draw_dashboard(frame, body, app),
        Screen::Robots => draw_picker(frame, body, app),
        Screen::Help => draw_help(frame, body),
    }
    draw_recording(frame, recording, app);
    draw_input(frame, input, app);
    draw_notice(frame, notice, app);
    draw_help_bar(frame, help);
}

fn estop_label() -> Span<'static> {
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
fn mode_span(status: Option<&AgentStatus>) -> Span<'static> {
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

fn untrained_span() -> Span<'static> {
    Span::styled(
        format!(" {UNTRAINED} "),
        Style::new()
            .fg(Color::White)
            .bg(Color::Magenta)
            .add_modifier(Modifier::BOLD | Modifier::SLOW_BLINK),
    )
}

fn draw_header(frame: &mut Frame, area: Rect, app: &App) {
    let mut spans = vec![" RDT console ".bold().reversed(), " ".into()];
    match app.robot() {
        Some((name, view)) => {
            let dot = if view.alive {
                "●".green()
            } else {
                "○".red()
            };
            spans.extend([
                "robot ".into(),
                name.to_string().bold(),
                " ".into(),
                dot,
                " ".into(),
            ]);
            spans.push(mode_span(view.status.as_ref()));
        }
        None => spans.push("no robot selected (Tab)".yellow()),
    }
    if let Some((name, view)) = app.active_policy() {
        spans.push(format!("  policy {name} ").into());
        match &view.status {
            Some(s) if !s.trained => spans.push(untrained_span()),
            Some(s) => spans.push(s.model_id.clone().green()),
            None => spans.push("(no status)".dark_gray()),
        }
    }
    if let Some(fox) = &app.foxglove {
        spans.push(format!("  foxglove {} ({} clients)", fox.url, fox.clients).cyan());
    }
    frame.render_widget(Paragraph::new(Line::from(spans)), area);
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
    draw_robot(frame, robot_area, app, robot);
    draw_chunks(
        frame,
        chunk_area,
        robot.and_then(|(_, r)| r.status.as_ref()),
    );
    draw_policy(frame, policy_area, app);
    draw_joints(frame, joints_area, robot.map(|(_, r)| r));
    draw_events(frame, events_area, app, robot.map(|(_, r)| r));
}

fn label(text: &str) -> Span<'static> {
    Span::styled(format!("{text:<9}"), Style::new().fg(Color::DarkGray))
}

fn fmt_us(us: f32) -> String {
    if us >= 1000.0 {
        format!("{:.1} ms", us / 1000.0)
    } else {
        format!("{us:.0} µs")
    }
}

fn fmt_ms_ns(ns: u64) -> String {
    format!("{:.1}", ns as f64 / 1e6)
}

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

fn titled(title: Vec<Span<'static>>) -> Block<'static> {
    Block::bordered().title(Line::from(title))
}

fn stale_title(mut title: Vec<Span<'static>>, stale: bool, has_status: bool) -> Vec<Span<'static>> {
    if has_status && stale {
        title.push(" STALE ".black().on_yellow());
    }
    title
}

fn draw_robot(frame: &mut Frame, area: Rect, app: &App, robot: Option<(&str, &RobotView)>) {
    let Some((name, view)) = robot else {
        let block = titled(vec![" Robot ".into()]);
        let text = Paragraph::new("No robot selected. Tab opens the robot picker.").block(block);
        frame.render_widget(text.wrap(Wrap { trim: true }), area);
        return;
    };
    let title = stale_title(
        vec![format!(" Robot {name} ").bold()],
        app.is_stale(view.status_at),
        view.status.is_some(),
    );
    let block = titled(title);
    let Some(s) = &view.status else {
        let text = if view.alive {
            vec![
                Line::from("alive,"),
                Line::from("waiting for its first status"),
            ]
        } else {
            vec![
                Line::from("not seen yet"),
                Line::from("(no liveliness token)"),
            ]
        };
        frame.render_widget(Paragraph::new(text).block(block), area);
        return;
    };
    let hz_style = if s.rate_hz > 0.0 && (s.loop_hz - s.rate_hz).abs() > 0.05 * s.rate_hz {
        Style::new().fg(Color::Yellow)
    } else {
        Style::new()
    };
    let starved_style = if s.starved_ticks > 0 {
        Style::new().fg(Color::Yellow)
    } else {
        Style::new()
    };
    let lines = vec![
        Line::from(vec![label("Mode"), mode_span(Some(s))]),
        Line::from(vec![label("Body"), s.embodiment.clone().into()]),
        Line::from(vec![
            label("Loop"),
            Span::styled(format!("{:.1} Hz", s.loop_hz), hz_style),
            format!(" of {:.1}", s.rate_hz).dark_gray(),
        ]),
        Line::from(vec![
            label("Jitter"),
            format!(
                "p50 {}  p99 {}  max {}",
                fmt_us(s.jitter_p50_us),
                fmt_us(s.jitter_p99_us),
                fmt_us(s.jitter_max_us)
            )
            .into(),
        ]),
        Line::from(vec![
            label("Queue"),
            format!("{} actions  {:.2} s", s.queue_depth, s.queue_seconds).into(),
        ]),
        Line::from(vec![
            label("Starved"),
            Span::styled(
                format!("{} of {} ticks", s.starved_ticks, s.ticks),
                starved_style,
            ),
        ]),
        Line::from(vec![
            label("Safety"),
            format!("{} interventions", s.safety_interventions).into(),
        ]),
        Line::from(vec![
            label("Instr."),
            if s.instruction.is_empty() {
                "(none)".dark_gray()
            } else {
                format!("#{} {:?}", s.instruction_id, s.instruction).into()
            },
        ]),
        Line::from(vec![
            label("Task"),
            if s.task_success {
                "success".green().bold()
            } else {
                "not (yet) succeeded".dark_gray()
            },
            format!("  episode {}", s.episode_id).dark_gray(),
        ]),
    ];
    frame.render_widget(Paragraph::new(lines).block(block), area);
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

fn draw_chunks(frame: &mut Frame, area: Rect, status: Option<&AgentStatus>) {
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

fn counters(list: &[Counter]) -> String {
    list.iter()
        .map(|c| format!("{} {}", c.name, c.value))
        .collect::<Vec<_>>()
        .join(", ")
}

fn draw_policy(frame: &mut Frame, area: Rect, app: &App) {
    let block = titled(vec![
        format!(" Policy services ({}) ", app.policies.len()).bold()
    ]);
    let Some((active, view)) = app.active_policy() else {
        frame.render_widget(Paragraph::new("no policy service seen").block(block), area);
        return;
    };
    let mut lines = policy_detail(active, view, app.is_stale(view.status_at));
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

fn policy_detail(name: &str, view: &PolicyView, stale: bool) -> Vec<Line<'static>> {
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
    if !s.caches.is_empty() {
        lines.push(Line::from(vec![
            label("Caches"),
            counters(&s.caches).into(),
        ]));
    }
    lines
}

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

fn draw_joints(frame: &mut Frame, area: Rect, robot: Option<&RobotView>) {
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

/// `HH:MM:SS` (UTC) of a wire timestamp.
fn clock(stamp_ns: u64) -> String {
    let s = stamp_ns / 1_000_000_000;
    format!("{:02}:{:02}:{:02}", (s / 3600) % 24, (s / 60) % 60, s % 60)
}

fn severity_style(severity: Severity) -> Style {
    match severity {
        Severity::Error => Style::new().fg(Color::Red).add_modifier(Modifier::BOLD),
        Severity::Warning => Style::new().fg(Color::Yellow),
        Severity::Info | Severity::Unspecified => Style::new(),
    }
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

fn draw_events(frame: &mut Frame, area: Rect, app: &App, robot: Option<&RobotView>) {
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

fn draw_picker(frame: &mut Frame, area: Rect, app: &App) {
    let [robots_area, policies_area] =
        Layout::vertical([Constraint::Percentage(60), Constraint::Percentage(40)]).areas(area);
    let names = app.robot_names();
    let rows = names.iter().enumerate().map(|(i, name)| {
        let view = &app.robots[name];
        let marker = if Some(name) == app.selected.as_ref() {
            "* "
        } else {
            "  "
        };
        let (mode, hz, body) = match &view.status {
            Some(s) => (
                mode_span(Some(s)).content.trim().to_string(),
                format!("{:.1} Hz", s.loop_hz),
                s.embodiment.clone(),
            ),
            None => ("-".into(), "-".into(), "-".into()),
        };
        let row = Row::new(vec![
            format!("{marker}{name}"),
            if view.alive { "alive" } else { "gone" }.to_string(),
            mode,
            hz,
            body,
        ]);
        if i == app.picker {
            row.style(Style::new().add_modifier(Modifier::REVERSED))
        } else {
            row
        }
    });
    let robots = Table::new(
        rows,
        [
            Constraint::Length(20),
            Constraint::Length(7),
            Constraint::Length(16),
            Constraint::Length(10),
            Constraint::Min(0),
        ],
    )
    .header(Row::new(vec!["robot", "", "mode", "loop", "embodiment"]).dark_gray())
    .block(titled(vec![
        " Robots: Up/Down, Enter selects, Tab back ".bold()
    ]));
    frame.render_widget(robots, robots_area);
    let lines: Vec<Line> = app
        .policies
        .iter()
        .map(|(name, view)| {
            let mut spans = vec![
                if view.alive {
                    "● ".green()
                } else {
                    "○ ".red()
                },
                name.clone().bold(),
            ];
            if let Some(s) = &view.status {
                spans.push(format!("  {} on {} {}  ", s.model_id, s.device, s.dtype).into());
                spans.push(if s.trained {
                    "trained".green()
                } else {
                    untrained_span()
                });
            }
            Line::from(spans)
        })
        .collect();
    frame.render_widget(
        Paragraph::new(lines).block(titled(vec![" Policy services ".bold()])),
        policies_area,
    );
}

fn draw_help(frame: &mut Frame, area: Rect) {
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

fn draw_recording(frame: &mut Frame, area: Rect, app: &App) {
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

fn draw_input(frame: &mut Frame, area: Rect, app: &App) {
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

fn draw_notice(frame: &mut Frame, area: Rect, app: &App) {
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

fn draw_help_bar(frame: &mut Frame, area: Rect) {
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
