//! Keys to state changes and [`Action`]s. The bindings, in one table the help screen also shows:
//! function keys and Esc work the same on every screen and while typing, so the e-stop is one
//! key press away whatever the operator was doing.

use ratatui::crossterm::event::{KeyCode, KeyEvent, KeyEventKind, KeyModifiers};
use schemas::messages::Severity;

use super::app::{App, Screen};
use crate::commands::ControlVerb;

/// The e-stop key: Esc, the key every operator reaches for first. It latches the agent's
/// e-stop; F7 (reset) releases it.
pub const ESTOP_KEY: KeyCode = KeyCode::Esc;

/// A message the event loop must publish.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Action {
    Instruction { robot: String, text: String },
    Control { robot: String, verb: ControlVerb },
}

/// Function-key control bindings (key, verb), in help-bar order.
pub const CONTROL_KEYS: &[(KeyCode, ControlVerb)] = &[
    (KeyCode::F(2), ControlVerb::Start),
    (KeyCode::F(3), ControlVerb::Pause),
    (KeyCode::F(4), ControlVerb::Resume),
    (KeyCode::F(5), ControlVerb::Stop),
    (KeyCode::F(6), ControlVerb::Home),
    (KeyCode::F(7), ControlVerb::Reset),
];

/// Key labels and what they do, for the help screen.
pub const HELP: &[(&str, &str)] = &[
    (
        "Esc",
        "E-STOP the selected robot (every robot if none is selected)",
    ),
    ("F2", "start"),
    ("F3", "pause"),
    ("F4", "resume"),
    ("F5", "stop"),
    ("F6", "home"),
    ("F7", "reset (releases a latched e-stop)"),
    ("Enter", "send the typed instruction (robot picker: select)"),
    ("Up/Down", "instruction history (robot picker: move)"),
    ("Ctrl+U", "clear the instruction line"),
    ("PgUp/PgDn", "scroll the event list"),
    ("Tab", "robot picker"),
    ("F1", "this help"),
    ("F10, Ctrl+C", "quit"),
];

/// Applies one key to the App and returns what must be published.
pub fn handle_key(app: &mut App, key: KeyEvent) -> Vec<Action> {
    if key.kind == KeyEventKind::Release {
        return Vec::new();
    }
    let ctrl = key.modifiers.contains(KeyModifiers::CONTROL);
    // Keys that mean the same on every screen come first.
    match key.code {
        ESTOP_KEY => return estop(app),
        KeyCode::F(10) => {
            app.quit = true;
            return Vec::new();
        }
        KeyCode::Char('c') if ctrl => {
            app.quit = true;
            return Vec::new();
        }
        KeyCode::F(1) => {
            app.screen = if app.screen == Screen::Help {
                Screen::Dashboard
            } else {
                Screen::Help
            };
            return Vec::new();
        }
        KeyCode::Tab => {
            app.screen = if app.screen == Screen::Robots {
                Screen::Dashboard
            } else {
                open_picker(app);
                Screen::Robots
            };
            return Vec::new();
        }
        KeyCode::PageUp => {
            app.event_scroll = app.event_scroll.saturating_add(5);
            return Vec::new();
        }
        KeyCode::PageDown => {
            app.event_scroll = app.event_scroll.saturating_sub(5);
            return Vec::new();
        }
        _ => {}
    }
    if let Some((_, verb)) = CONTROL_KEYS.iter().find(|(code, _)| *code == key.code) {
        return control(app, *verb);
    }
    match app.screen {
        Screen::Dashboard => dashboard_key(app, key, ctrl),
        Screen::Robots => {
            picker_key(app, key);
            Vec::new()
        }
        Screen::Help => {
            if matches!(key.code, KeyCode::Enter | KeyCode::Char('q')) {
                app.screen = Screen::Dashboard;
            }
            Vec::new()
        }
    }
}

/// E-stop goes to the selected robot, or to every robot the console knows when none is.
fn estop(app: &mut App) -> Vec<Action> {
    let targets = match &app.selected {
        Some(robot) => vec![robot.clone()],
        None => app.robot_names(),
    };
    if targets.is_empty() {
        app.set_notice(Severity::Error, "E-STOP: no robot known, nothing was sent");
        return Vec::new();
    }
    app.set_notice(
        Severity::Error,
        format!("E-STOP sent to {}", targets.join(", ")),
    );
    targets
        .into_iter()
        .map(|robot| Action::Control {
            robot,
            verb: ControlVerb::Estop,
        })
        .collect()
}

fn control(app: &mut App, verb: ControlVerb) -> Vec<Action> {
    match app.selected.clone() {
        Some(robot) => {
            app.set_notice(
                Severity::Info,
                format!("sending {} to {robot}", verb.label()),
            );
            vec![Action::Control { robot, verb }]
        }
        None => {
            app.set_notice(
                Severity::Warning,
                format!("{}: select a robot first (Tab)", verb.label()),
            );
            Vec::new()
        }
    }
}

fn dashboard_key(app: &mut App, key: KeyEvent, ctrl: bool) -> Vec<Action> {
    match key.code {
        KeyCode::Enter => return send_instruction(app),
        KeyCode::Backspace => {
            app.input.pop();
        }
        KeyCode::Char('u') if ctrl => app.input.clear(),
        KeyCode::Up => recall(app, -1),
        KeyCode::Down => recall(app, 1),
        KeyCode::Char(c) if !ctrl => {
            app.input.push(c);
            app.history_pos = None;
        }
        _ => {}
    }
    Vec::new()
}

fn send_instruction(app: &mut App) -> Vec<Action> {
    let text = app.input.trim().to_string();
    if text.is_empty() {
        return Vec::new();
    }
    let Some(robot) = app.selected.clone() else {
        app.set_notice(Severity::Warning, "select a robot first (Tab)");
        return Vec::new();
    };
    app.input.clear();
    app.history_pos = None;
    if app.history.last() != Some(&text) {
        app.history.push(text.clone());
    }
    app.set_notice(Severity::Info, format!("sending instruction to {robot}"));
    vec![Action::Instruction { robot, text }]
}

fn recall(app: &mut App, step: isize) {
    if app.history.is_empty() {
        return;
    }
    let last = app.history.len() - 1;
    let pos = match (app.history_pos, step < 0) {
        (None, true) => Some(last),
        (None, false) => None,
        (Some(p), true) => Some(p.saturating_sub(1)),
        (Some(p), false) if p < last => Some(p + 1),
        (Some(_), false) => None,
    };
    app.history_pos = pos;
    app.input = pos.map(|p| app.history[p].clone()).unwrap_or_default();
}

fn open_picker(app: &mut App) {
    let names = app.robot_names();
    app.picker = app
        .selected
        .as_ref()
        .and_then(|s| names.iter().position(|n| n == s))
        .unwrap_or(0);
}

fn picker_key(app: &mut App, key: KeyEvent) {
    let names = app.robot_names();
    match key.code {
        KeyCode::Up | KeyCode::Char('k') => app.picker = app.picker.saturating_sub(1),
        KeyCode::Down | KeyCode::Char('j') => {
            app.picker = (app.picker + 1).min(names.len().saturating_sub(1))
        }
        KeyCode::Enter => {
            if let Some(name) = names.get(app.picker) {
                app.selected = Some(name.clone());
                app.event_scroll = 0;
                app.set_notice(Severity::Info, format!("robot {name} selected"));
            }
            app.screen = Screen::Dashboard;
        }
        _ => {}
    }
}
