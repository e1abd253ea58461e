//! The operator's terminal UI (the console's default mode).
//!
//! Threads and channels, so that the screen never waits on the network:
//! - Zenoh callbacks ([`crate::live`]) decode samples and push [`AppEvent`]s into a bounded
//!   channel (full: counted and dropped, never blocking a Zenoh thread);
//! - two outbox threads publish what the keys asked for, one for controls (so an e-stop never
//!   queues behind an instruction) and one for instructions, and report back on the same channel;
//! - the draw loop drains the channel into [`App`], draws, and waits for a key at most one frame.
//!
//! The terminal is restored when [`run`] returns, errors or panics (ratatui's panic hook).

pub mod app;
pub mod input;
pub mod ui;

use std::net::SocketAddr;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{self, Receiver, Sender, SyncSender};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use ratatui::crossterm::event::{self, Event};
use schemas::keys::{self, KeyError};
use zenoh::Session;

use crate::commands::{Commander, ControlVerb, Sent};
use crate::foxglove_ws::{FoxgloveLive, FoxgloveWsError};
use crate::live::{LiveError, LiveFeed, Sink};
use crate::record::{record_path, RecordOptions, RecordTarget, Recorder, RecorderHandle};
pub use app::{App, AppEvent, RecordingState, SendFailure};
use input::Action;

/// Capacity of the channel into the draw loop; at 20 frames/s this is seconds of headroom.
pub const INBOX_CAPACITY: usize = 8192;
/// At most this many updates are folded in per frame, so a flood cannot starve the keys.
const MAX_UPDATES_PER_FRAME: usize = 4 * INBOX_CAPACITY;

/// What [`run`] needs besides a session.
#[derive(Debug, Clone)]
pub struct TuiOptions {
    /// Preselected robot (watched before its liveliness token is seen).
    pub robot: Option<String>,
    pub record: RecordTarget,
    /// Serve the live topics to the Foxglove app on this address.
    pub foxglove_ws: Option<SocketAddr>,
    /// Longest wait for a key between two frames.
    pub frame_interval: Duration,
    /// Panics right after the first frame; only for the terminal-restore test.
    #[doc(hidden)]
    pub panic_after_first_frame: bool,
}

impl Default for TuiOptions {
    fn default() -> Self {
        TuiOptions {
            robot: None,
            record: RecordTarget::Off,
            foxglove_ws: None,
            frame_interval: Duration::from_millis(50),
            panic_after_first_frame: false,
        }
    }
}

