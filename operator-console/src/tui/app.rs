//! The TUI's state: everything the screen shows, updated only by [`App::apply`] (data from the
//! network, arriving over a channel) and by key handling ([`super::input`]). Drawing reads it.

use std::collections::{BTreeMap, VecDeque};
use std::time::{Duration, Instant};

use schemas::embodiment::Embodiment;
use schemas::messages::{AgentStatus, Event, JointCommand, JointState, PolicyStatus, Severity};

use crate::commands::Sent;
use crate::foxglove_ws::LiveViewStats;
use crate::live::LiveUpdate;
use crate::record::RecordStats;

/// How many events each robot keeps for the scrolling list.
pub const EVENT_HISTORY: usize = 500;
/// A status older than this is shown as stale.
pub const STALE_AFTER: Duration = Duration::from_secs(2);

/// Everything that changes the App besides keys; producers push these into the TUI's channel.
#[derive(Debug, Clone)]
pub enum AppEvent {
    Live(LiveUpdate),
    /// A message the console published, or why it could not.
    Sent(Result<Sent, SendFailure>),
    Recording(RecordingState),
    Foxglove(LiveViewStats),
}

/// A publish that failed, as the outbox reports it.
#[derive(Debug, Clone, PartialEq)]
pub struct SendFailure {
    pub robot: String,
    pub what: String,
    pub error: String,
}

/// What the recorder is doing, as the recording line shows it.
#[derive(Debug, Clone)]
pub enum RecordingState {
    Off,
    /// Waiting for a robot to be selected (a recording is per robot).
    Waiting,
    Active(RecordStats),
    Failed(String),
}

/// Which full-screen view is up. The e-stop key works on all of them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Screen {
    Dashboard,
    Robots,
    Help,
}

/// Where an event line came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Origin {
    /// Published by the agent on `rdt/<robot>/events`.
    Agent,
    /// Something this console did (sent a command, or failed to).
    Console,
}

/// One line of a robot's event list.
#[derive(Debug, Clone, PartialEq)]
pub struct EventLine {
    pub stamp_ns: u64,
    pub severity: Severity,
    pub origin: Origin,
    /// Event kind (`safety_clamp`, ...) or, for console lines, `sent`/`send_failed`.
    pub kind: String,
    pub text: String,
}

/// What the console knows about one robot.
#[derive(Debug, Clone, Default)]
pub struct RobotView {
    pub alive: bool,
    pub status: Option<AgentStatus>,
    pub status_at: Option<Instant>,
    pub joints: Option<JointState>,
    pub command: Option<JointCommand>,
    /// The built-in embodiment named by the status, for joint limits and units.
    pub embodiment: Option<Embodiment>,
    pub events: VecDeque<EventLine>,
}

/// What the console knows about one policy service.
#[derive(Debug, Clone, Default)]
pub struct PolicyView {
    pub alive: bool,
    pub status: Option<PolicyStatus>,
    pub status_at: Option<Instant>,
}

/// A one-line message at the bottom of the screen.
#[derive(Debug, Clone, PartialEq)]
pub struct Notice {
    pub severity: Severity,
    pub text: String,
}

/// The whole state of the TUI.
#[derive(Debug)]
pub struct App {
    pub robots: BTreeMap<String, RobotView>,
    pub policies: BTreeMap<String, PolicyView>,
    pub selected: Option<String>,
    pub screen: Screen,
    /// Highlighted row of the robot picker.
    pub picker: usize,
    /// The instruction being typed.
    pub input: String,
    /// Sent instructions, oldest first, for Up/Down recall.
    pub history: Vec<String>,
    pub history_pos: Option<usize>,
    /// Event-list lines scrolled up from the newest.
    pub event_scroll: usize,
    pub recording: RecordingState,
    pub foxglove: Option<LiveViewStats>,
    pub notice: Option<Notice>,
    /// Samples the live feed could not decode, by reason.
    pub rejected: BTreeMap<String, u64>,
    /// Updates dropped because the TUI's channel was full.
    pub dropped_updates: u64,
    pub now: Instant,
    /// Wall clock at `now`, for event ages.
    pub now_ns: u64,
    pub quit: bool,
}

impl App {
    /// A fresh App; `robot` preselects a robot before it is discovered.
    pub fn new(robot: Option<String>) -> Self {
        let mut robots = BTreeMap::new();
        if let Some(robot) = &robot {
            robots.insert(robot.clone(), RobotView::default());
        }
        App {
            robots,
            policies: BTreeMap::new(),
            selected: robot,
            screen: Screen::Dashboard,
            picker: 0,
            input: String::new(),
            history: Vec::new(),
            history_pos: None,
            event_scroll: 0,
            recording: RecordingState::Off,
            foxglove: None,
            notice: None,
            rejected: BTreeMap::new(),
            dropped_updates: 0,
            now: Instant::now(),
            now_ns: schemas::time::now_ns(),
            quit: false,
        }
    }

    /// Advances the clocks used for staleness and ages.
    pub fn tick(&mut self, now: Instant, now_ns: u64) {
        self.now = now;
        self.now_ns = now_ns;
    }

    /// The selected robot's view, if a robot is selected.
    pub fn robot(&self) -> Option<(&str, &RobotView)> {
        let name = self.selected.as_deref()?;
        self.robots.get(name).map(|view| (name, view))
    }

