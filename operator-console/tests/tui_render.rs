//! Headless rendering (ratatui `TestBackend`) of every panel with known data.

mod tui_common;

use std::time::Duration;

use operator_console::live::LiveUpdate;
use operator_console::tui::app::Screen;
use operator_console::tui::ui::{gauge, joint_rows, JointRow, TRAINED, UNTRAINED};
use operator_console::tui::{AppEvent, RecordingState};
use ratatui::style::Color;
use schemas::embodiment::Embodiment;
use tui_common::*;

fn assert_shows(screen: &str, needles: &[&str]) {
    for needle in needles {
        assert!(screen.contains(needle), "missing {needle:?} in\n{screen}");
    }
}

#[test]
fn header_robot_and_chunk_panels_show_the_status() {
    let app = sample_app(true);
    let screen = text(&render(&app, 160, 40));
    assert_shows(
        &screen,
        &[
            // header
            "robot aloha_1",
            " RUNNING ",
            "policy gpu-0",
            // robot panel
            "Robot aloha_1",
            "agilex_aloha",
            "24.9 Hz of 25.0",
            "p50 120 µs  p99 870 µs  max 2.1 ms",
            "12 actions  0.48 s",
            "3 of 1000 ticks",
            "4 interventions",
            "#17 \"pour water\"",
            // chunk panel: round trip and the service-side breakdown
            "p50 85.2 ms  p95 120.4 ms",
            "120 sent, 1 failed, 0 timed out",
            "118 accepted, 2 rejected",
            "gpu-0: total 75.3 ms",
            " queue      2.1 █",
            " image     20.3 ███",
            " sample    50.2 ███",
        ],
    );
    // The largest stage gets the longest bar.
    let bar_len = |name: &str| {
        screen
            .lines()
            .find(|l| l.contains(&format!(" {name:<8}")))
            .map(|l| l.matches('█').count())
            .unwrap()
    };
    assert!(bar_len("sample") > bar_len("image"));
    assert!(bar_len("image") > bar_len("queue"));
    assert_eq!(bar_len("language"), 0);
}

#[test]
fn policy_panel_is_loud_about_random_weights() {
    let untrained = sample_app(false);
    let buffer = render(&untrained, 160, 40);
    let screen = text(&buffer);
    assert_shows(
        &screen,
        &[
            "Policy services (1)",
            "rdt-170m  cpu f32",
            "p50 74.0 ms  p95 91.5 ms",
            "errors 2 (decode 2)",
            "lang_hit 117",
            // This console's robot, not another one the service also serves.
            "Robot    aloha_1: 115 on time  3 late  1 refused",
        ],
    );
    // Once in the header, once in the panel, on a magenta background.
    assert_eq!(screen.matches(UNTRAINED).count(), 2, "{screen}");
    let (x, y) = find(&buffer, UNTRAINED).unwrap();
    assert_eq!(buffer[(x, y)].bg, Color::Magenta);

    let buffer = render(&sample_app(true), 160, 40);
    let trained = text(&buffer);
    assert!(!trained.contains("UNTRAINED"), "{trained}");
    assert_shows(&trained, &["Weights  trained"]);
    // The header says TRAINED, on green, before the model id.
    let (x, y) = find(&buffer, TRAINED).unwrap();
    assert_eq!(buffer[(x, y)].bg, Color::Green);
    let header = trained.lines().find(|l| l.contains(TRAINED)).unwrap();
    assert!(header.contains("TRAINED  rdt-170m"), "{header}");
}

#[test]
fn joint_panel_pairs_measured_and_commanded() {
    let app = sample_app(true);
    let buffer = render(&app, 160, 40);
    let screen = text(&buffer);
    let row = screen
        .lines()
        .find(|l| l.starts_with("│left_joint1"))
        .expect("left_joint1 row");
    assert!(row.contains("+0.100"), "{row}");
    assert!(row.contains("+0.250"), "{row}");
    assert!(row.contains("+0.150"), "{row}");
    assert!(row.contains('●') && row.contains('┃'), "gauge: {row}");
    // An error of 0.15 rad is drawn yellow (over 0.05), not red (over 0.2).
    let (x, y) = find(&buffer, "+0.150").unwrap();
    assert_eq!(buffer[(x, y)].fg, Color::Yellow);
    let row2 = screen
        .lines()
        .find(|l| l.starts_with("│left_joint2"))
        .unwrap();
    assert!(row2.contains("+0.000"), "{row2}");
}

