//! Key handling: the e-stop from every screen and mid-typing, controls, typing, navigation.

mod tui_common;

use operator_console::commands::{ControlVerb, Sent};
use operator_console::live::LiveUpdate;
use operator_console::tui::app::Screen;
use operator_console::tui::input::{handle_key, Action};
use operator_console::tui::{App, AppEvent, SendFailure};
use ratatui::crossterm::event::{KeyCode, KeyEvent, KeyEventKind, KeyEventState, KeyModifiers};
use schemas::messages::Severity;
use tui_common::{sample_app, ROBOT};

fn key(code: KeyCode) -> KeyEvent {
    KeyEvent::new(code, KeyModifiers::NONE)
}

fn ctrl(c: char) -> KeyEvent {
    KeyEvent::new(KeyCode::Char(c), KeyModifiers::CONTROL)
}

fn type_text(app: &mut App, text: &str) {
    for c in text.chars() {
        assert!(handle_key(app, key(KeyCode::Char(c))).is_empty());
    }
}

fn estop(robot: &str) -> Action {
    Action::Control {
        robot: robot.into(),
        verb: ControlVerb::Estop,
    }
}

#[test]
fn esc_estops_from_every_screen_and_while_typing() {
    for screen in [Screen::Dashboard, Screen::Robots, Screen::Help] {
        let mut app = sample_app(true);
        app.screen = screen;
        if screen == Screen::Dashboard {
            type_text(&mut app, "pour wat");
        }
        let actions = handle_key(&mut app, key(KeyCode::Esc));
        assert_eq!(actions, vec![estop(ROBOT)], "{screen:?}");
        // Nothing else changes: the screen stays, the half-typed text survives.
        assert_eq!(app.screen, screen);
        if screen == Screen::Dashboard {
            assert_eq!(app.input, "pour wat");
        }
        let notice = app.notice.clone().unwrap();
        assert_eq!(notice.severity, Severity::Error);
        assert!(notice.text.contains("E-STOP"), "{notice:?}");
        assert!(!app.quit);
    }
}

#[test]
fn esc_without_a_selection_stops_every_known_robot() {
    let mut app = App::new(None);
    assert!(handle_key(&mut app, key(KeyCode::Esc)).is_empty());
    assert!(app
        .notice
        .as_ref()
        .unwrap()
        .text
        .contains("nothing was sent"));

    for robot in ["b", "a"] {
        app.apply(AppEvent::Live(LiveUpdate::RobotAlive {
            robot: robot.into(),
            alive: false,
        }));
    }
    assert_eq!(app.selected, None, "a dead robot is not auto-selected");
    assert_eq!(
        handle_key(&mut app, key(KeyCode::Esc)),
        vec![estop("a"), estop("b")]
    );
}

#[test]
fn function_keys_send_controls_from_every_screen() {
    let expected = [
        (2, ControlVerb::Start),
        (3, ControlVerb::Pause),
        (4, ControlVerb::Resume),
        (5, ControlVerb::Stop),
        (6, ControlVerb::Home),
        (7, ControlVerb::Reset),
    ];
    for screen in [Screen::Dashboard, Screen::Robots, Screen::Help] {
        for (f, verb) in expected {
            let mut app = sample_app(true);
            app.screen = screen;
            let actions = handle_key(&mut app, key(KeyCode::F(f)));
            assert_eq!(
                actions,
                vec![Action::Control {
                    robot: ROBOT.into(),
                    verb
                }],
                "F{f} on {screen:?}"
            );
        }
    }
    let mut nobody = App::new(None);
    assert!(handle_key(&mut nobody, key(KeyCode::F(5))).is_empty());
    assert_eq!(nobody.notice.unwrap().severity, Severity::Warning);
}

#[test]
fn typing_and_enter_send_an_instruction() {
    let mut app = sample_app(true);
    assert!(
        handle_key(&mut app, key(KeyCode::Enter)).is_empty(),
        "empty line"
    );
    type_text(&mut app, "  pour water into the cupX");
    handle_key(&mut app, key(KeyCode::Backspace));
    let actions = handle_key(&mut app, key(KeyCode::Enter));
    assert_eq!(
        actions,
        vec![Action::Instruction {
            robot: ROBOT.into(),
            text: "pour water into the cup".into()
        }]
    );
    assert_eq!(app.input, "");
    // q and other letters are text on the dashboard, not commands.
    type_text(&mut app, "quit");
    assert!(!app.quit);
    assert_eq!(app.input, "quit");
    handle_key(&mut app, ctrl('u'));
    assert_eq!(app.input, "");

    // History: Up recalls the last sent instruction, Down returns to an empty line.
    type_text(&mut app, "wipe the table");
    handle_key(&mut app, key(KeyCode::Enter));
    handle_key(&mut app, key(KeyCode::Up));
    assert_eq!(app.input, "wipe the table");
    handle_key(&mut app, key(KeyCode::Up));
    assert_eq!(app.input, "pour water into the cup");
    handle_key(&mut app, key(KeyCode::Down));
    assert_eq!(app.input, "wipe the table");
    handle_key(&mut app, key(KeyCode::Down));
    assert_eq!(app.input, "");

    let mut nobody = App::new(None);
    type_text(&mut nobody, "hello");
    assert!(handle_key(&mut nobody, key(KeyCode::Enter)).is_empty());
    assert_eq!(nobody.input, "hello", "kept until a robot is selected");
}