    /// The policy service the selected robot used last, else the first one known.
    pub fn active_policy(&self) -> Option<(&str, &PolicyView)> {
        let last = self
            .robot()
            .and_then(|(_, r)| r.status.as_ref())
            .map(|s| s.last_service_id.as_str())
            .filter(|s| !s.is_empty());
        if let Some((name, view)) = last.and_then(|l| self.policies.get_key_value(l)) {
            return Some((name.as_str(), view));
        }
        self.policies.iter().next().map(|(n, v)| (n.as_str(), v))
    }

    /// Whether the status is older than [`STALE_AFTER`] (or never came).
    pub fn is_stale(&self, at: Option<Instant>) -> bool {
        at.is_none_or(|at| self.now.saturating_duration_since(at) > STALE_AFTER)
    }

    /// Robot names in picker order.
    pub fn robot_names(&self) -> Vec<String> {
        self.robots.keys().cloned().collect()
    }

    pub fn set_notice(&mut self, severity: Severity, text: impl Into<String>) {
        self.notice = Some(Notice {
            severity,
            text: text.into(),
        });
    }

    /// Folds one update into the state.
    pub fn apply(&mut self, event: AppEvent) {
        match event {
            AppEvent::Live(update) => self.apply_live(update),
            AppEvent::Sent(Ok(sent)) => {
                let (severity, text) = if sent.matched {
                    (
                        Severity::Info,
                        format!("{} to {}", sent.description, sent.robot),
                    )
                } else {
                    (
                        Severity::Warning,
                        format!(
                            "{} to {}, but no agent is listening on {}",
                            sent.description, sent.robot, sent.key
                        ),
                    )
                };
                self.console_line(&sent.robot, severity, "sent", &text);
                self.set_notice(severity, format!("sent {text}"));
            }
            AppEvent::Sent(Err(failure)) => {
                let text = format!(
                    "could not send {} to {}: {}",
                    failure.what, failure.robot, failure.error
                );
                self.console_line(&failure.robot, Severity::Error, "send_failed", &text);
                self.set_notice(Severity::Error, text);
            }
            AppEvent::Recording(state) => self.recording = state,
            AppEvent::Foxglove(stats) => self.foxglove = Some(stats),
        }
    }

    fn apply_live(&mut self, update: LiveUpdate) {
        let now = self.now;
        match update {
            LiveUpdate::RobotAlive { robot, alive } => {
                self.robots.entry(robot.clone()).or_default().alive = alive;
                // The first robot that shows up is selected, so a lone robot needs no picking.
                if self.selected.is_none() && alive {
                    self.selected = Some(robot);
                }
            }
            LiveUpdate::PolicyAlive { service, alive } => {
                self.policies.entry(service).or_default().alive = alive;
            }
            LiveUpdate::Status { robot, status } => {
                let view = self.robots.entry(robot).or_default();
                let named = view.embodiment.as_ref().map(|e| e.name.as_str());
                if !status.embodiment.is_empty() && named != Some(status.embodiment.as_str()) {
                    // Only built-in names are resolved: a remote peer must not make us read files.
                    view.embodiment = Embodiment::builtin(&status.embodiment).ok();
                }
                view.status = Some(*status);
                view.status_at = Some(now);
            }
            LiveUpdate::Event { robot, event } => {
                let view = self.robots.entry(robot).or_default();
                push_event(&mut view.events, agent_line(&event));
            }
            LiveUpdate::Joints { robot, state } => {
                self.robots.entry(robot).or_default().joints = Some(state);
            }
            LiveUpdate::Command { robot, command } => {
                self.robots.entry(robot).or_default().command = Some(command);
            }
            LiveUpdate::Policy { service, status } => {
                let view = self.policies.entry(service).or_default();
                view.status = Some(*status);
                view.status_at = Some(now);
            }
            LiveUpdate::Rejected { reason, .. } => {
                *self.rejected.entry(reason.to_string()).or_default() += 1;
            }
        }
    }

    /// Adds a console line to a robot's event list.
    pub fn console_line(&mut self, robot: &str, severity: Severity, kind: &str, text: &str) {
        let stamp_ns = self.now_ns;
        let view = self.robots.entry(robot.to_string()).or_default();
        push_event(
            &mut view.events,
            EventLine {
                stamp_ns,
                severity,
                origin: Origin::Console,
                kind: kind.to_string(),
                text: text.to_string(),
            },
        );
    }
}

fn agent_line(event: &Event) -> EventLine {
    let kind = event.kind().as_str_name();
    let kind = kind
        .strip_prefix("EVENT_KIND_")
        .unwrap_or(kind)
        .to_ascii_lowercase();
    // Agents often name the joint and reason in the message already; add them only if not.
    let mut text = event.message.clone();
    if !event.joint.is_empty() && !text.contains(&event.joint) {
        text = format!("{}: {text}", event.joint);
    }
    if !event.reason.is_empty() && !text.contains(&event.reason) {
        text = format!("{text} ({})", event.reason);
    }
    EventLine {
        stamp_ns: event.header.as_ref().map_or(0, |h| h.stamp_ns),
        severity: event.severity(),
        origin: Origin::Agent,
        kind,
        text,
    }
}

fn push_event(events: &mut VecDeque<EventLine>, line: EventLine) {
    if events.len() == EVENT_HISTORY {
        events.pop_front();
    }
    events.push_back(line);
}