#[test]
fn joint_rows_convert_commands_to_state_units_and_place_the_gauge() {
    let aloha = Embodiment::builtin("agilex_aloha").unwrap();
    let gripper = aloha
        .joints
        .iter()
        .find(|j| j.name == "left_gripper")
        .unwrap();
    let command = schemas::messages::JointCommand {
        names: vec!["left_gripper".into()],
        position: vec![gripper.state_to_command(2.0)],
        ..Default::default()
    };
    let rows = joint_rows(None, Some(&command), Some(&aloha));
    assert_eq!(rows.len(), 1);
    assert!((rows[0].commanded.unwrap() - 2.0).abs() < 1e-4);
    assert_eq!(rows[0].measured, None);

    let row = JointRow {
        name: "j".into(),
        measured: Some(0.0),
        commanded: Some(1.0),
        limits: Some((0.0, 1.0)),
    };
    assert_eq!(gauge(&row, 5), "●───┃");
    let unknown = JointRow {
        limits: None,
        ..row
    };
    assert_eq!(gauge(&unknown, 5), "");
}

#[test]
fn events_recording_and_help_bar() {
    let mut app = sample_app(true);
    let screen = text(&render(&app, 160, 40));
    assert_shows(
        &screen,
        &[
            "Events (1)",
            "13:05:09 safety_clamp left_joint2: clamped to velocity limit",
            " ● REC ",
            "rdt-aloha_1-test.mcap  12.0 MiB  4521 msgs  2:13",
            "drops 7",
            " Esc E-STOP ",
            "F2 start F3 pause F4 resume F5 stop F6 home F7 reset",
            "F10 quit",
            "Instruction for aloha_1 (Enter sends)",
        ],
    );

    // The list scrolls: with more events than fit, the newest are shown until PgUp.
    for i in 0..60 {
        app.apply(AppEvent::Live(LiveUpdate::Event {
            robot: ROBOT.into(),
            event: event(
                &format!("event number {i}"),
                schemas::messages::Severity::Error,
            ),
        }));
    }
    let screen = text(&render(&app, 160, 40));
    assert!(screen.contains("event number 59"), "{screen}");
    assert!(!screen.contains("event number 20"));
    app.event_scroll = 40;
    let screen = text(&render(&app, 160, 40));
    assert!(screen.contains("event number 19"), "{screen}");
    assert!(!screen.contains("event number 59"));
    assert!(screen.contains("↑40 (PgDn)"));

    app.apply(AppEvent::Recording(RecordingState::Failed(
        "file exists".into(),
    )));
    let screen = text(&render(&app, 160, 40));
    assert_shows(&screen, &["REC FAILED", "file exists"]);
    app.apply(AppEvent::Recording(RecordingState::Off));
    assert_shows(&text(&render(&app, 160, 40)), &["REC off"]);
}

#[test]
fn latched_estop_and_stale_status_are_marked() {
    let mut app = sample_app(true);
    let mut latched = status();
    latched.mode = schemas::messages::Mode::Estop as i32;
    latched.estop_latched = true;
    app.apply(AppEvent::Live(LiveUpdate::Status {
        robot: ROBOT.into(),
        status: Box::new(latched),
    }));
    let buffer = render(&app, 160, 40);
    let screen = text(&buffer);
    assert!(screen.contains("E-STOP LATCHED (F7 reset)"), "{screen}");
    let (x, y) = find(&buffer, "E-STOP LATCHED").unwrap();
    assert_eq!(buffer[(x, y)].bg, Color::Red);
    assert!(!screen.contains("STALE"));

    let later = app.now + Duration::from_secs(3);
    app.tick(later, app.now_ns + 3_000_000_000);
    assert!(text(&render(&app, 160, 40)).contains("STALE"));
}

