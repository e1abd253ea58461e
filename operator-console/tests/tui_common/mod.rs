//! Known data for the TUI tests: one robot (agilex_aloha, running), one untrained policy
//! service, a few events, an active recording.
#![allow(dead_code)]

use std::collections::BTreeMap;

use operator_console::live::LiveUpdate;
use operator_console::record::RecordStats;
use operator_console::tui::{App, AppEvent, RecordingState};
use ratatui::backend::TestBackend;
use ratatui::buffer::Buffer;
use ratatui::Terminal;
use schemas::messages::{
    AgentStatus, Counter, Event, EventKind, Header, JointCommand, JointState, Mode, PolicyStatus,
    RobotServing, Severity, StageTimings,
};

pub const ROBOT: &str = "aloha_1";
pub const SERVICE: &str = "gpu-0";

/// When every fixture message was stamped: 2024-02-29T13:05:09Z.
pub const STAMP_NS: u64 = 1_709_211_909_000_000_000;

pub fn status() -> AgentStatus {
    AgentStatus {
        header: Some(Header::new(ROBOT, 1, STAMP_NS)),
        mode: Mode::Running as i32,
        embodiment: "agilex_aloha".into(),
        rate_hz: 25.0,
        loop_hz: 24.9,
        jitter_p50_us: 120.0,
        jitter_p99_us: 870.0,
        jitter_max_us: 2100.0,
        queue_depth: 12,
        queue_seconds: 0.48,
        ticks: 1000,
        starved_ticks: 3,
        requests_sent: 120,
        requests_failed: 1,
        requests_timed_out: 0,
        chunks_accepted: 118,
        chunks_rejected: 2,
        safety_interventions: 4,
        rtt_p50_ms: 85.2,
        rtt_p95_ms: 120.4,
        last_timings: Some(StageTimings {
            decode_ns: 800_000,
            preprocess_ns: 1_900_000,
            image_encode_ns: 20_300_000,
            language_encode_ns: 0,
            sample_ns: 50_200_000,
            total_ns: 75_300_000,
            queue_ns: 2_100_000,
        }),
        last_service_id: SERVICE.into(),
        instruction: "pour water".into(),
        instruction_id: 17,
        episode_id: 2,
        estop_latched: false,
        counters: vec![],
        task_success: false,
        outcome: String::new(),
    }
}

pub fn policy(trained: bool) -> PolicyStatus {
    PolicyStatus {
        header: Some(Header::new(ROBOT, 1, STAMP_NS)),
        service_id: SERVICE.into(),
        model_id: "rdt-170m".into(),
        device: "cpu".into(),
        dtype: "f32".into(),
        trained,
        queue_depth: 1,
        max_batch: 4,
        latency_p50_ms: 74.0,
        latency_p95_ms: 91.5,
        requests_served: 118,
        errors: vec![Counter {
            name: "decode".into(),
            value: 2,
        }],
        caches: vec![Counter {
            name: "lang_hit".into(),
            value: 117,
        }],
        uptime_ns: 60_000_000_000,
        robots: vec![
            RobotServing {
                robot_id: "another_robot".into(),
                on_time: 9,
                late: 9,
                refused: 9,
            },
            RobotServing {
                robot_id: ROBOT.into(),
                on_time: 115,
                late: 3,
                refused: 1,
            },
        ],
    }
}

/// The first two left-arm joints: measured 0.1 / 1.0, commanded 0.25 / 1.0.
pub fn joints() -> (JointState, JointCommand) {
    let names = vec!["left_joint1".to_string(), "left_joint2".to_string()];
    (
        JointState {
            header: Some(Header::new(ROBOT, 5, STAMP_NS)),
            names: names.clone(),
            position: vec![0.1, 1.0],
            velocity: vec![0.0, 0.0],
        },
        JointCommand {
            header: Some(Header::new(ROBOT, 5, STAMP_NS)),
            names,
            position: vec![0.25, 1.0],
            source: 1,
            request_id: 9,
            clamped: false,
        },
    )
}

pub fn event(text: &str, severity: Severity) -> Event {
    Event {
        header: Some(Header::new(ROBOT, 3, STAMP_NS)),
        kind: EventKind::SafetyClamp as i32,
        severity: severity as i32,
        message: text.into(),
        joint: "left_joint2".into(),
        reason: "velocity".into(),
    }
}

pub fn recording() -> RecordStats {
    RecordStats {
        file: "rdt-aloha_1-test.mcap".into(),
        bytes: 12 * 1024 * 1024,
        messages: 4521,
        received: 4530,
        dropped: 7,
        rejected: BTreeMap::new(),
        chunks: 9,
        duration_s: 133.0,
        writer_cpu_s: 0.5,
        queued: 0,
        error: None,
    }
}

/// An App holding all the known data above.
pub fn sample_app(trained: bool) -> App {
    let mut app = App::new(None);
    let (state, command) = joints();
    for update in [
        LiveUpdate::RobotAlive {
            robot: ROBOT.into(),
            alive: true,
        },
        LiveUpdate::PolicyAlive {
            service: SERVICE.into(),
            alive: true,
        },
        LiveUpdate::Status {
            robot: ROBOT.into(),
            status: Box::new(status()),
        },
        LiveUpdate::Policy {
            service: SERVICE.into(),
            status: Box::new(policy(trained)),
        },
        LiveUpdate::Joints {
            robot: ROBOT.into(),
            state,
        },
        LiveUpdate::Command {
            robot: ROBOT.into(),
            command,
        },
        LiveUpdate::Event {
            robot: ROBOT.into(),
            event: event("clamped to velocity limit", Severity::Warning),
        },
    ] {
        app.apply(AppEvent::Live(update));
    }
    app.apply(AppEvent::Recording(RecordingState::Active(recording())));
    app
}

/// Draws `app` on a `width` x `height` test terminal.
pub fn render(app: &App, width: u16, height: u16) -> Buffer {
    let mut terminal = Terminal::new(TestBackend::new(width, height)).unwrap();
    terminal
        .draw(|frame| operator_console::tui::ui::draw(frame, app))
        .unwrap();
    terminal.backend().buffer().clone()
}

/// The buffer as text, one line per row.
pub fn text(buffer: &Buffer) -> String {
    let area = buffer.area;
    (0..area.height)
        .map(|y| {
            (0..area.width)
                .map(|x| buffer[(x, y)].symbol())
                .collect::<String>()
        })
        .collect::<Vec<_>>()
        .join("\n")
}

/// Where `needle` starts on screen, as (x, y) in cells.
pub fn find(buffer: &Buffer, needle: &str) -> Option<(u16, u16)> {
    let area = buffer.area;
    for y in 0..area.height {
        let cells: Vec<&str> = (0..area.width).map(|x| buffer[(x, y)].symbol()).collect();
        let line: String = cells.concat();
        if let Some(byte) = line.find(needle) {
            // Convert the byte offset back to a cell index.
            let mut offset = 0;
            for (x, cell) in cells.iter().enumerate() {
                if offset == byte {
                    return Some((x as u16, y));
                }
                offset += cell.len();
            }
        }
    }
    None
}