/// Why the TUI could not run.
#[derive(Debug, thiserror::Error)]
pub enum TuiError {
    #[error("terminal: {0}")]
    Terminal(#[from] std::io::Error),
    #[error(transparent)]
    Robot(#[from] KeyError),
    #[error(transparent)]
    Live(#[from] LiveError),
    #[error(transparent)]
    Foxglove(#[from] FoxgloveWsError),
}

/// Runs the TUI on `session` until the operator quits. Blocking: call it from a plain thread
/// (not from inside an async task).
pub fn run(session: &Session, options: TuiOptions) -> Result<(), TuiError> {
    if let Some(robot) = &options.robot {
        keys::robot_alive(robot)?;
    }
    let (inbox, rx) = Inbox::new(INBOX_CAPACITY);
    let feed = LiveFeed::start(session, inbox.live_sink())?;
    if let Some(robot) = &options.robot {
        feed.watch_robot(robot)?;
    }
    let foxglove = options
        .foxglove_ws
        .map(|addr| FoxgloveLive::start(session, options.robot.as_deref(), addr))
        .transpose()?;
    let outbox = Outbox::spawn(session, &inbox);
    let mut recording = Recording::new(options.record.clone());
    let mut app = App::new(options.robot.clone());

    let mut terminal = TerminalGuard::enter()?;
    let result = (|| -> Result<(), TuiError> {
        let mut first = true;
        while !app.quit {
            pump(&mut app, &rx);
            app.dropped_updates = inbox.dropped();
            recording.follow(session, app.selected.as_deref());
            app.recording = recording.state();
            app.foxglove = foxglove.as_ref().map(FoxgloveLive::stats);
            app.tick(Instant::now(), schemas::time::now_ns());
            terminal.0.draw(|frame| ui::draw(frame, &app))?;
            if first && options.panic_after_first_frame {
                panic!("panic requested by the terminal-restore test");
            }
            first = false;
            if event::poll(options.frame_interval)? {
                loop {
                    if let Event::Key(key) = event::read()? {
                        for action in input::handle_key(&mut app, key) {
                            outbox.submit(action);
                        }
                    }
                    // Resize events need nothing: the next draw lays out for the new size.
                    if app.quit || !event::poll(Duration::ZERO)? {
                        break;
                    }
                }
            }
        }
        Ok(())
    })();
    drop(terminal);
    drop(outbox);
    recording.stop();
    drop(foxglove);
    drop(feed);
    result
}

/// Folds everything waiting in the channel into the App.
pub fn pump(app: &mut App, rx: &Receiver<AppEvent>) {
    for event in rx.try_iter().take(MAX_UPDATES_PER_FRAME) {
        app.apply(event);
    }
}

/// The sending side of the draw loop's channel; never blocks.
#[derive(Clone)]
pub struct Inbox {
    tx: SyncSender<AppEvent>,
    dropped: Arc<AtomicU64>,
}

impl Inbox {
    /// An inbox of `capacity` events and the draw loop's end of it.
    pub fn new(capacity: usize) -> (Inbox, Receiver<AppEvent>) {
        let (tx, rx) = mpsc::sync_channel(capacity);
        let inbox = Inbox {
            tx,
            dropped: Arc::new(AtomicU64::new(0)),
        };
        (inbox, rx)
    }

    /// Queues `event`; a full channel drops it and counts it, so a Zenoh callback never waits
    /// for the draw loop.
    pub fn push(&self, event: AppEvent) {
        if self.tx.try_send(event).is_err() {
            self.dropped.fetch_add(1, Ordering::Relaxed);
        }
    }

    /// The live feed's sink: every update into this inbox.
    pub fn live_sink(&self) -> Sink {
        let inbox = self.clone();
        Arc::new(move |update| inbox.push(AppEvent::Live(update)))
    }

    /// Events dropped because the channel was full.
    pub fn dropped(&self) -> u64 {
        self.dropped.load(Ordering::Relaxed)
    }
}

/// Raw mode and the alternate screen for as long as it lives.
struct TerminalGuard(ratatui::DefaultTerminal);

impl TerminalGuard {
    fn enter() -> std::io::Result<Self> {
        // try_init also installs a panic hook that restores the terminal before the message.
        ratatui::try_init().map(TerminalGuard)
    }
}

impl Drop for TerminalGuard {
    fn drop(&mut self) {
        ratatui::restore();
    }
}

/// Publishes on behalf of the keys, off the draw thread.
struct Outbox {
    controls: Option<Sender<(String, ControlVerb)>>,
    instructions: Option<Sender<(String, String)>>,
    threads: Vec<JoinHandle<()>>,
}

impl Outbox {
    fn spawn(session: &Session, inbox: &Inbox) -> Self {
        let (controls, control_rx) = mpsc::channel::<(String, ControlVerb)>();
        let (instructions, instruction_rx) = mpsc::channel::<(String, String)>();
        let mut threads = Vec::new();
        let (s, i) = (session.clone(), inbox.clone());
        threads.push(std::thread::spawn(move || {
            let mut commander = Commander::new(&s);
            for (robot, verb) in control_rx {
                let result = commander.control(&robot, verb);
                i.push(AppEvent::Sent(failure(result, &robot, verb.label())));
            }
        }));
        let (s, i) = (session.clone(), inbox.clone());
        threads.push(std::thread::spawn(move || {
            let mut commander = Commander::new(&s);
            for (robot, text) in instruction_rx {
                let result = commander.instruction(&robot, &text);
                i.push(AppEvent::Sent(failure(result, &robot, "instruction")));
            }
        }));
        Outbox {
            controls: Some(controls),
            instructions: Some(instructions),
            threads,
        }
    }

    fn submit(&self, action: Action) {
        // The threads only end when the Outbox is dropped, so the sends cannot fail before.
        match action {
            Action::Control { robot, verb } => {
                if let Some(tx) = &self.controls {
                    let _ = tx.send((robot, verb));
                }
            }
            Action::Instruction { robot, text } => {
                if let Some(tx) = &self.instructions {
                    let _ = tx.send((robot, text));
                }
            }
        }
    }
}

fn failure(
    result: Result<Sent, crate::commands::CommandError>,
    robot: &str,
    what: &str,
) -> Result<Sent, SendFailure> {
    result.map_err(|e| SendFailure {
        robot: robot.to_string(),
        what: what.to_string(),
        error: e.to_string(),
    })
}

impl Drop for Outbox {
    fn drop(&mut self) {
        // Closing the channels ends the threads once what is queued (an e-stop) has gone out.
        self.controls.take();
        self.instructions.take();
        for thread in self.threads.drain(..) {
            let _ = thread.join();
        }
    }
}

/// The recording that follows the selected robot. The recorder subscribes on the same session
/// the outbox publishes on, so the console's own instructions and controls are recorded too.
struct Recording {
    target: RecordTarget,
    robot: Option<String>,
    handle: Option<RecorderHandle>,
    failed: Option<String>,
    started: u32,
}

impl Recording {
    fn new(target: RecordTarget) -> Self {
        Recording {
            target,
            robot: None,
            handle: None,
            failed: None,
            started: 0,
        }
    }

    /// Starts a recording for `selected`, or a new file when the selection changed.
    fn follow(&mut self, session: &Session, selected: Option<&str>) {
        if self.target == RecordTarget::Off || selected == self.robot.as_deref() {
            return;
        }
        let Some(robot) = selected else { return };
        self.stop();
        self.robot = Some(robot.to_string());
        let path = record_path(&self.target, robot, self.started, schemas::time::now_ns());
        let mut options = RecordOptions::new(robot, path);
        options
            .metadata
            .insert("recorded_by".into(), "operator-console tui".into());
        match Recorder::start(session, options) {
            Ok(handle) => {
                self.handle = Some(handle);
                self.started += 1;
            }
            Err(e) => self.failed = Some(e.to_string()),
        }
    }

    fn state(&self) -> RecordingState {
        match (&self.target, &self.handle, &self.failed) {
            (RecordTarget::Off, _, _) => RecordingState::Off,
            (_, Some(handle), _) => RecordingState::Active(handle.stats()),
            (_, None, Some(why)) => RecordingState::Failed(why.clone()),
            (_, None, None) => RecordingState::Waiting,
        }
    }

    fn stop(&mut self) {
        self.failed = None;
        if let Some(handle) = self.handle.take() {
            if let Err(e) = handle.stop() {
                tracing::error!("closing the recording: {e}");
            }
        }
    }
}