#[test]
fn picker_and_help_screens() {
    let mut app = sample_app(false);
    app.apply(AppEvent::Live(LiveUpdate::RobotAlive {
        robot: "zz_gone".into(),
        alive: false,
    }));
    app.screen = Screen::Robots;
    let screen = text(&render(&app, 120, 30));
    assert_shows(
        &screen,
        &[
            "Robots: Up/Down, Enter selects, Tab back",
            "* aloha_1",
            "alive",
            "zz_gone",
            "gone",
            "rdt-170m on cpu f32",
            UNTRAINED,
        ],
    );
    app.screen = Screen::Help;
    let screen = text(&render(&app, 120, 30));
    assert_shows(
        &screen,
        &[
            "Keys (F1 or Enter closes)",
            "E-STOP the selected robot (every robot if none is selected)",
            "reset (releases a latched e-stop)",
        ],
    );
}

#[test]
fn empty_app_says_what_is_missing() {
    let app = operator_console::tui::App::new(None);
    let screen = text(&render(&app, 100, 30));
    assert_shows(
        &screen,
        &[
            "no robot selected (Tab)",
            "No robot selected.",
            "no policy service seen",
            "Instruction (select a robot first: Tab)",
        ],
    );
    let preselected = operator_console::tui::App::new(Some("r9".into()));
    let screen = text(&render(&preselected, 100, 30));
    assert_shows(
        &screen,
        &["robot r9 ○", "not seen yet", "(no liveliness token)"],
    );
}

#[test]
fn every_size_draws_and_small_ones_keep_the_estop_hint() {
    let app = sample_app(false);
    for width in [1u16, 10, 40, 59, 60, 61, 80, 100, 133, 200, 300] {
        for height in [1u16, 5, 15, 16, 17, 24, 31, 50, 120] {
            let screen = text(&render(&app, width, height));
            if width >= 60 && height >= 16 {
                assert!(screen.contains("Esc E-STOP"), "{width}x{height}\n{screen}");
            }
        }
    }
    let screen = text(&render(&app, 40, 10));
    assert_shows(&screen, &["terminal too small", "Esc E-STOP"]);
    // 80x24 shows the essentials of every panel.
    let screen = text(&render(&app, 80, 24));
    assert_shows(
        &screen,
        &[
            "RUNNING",
            "RTT",
            "Policy",
            "left_joint1",
            "Events",
            "REC",
            "Esc E-STOP",
        ],
    );
}

#[test]
fn event_lines_do_not_repeat_joint_or_reason() {
    let mut app = sample_app(true);
    let mut e = event(
        "left_joint3: position_limit: requested -3.2",
        schemas::messages::Severity::Warning,
    );
    e.joint = "left_joint3".into();
    e.reason = "position_limit".into();
    app.apply(AppEvent::Live(LiveUpdate::Event {
        robot: ROBOT.into(),
        event: e,
    }));
    let line = app.robots[ROBOT].events.back().unwrap();
    assert_eq!(line.text, "left_joint3: position_limit: requested -3.2");
    // The sample event lacks the joint (added) but says "velocity" already (not added).
    let first = &app.robots[ROBOT].events[0];
    assert_eq!(first.text, "left_joint2: clamped to velocity limit");
}

#[test]
fn a_full_frame_is_cheap_to_draw() {
    let mut app = sample_app(false);
    for i in 0..500 {
        app.apply(AppEvent::Live(LiveUpdate::Event {
            robot: ROBOT.into(),
            event: event(&format!("event {i}"), schemas::messages::Severity::Info),
        }));
    }
    let mut terminal = ratatui::Terminal::new(ratatui::backend::TestBackend::new(200, 60)).unwrap();
    let frames = 200;
    let started = std::time::Instant::now();
    for _ in 0..frames {
        terminal
            .draw(|frame| operator_console::tui::ui::draw(frame, &app))
            .unwrap();
    }
    let per_frame = started.elapsed() / frames;
    eprintln!("draw 200x60 with 500 events: {per_frame:?} per frame");
    // A 20 frames/s loop leaves 50 ms; drawing must be a small part of it even on a busy box.
    assert!(per_frame < Duration::from_millis(10), "{per_frame:?}");
}