#[test]
fn picker_selects_a_robot_and_help_toggles() {
    let mut app = sample_app(true);
    app.apply(AppEvent::Live(LiveUpdate::RobotAlive {
        robot: "zeta".into(),
        alive: true,
    }));
    assert_eq!(
        app.selected.as_deref(),
        Some(ROBOT),
        "first one stays selected"
    );
    handle_key(&mut app, key(KeyCode::Tab));
    assert_eq!(app.screen, Screen::Robots);
    assert_eq!(app.picker, 0);
    // Letters navigate (j/k) or do nothing here; they never reach the instruction line.
    handle_key(&mut app, key(KeyCode::Char('j')));
    handle_key(&mut app, key(KeyCode::Down));
    assert_eq!(app.picker, 1, "clamped to the last robot");
    assert_eq!(app.input, "");
    assert!(handle_key(&mut app, key(KeyCode::Enter)).is_empty());
    assert_eq!(app.selected.as_deref(), Some("zeta"));
    assert_eq!(app.screen, Screen::Dashboard);
    assert_eq!(
        handle_key(&mut app, key(KeyCode::Esc)),
        vec![estop("zeta")],
        "the e-stop follows the selection"
    );

    handle_key(&mut app, key(KeyCode::F(1)));
    assert_eq!(app.screen, Screen::Help);
    handle_key(&mut app, key(KeyCode::Enter));
    assert_eq!(app.screen, Screen::Dashboard);
    handle_key(&mut app, key(KeyCode::F(1)));
    handle_key(&mut app, key(KeyCode::F(1)));
    assert_eq!(app.screen, Screen::Dashboard);
}

#[test]
fn quit_keys_and_key_releases() {
    for quit in [key(KeyCode::F(10)), ctrl('c')] {
        let mut app = sample_app(true);
        app.screen = Screen::Robots;
        assert!(handle_key(&mut app, quit).is_empty());
        assert!(app.quit);
    }
    let mut app = sample_app(true);
    let release = KeyEvent {
        code: KeyCode::Esc,
        modifiers: KeyModifiers::NONE,
        kind: KeyEventKind::Release,
        state: KeyEventState::NONE,
    };
    assert!(handle_key(&mut app, release).is_empty(), "only presses act");
    let mut app = sample_app(true);
    handle_key(&mut app, key(KeyCode::PageUp));
    assert_eq!(app.event_scroll, 5);
    handle_key(&mut app, key(KeyCode::PageDown));
    handle_key(&mut app, key(KeyCode::PageDown));
    assert_eq!(app.event_scroll, 0);
}

#[test]
fn send_results_become_notices_and_event_lines() {
    let mut app = sample_app(true);
    let sent = |matched| Sent {
        robot: ROBOT.into(),
        key: format!("rdt/{ROBOT}/control"),
        encoding: schemas::codec::encoding::<schemas::messages::Control>(),
        payload: vec![],
        matched,
        description: "E-STOP".into(),
    };
    app.apply(AppEvent::Sent(Ok(sent(true))));
    assert_eq!(app.notice.as_ref().unwrap().severity, Severity::Info);
    app.apply(AppEvent::Sent(Ok(sent(false))));
    let notice = app.notice.clone().unwrap();
    assert_eq!(notice.severity, Severity::Warning);
    assert!(notice.text.contains("no agent is listening"), "{notice:?}");
    app.apply(AppEvent::Sent(Err(SendFailure {
        robot: ROBOT.into(),
        what: "instruction".into(),
        error: "zenoh down".into(),
    })));
    assert_eq!(app.notice.as_ref().unwrap().severity, Severity::Error);
    let events = &app.robots[ROBOT].events;
    assert_eq!(events.len(), 4, "1 agent event + 3 console lines");
    assert_eq!(events.back().unwrap().kind, "send_failed");
}
