//! The console's live picture of the system: who is alive and what they report.
//!
//! Robots and policy services are discovered from their liveliness tokens; for each one seen (or
//! named up front) the feed subscribes that robot's status, events, joint state and command, or
//! that service's status. Every sample is decoded in the Zenoh callback and handed to a sink as
//! a [`LiveUpdate`]; the sink must not block (the TUI's pushes into a bounded channel), so
//! nothing here ever waits on a reader. Undecodable samples become [`LiveUpdate::Rejected`].

use std::collections::HashMap;
use std::sync::{mpsc, Arc};
use std::thread::JoinHandle;

use schemas::codec::{self, WireMessage};
use schemas::keys::{self, Key, KeyError};
use schemas::messages::{AgentStatus, Event, JointCommand, JointState, PolicyStatus};
use schemas::transport::ZenohError;
use zenoh::pubsub::Subscriber;
use zenoh::sample::{Sample, SampleKind};
use zenoh::{Session, Wait};

/// One thing the feed learned.
#[derive(Debug, Clone, PartialEq)]
pub enum LiveUpdate {
    /// A robot's liveliness token appeared (`alive`) or went away.
    RobotAlive {
        robot: String,
        alive: bool,
    },
    /// A policy service's liveliness token appeared or went away.
    PolicyAlive {
        service: String,
        alive: bool,
    },
    Status {
        robot: String,
        status: Box<AgentStatus>,
    },
    Event {
        robot: String,
        event: Event,
    },
    Joints {
        robot: String,
        state: JointState,
    },
    Command {
        robot: String,
        command: JointCommand,
    },
    Policy {
        service: String,
        status: Box<PolicyStatus>,
    },
    /// A sample that could not be decoded; `reason` is [`schemas::DecodeError::reason`].
    Rejected {
        key: String,
        reason: &'static str,
        message: String,
    },
}

/// Where decoded updates go; called from Zenoh's callback threads, so it must return at once.
pub type Sink = Arc<dyn Fn(LiveUpdate) + Send + Sync>;

