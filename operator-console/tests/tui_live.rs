//! The TUI's data path over real Zenoh: discovery by liveliness, decoded updates into the App,
//! bad samples counted, and what the console sends recorded by a recorder on its session.

mod tui_common;

use std::sync::mpsc;
use std::time::{Duration, Instant};

use operator_console::commands::{Commander, ControlVerb};
use operator_console::live::LiveFeed;
use operator_console::record::reader::{read_all, FileRecord};
use operator_console::record::{RecordOptions, Recorder};
use operator_console::tui::{pump, App, AppEvent, Inbox};
use operator_console::zenoh_config;
use schemas::codec;
use schemas::keys;
use schemas::messages::{AgentStatus, Instruction, Mode, PolicyStatus};
use schemas::transport::ZenohSettings;
use zenoh::{Session, Wait};

fn open(listen: Option<u16>, connect: &[u16]) -> Session {
    zenoh_config::open(&ZenohSettings::loopback(listen, connect)).unwrap()
}

/// Pumps the channel into the App until `done` holds.
fn until(app: &mut App, rx: &mpsc::Receiver<AppEvent>, what: &str, done: impl Fn(&App) -> bool) {
    let deadline = Instant::now() + Duration::from_secs(10);
    while !done(app) {
        assert!(
            Instant::now() < deadline,
            "timed out waiting for {what}: {app:#?}"
        );
        std::thread::sleep(Duration::from_millis(20));
        pump(app, rx);
    }
}

#[test]
fn discovery_status_and_bad_samples_reach_the_app() {
    let console = open(Some(27641), &[]);
    let agent = open(None, &[27641]);
    let (tx, rx) = mpsc::sync_channel(1024);
    let feed = LiveFeed::start(
        &console,
        std::sync::Arc::new(move |u| {
            let _ = tx.try_send(AppEvent::Live(u));
        }),
    )
    .unwrap();
    let mut app = App::new(None);

    let robot_token = agent
        .liveliness()
        .declare_token(keys::robot_alive("r1").unwrap())
        .wait()
        .unwrap();
    let _policy_token = agent
        .liveliness()
        .declare_token(keys::policy_alive("gpu-0").unwrap())
        .wait()
        .unwrap();
    until(&mut app, &rx, "discovery", |a| {
        a.selected.as_deref() == Some("r1") && a.policies.get("gpu-0").is_some_and(|p| p.alive)
    });

    // Subscriptions follow discovery; publish until they have propagated.
    let mut status = tui_common::status();
    status.mode = Mode::Homing as i32;
    let policy = tui_common::policy(false);
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        agent
            .put(keys::status("r1").unwrap(), codec::encode(&status))
            .encoding(codec::encoding::<AgentStatus>())
            .wait()
            .unwrap();
        agent
            .put(
                keys::policy_status("gpu-0").unwrap(),
                codec::encode(&policy),
            )
            .encoding(codec::encoding::<PolicyStatus>())
            .wait()
            .unwrap();
        std::thread::sleep(Duration::from_millis(50));
        pump(&mut app, &rx);
        let robot = &app.robots["r1"];
        if robot.status.is_some() && app.policies["gpu-0"].status.is_some() {
            break;
        }
        assert!(Instant::now() < deadline, "{app:#?}");
    }
    let robot = &app.robots["r1"];
    assert_eq!(robot.status.as_ref().unwrap().mode(), Mode::Homing);
    assert_eq!(robot.embodiment.as_ref().unwrap().name, "agilex_aloha");
    assert!(!app.policies["gpu-0"].status.as_ref().unwrap().trained);

    // Bytes that are not the key's type are counted by reason, never applied.
    agent
        .put(keys::status("r1").unwrap(), vec![0xff, 0xff, 0xff])
        .encoding(codec::encoding::<AgentStatus>())
        .wait()
        .unwrap();
    agent
        .put(keys::events("r1").unwrap(), b"hello".to_vec())
        .wait()
        .unwrap();
    until(&mut app, &rx, "two rejections", |a| {
        a.rejected.get("malformed") == Some(&1) && a.rejected.get("wrong_type") == Some(&1)
    });
    assert_eq!(
        app.robots["r1"].status.as_ref().unwrap().mode(),
        Mode::Homing
    );

    // The token going away marks the robot gone but keeps what is known.
    drop(robot_token);
    until(&mut app, &rx, "robot gone", |a| !a.robots["r1"].alive);
    assert!(app.robots["r1"].status.is_some());
    assert_eq!(app.selected.as_deref(), Some("r1"));

    // A preselected robot is watched before any token: its events arrive.
    feed.watch_robot("quiet").unwrap();
    assert!(feed.watch_robot("not/valid").is_err());
    let event = tui_common::event("watched", schemas::messages::Severity::Info);
    let deadline = Instant::now() + Duration::from_secs(10);
    while app.robots.get("quiet").is_none_or(|r| r.events.is_empty()) {
        assert!(Instant::now() < deadline);
        agent
            .put(keys::events("quiet").unwrap(), codec::encode(&event))
            .encoding(codec::encoding::<schemas::messages::Event>())
            .wait()
            .unwrap();
        std::thread::sleep(Duration::from_millis(50));
        pump(&mut app, &rx);
    }
    assert!(app.robots["quiet"].events[0].text.contains("watched"));
}

#[test]
fn a_full_channel_drops_updates_instead_of_blocking_zenoh() {
    let console = open(Some(27642), &[]);
    let agent = open(None, &[27642]);
    // The TUI's own inbox with one slot that nobody drains: the callbacks must still return.
    let (inbox, rx) = Inbox::new(1);
    let feed = LiveFeed::start(&console, inbox.live_sink()).unwrap();
    feed.watch_robot("r1").unwrap();
    let status = tui_common::status();
    let started = Instant::now();
    while inbox.dropped() < 100 {
        assert!(started.elapsed() < Duration::from_secs(20));
        agent
            .put(keys::status("r1").unwrap(), codec::encode(&status))
            .encoding(codec::encoding::<AgentStatus>())
            .wait()
            .unwrap();
    }
    assert!(rx.try_recv().is_ok(), "the one slot holds an update");
}

#[test]
fn what_the_console_sends_is_recorded_from_its_own_session() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("sent.mcap");
    let console = open(Some(27643), &[]);
    let recorder = Recorder::start(&console, RecordOptions::new("r1", &path)).unwrap();
    let mut commander = Commander::new(&console);
    let sent = commander.instruction("r1", "stack the cups").unwrap();
    commander.control("r1", ControlVerb::Pause).unwrap();
    let deadline = Instant::now() + Duration::from_secs(5);
    while recorder.stats().received < 2 {
        assert!(Instant::now() < deadline, "{:?}", recorder.stats());
        std::thread::sleep(Duration::from_millis(20));
    }
    recorder.stop().unwrap();

    let (records, _) = read_all(&path).unwrap();
    let messages: Vec<_> = records
        .iter()
        .filter_map(|r| match r {
            FileRecord::Message(m) => Some(m),
            _ => None,
        })
        .collect();
    assert_eq!(messages.len(), 2, "exactly the two sent messages");
    let instruction = messages
        .iter()
        .find(|m| m.channel.topic == "rdt/r1/instruction")
        .unwrap();
    assert_eq!(&instruction.data[..], &sent.payload[..]);
    let decoded: Instruction = codec::decode_bytes(&instruction.data).unwrap();
    assert_eq!(decoded.text, "stack the cups");
    assert!(messages.iter().any(|m| m.channel.topic == "rdt/r1/control"));
}