/// Why the feed could not start or watch something.
#[derive(Debug, thiserror::Error)]
pub enum LiveError {
    #[error(transparent)]
    Key(#[from] KeyError),
    #[error(transparent)]
    Zenoh(#[from] ZenohError),
    #[error("starting the live-feed thread: {0}")]
    Spawn(std::io::Error),
}

enum Watch {
    Robot(String),
    Service(String),
    Stop,
}

/// The running feed; dropping it undeclares every subscriber.
pub struct LiveFeed {
    watch: mpsc::Sender<Watch>,
    _robots_alive: Subscriber<()>,
    _policies_alive: Subscriber<()>,
    manager: Option<JoinHandle<()>>,
}

impl LiveFeed {
    /// Starts discovery on `session`; every update goes to `sink`.
    pub fn start(session: &Session, sink: Sink) -> Result<Self, LiveError> {
        let (watch, watch_rx) = mpsc::channel();
        let robots_alive =
            liveliness_subscriber(session, keys::ANY_ROBOT_ALIVE, sink.clone(), watch.clone())?;
        let policies_alive =
            liveliness_subscriber(session, keys::ANY_POLICY_ALIVE, sink.clone(), watch.clone())?;
        // Declaring subscribers from inside a Zenoh callback is avoided; a small thread does it.
        let session = session.clone();
        let manager = std::thread::Builder::new()
            .name("live-feed".into())
            .spawn(move || manage(session, sink, watch_rx))
            .map_err(LiveError::Spawn)?;
        Ok(LiveFeed {
            watch,
            _robots_alive: robots_alive,
            _policies_alive: policies_alive,
            manager: Some(manager),
        })
    }

    /// Subscribes one robot's topics now, before (or without) its liveliness token.
    pub fn watch_robot(&self, robot: &str) -> Result<(), LiveError> {
        keys::robot_alive(robot)?;
        // The manager only stops when this feed is dropped, so the send cannot fail before then.
        let _ = self.watch.send(Watch::Robot(robot.to_string()));
        Ok(())
    }
}

impl Drop for LiveFeed {
    fn drop(&mut self) {
        let _ = self.watch.send(Watch::Stop);
        if let Some(manager) = self.manager.take() {
            let _ = manager.join();
        }
    }
}

fn liveliness_subscriber(
    session: &Session,
    key: &'static str,
    sink: Sink,
    watch: mpsc::Sender<Watch>,
) -> Result<Subscriber<()>, LiveError> {
    session
        .liveliness()
        .declare_subscriber(key)
        .history(true)
        .callback(move |sample: Sample| {
            let alive = sample.kind() == SampleKind::Put;
            match Key::parse(sample.key_expr().as_str()) {
                Ok(Key::RobotAlive { robot }) => {
                    if alive {
                        let _ = watch.send(Watch::Robot(robot.clone()));
                    }
                    sink(LiveUpdate::RobotAlive { robot, alive });
                }
                Ok(Key::PolicyAlive { service }) => {
                    if alive {
                        let _ = watch.send(Watch::Service(service.clone()));
                    }
                    sink(LiveUpdate::PolicyAlive { service, alive });
                }
                Ok(_) | Err(_) => sink(LiveUpdate::Rejected {
                    key: sample.key_expr().to_string(),
                    reason: "unknown_key",
                    message: "not a liveliness key of the system".into(),
                }),
            }
        })
        .wait()
        .map_err(ZenohError::doing(format!("declaring {key}")))
        .map_err(LiveError::from)
}

fn manage(session: Session, sink: Sink, watch: mpsc::Receiver<Watch>) {
    let mut robots: HashMap<String, Vec<Subscriber<()>>> = HashMap::new();
    let mut services: HashMap<String, Subscriber<()>> = HashMap::new();
    while let Ok(request) = watch.recv() {
        let result = match request {
            Watch::Stop => break,
            Watch::Robot(robot) if !robots.contains_key(&robot) => {
                robot_subscribers(&session, &robot, &sink).map(|subs| {
                    robots.insert(robot, subs);
                })
            }
            Watch::Service(service) if !services.contains_key(&service) => {
                keys::policy_status(&service)
                    .map_err(LiveError::from)
                    .and_then(|key| {
                        let name = service.clone();
                        subscribe(&session, key, sink.clone(), move |status| {
                            LiveUpdate::Policy {
                                service: name.clone(),
                                status: Box::new(status),
                            }
                        })
                    })
                    .map(|sub| {
                        services.insert(service, sub);
                    })
            }
            Watch::Robot(_) | Watch::Service(_) => Ok(()),
        };
        if let Err(e) = result {
            sink(LiveUpdate::Rejected {
                key: String::new(),
                reason: "subscribe_failed",
                message: e.to_string(),
            });
        }
    }
}

fn robot_subscribers(
    session: &Session,
    robot: &str,
    sink: &Sink,
) -> Result<Vec<Subscriber<()>>, LiveError> {
    let name = robot.to_string();
    let (r1, r2, r3, r4) = (name.clone(), name.clone(), name.clone(), name);
    Ok(vec![
        subscribe(session, keys::status(robot)?, sink.clone(), move |status| {
            LiveUpdate::Status {
                robot: r1.clone(),
                status: Box::new(status),
            }
        })?,
        subscribe(session, keys::events(robot)?, sink.clone(), move |event| {
            LiveUpdate::Event {
                robot: r2.clone(),
                event,
            }
        })?,
        subscribe(
            session,
            keys::joint_state(robot)?,
            sink.clone(),
            move |state| LiveUpdate::Joints {
                robot: r3.clone(),
                state,
            },
        )?,
        subscribe(
            session,
            keys::command(robot)?,
            sink.clone(),
            move |command| LiveUpdate::Command {
                robot: r4.clone(),
                command,
            },
        )?,
    ])
}

/// Subscribes `key`, decoding every sample as `M` and wrapping it with `wrap`.
fn subscribe<M: WireMessage>(
    session: &Session,
    key: String,
    sink: Sink,
    wrap: impl Fn(M) -> LiveUpdate + Send + Sync + 'static,
) -> Result<Subscriber<()>, LiveError> {
    session
        .declare_subscriber(key.clone())
        .callback(move |sample: Sample| {
            let bytes = sample.payload().to_bytes();
            match codec::decode::<M>(&bytes, sample.encoding()) {
                Ok(msg) => sink(wrap(msg)),
                Err(e) => sink(LiveUpdate::Rejected {
                    key: sample.key_expr().to_string(),
                    reason: e.reason(),
                    message: e.to_string(),
                }),
            }
        })
        .wait()
        .map_err(ZenohError::doing(format!("declaring {key}")))
        .map_err(LiveError::from)
}
