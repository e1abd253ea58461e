//! What the console says to a robot: instructions and mode changes.
//!
//! One [`Commander`] per console builds, stamps and publishes [`Instruction`] and [`Control`]
//! messages on `rdt/<robot>/instruction` and `rdt/<robot>/control`. Controls go out at the
//! highest priority, express and reliable, so an e-stop never waits behind camera traffic.
//! Every publish returns what went on the wire ([`Sent`]) so the recorder can keep it.
//! [`Commander::deliver_instruction`] and [`Commander::deliver_control`] first wait until an
//! agent subscribes (the publisher's matching status), for scripts that must not fire into the void.

use std::collections::HashMap;
use std::time::{Duration, Instant};

use schemas::codec::{self, WireMessage};
use schemas::keys::{self, KeyError};
use schemas::messages::{Control, ControlCommand, HeaderSource, Instruction};
use schemas::transport::ZenohError;
use zenoh::bytes::Encoding;
use zenoh::pubsub::Publisher;
use zenoh::qos::{CongestionControl, Priority};
use zenoh::{Session, Wait};

/// The control verbs an operator types (`operator-console control --robot R stop`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ControlVerb {
    Start,
    Pause,
    Resume,
    Stop,
    Estop,
    Reset,
    Home,
}

impl ControlVerb {
    /// The wire command for this verb.
    pub fn command(self) -> ControlCommand {
        match self {
            ControlVerb::Start => ControlCommand::Start,
            ControlVerb::Pause => ControlCommand::Pause,
            ControlVerb::Resume => ControlCommand::Resume,
            ControlVerb::Stop => ControlCommand::Stop,
            ControlVerb::Estop => ControlCommand::Estop,
            ControlVerb::Reset => ControlCommand::Reset,
            ControlVerb::Home => ControlCommand::Home,
        }
    }

    /// Upper-case label for status lines.
    pub fn label(self) -> &'static str {
        match self {
            ControlVerb::Start => "START",
            ControlVerb::Pause => "PAUSE",
            ControlVerb::Resume => "RESUME",
            ControlVerb::Stop => "STOP",
            ControlVerb::Estop => "E-STOP",
            ControlVerb::Reset => "RESET",
            ControlVerb::Home => "HOME",
        }
    }
}

/// Why a message was not sent.
#[derive(Debug, thiserror::Error)]
pub enum CommandError {
    #[error(transparent)]
    Key(#[from] KeyError),
    #[error("the instruction is empty")]
    EmptyInstruction,
    #[error("no agent is listening on {key} (waited {waited_ms} ms); is robot {robot:?} running and reachable?")]
    NoListener {
        robot: String,
        key: String,
        waited_ms: u64,
    },
    #[error(transparent)]
    Zenoh(#[from] ZenohError),
}

/// One message as it went on the wire.
#[derive(Debug, Clone, PartialEq)]
pub struct Sent {
    pub robot: String,
    pub key: String,
    pub encoding: Encoding,
    pub payload: Vec<u8>,
    /// Whether a subscriber matched the key when the message was published.
    pub matched: bool,
    /// Short human description, e.g. `instruction #17 "pour water"` or `E-STOP`.
    pub description: String,
}

struct Outlet {
    publisher: Publisher<'static>,
    headers: HeaderSource,
}

/// Publishes instructions and controls for any number of robots over one session.
pub struct Commander {
    session: Session,
    outlets: HashMap<String, Outlet>,
    last_instruction_id: u64,
}

#[derive(Clone, Copy)]
enum Topic {
    Instruction,
    Control,
}

impl Commander {
    pub fn new(session: &Session) -> Self {
        Commander {
            session: session.clone(),
            outlets: HashMap::new(),
            last_instruction_id: 0,
        }
    }

    /// Publishes an instruction now, whether or not an agent listens (see [`Sent::matched`]).
    pub fn instruction(&mut self, robot: &str, text: &str) -> Result<Sent, CommandError> {
        let text = text.trim();
        if text.is_empty() {
            return Err(CommandError::EmptyInstruction);
        }
        let id = self.next_instruction_id();
        let outlet = self.outlet(robot, Topic::Instruction)?;
        let msg = Instruction {
            header: Some(outlet.headers.next()),
            instruction_id: id,
            text: text.to_string(),
        };
        publish(robot, outlet, &msg, format!("instruction #{id} {text:?}"))
    }

    /// Publishes a control command now.
    pub fn control(&mut self, robot: &str, verb: ControlVerb) -> Result<Sent, CommandError> {
        let outlet = self.outlet(robot, Topic::Control)?;
        let msg = Control {
            header: Some(outlet.headers.next()),
            command: verb.command() as i32,
        };
        publish(robot, outlet, &msg, verb.label().to_string())
    }

    /// Waits up to `timeout` for an agent to subscribe, then publishes the instruction.
    pub fn deliver_instruction(
        &mut self,
        robot: &str,
        text: &str,
        timeout: Duration,
    ) -> Result<Sent, CommandError> {
        if text.trim().is_empty() {
            return Err(CommandError::EmptyInstruction);
        }
        self.wait_for_listener(robot, Topic::Instruction, timeout)?;
        self.instruction(robot, text)
    }

    /// Waits up to `timeout` for an agent to subscribe, then publishes the control command.
    pub fn deliver_control(
        &mut self,
        robot: &str,
        verb: ControlVerb,
        timeout: Duration,
    ) -> Result<Sent, CommandError> {
        self.wait_for_listener(robot, Topic::Control, timeout)?;
        self.control(robot, verb)
    }

    fn wait_for_listener(
        &mut self,
        robot: &str,
        topic: Topic,
        timeout: Duration,
    ) -> Result<(), CommandError> {
        let started = Instant::now();
        let outlet = self.outlet(robot, topic)?;
        loop {
            if matching(outlet)? {
                return Ok(());
            }
            if started.elapsed() >= timeout {
                return Err(CommandError::NoListener {
                    robot: robot.to_string(),
                    key: outlet.publisher.key_expr().to_string(),
                    waited_ms: started.elapsed().as_millis() as u64,
                });
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    /// Instruction ids are microseconds since the epoch, strictly increasing, so ids from
    /// separate console runs (each `send` is its own process) never repeat.
    fn next_instruction_id(&mut self) -> u64 {
        let now_us = schemas::time::now_ns() / 1_000;
        self.last_instruction_id = now_us.max(self.last_instruction_id + 1);
        self.last_instruction_id
    }

    fn outlet(&mut self, robot: &str, topic: Topic) -> Result<&Outlet, CommandError> {
        let (key, encoding, priority) = match topic {
            Topic::Instruction => (
                keys::instruction(robot)?,
                codec::encoding::<Instruction>(),
                Priority::InteractiveHigh,
            ),
            Topic::Control => (
                keys::control(robot)?,
                codec::encoding::<Control>(),
                Priority::RealTime,
            ),
        };
        if !self.outlets.contains_key(&key) {
            let publisher = self
                .session
                .declare_publisher(key.clone())
                .encoding(encoding)
                .congestion_control(CongestionControl::Block)
                .priority(priority)
                .express(true)
                .wait()
                .map_err(ZenohError::doing(format!("declaring a publisher on {key}")))?;
            let outlet = Outlet {
                publisher,
                headers: HeaderSource::new(robot),
            };
            self.outlets.insert(key.clone(), outlet);
        }
        Ok(&self.outlets[&key])
    }
}

fn matching(outlet: &Outlet) -> Result<bool, CommandError> {
    outlet
        .publisher
        .matching_status()
        .wait()
        .map(|status| status.matching())
        .map_err(|source| {
            CommandError::from(ZenohError {
                what: format!(
                    "reading the matching status on {}",
                    outlet.publisher.key_expr()
                ),
                source,
            })
        })
}

fn publish<M: WireMessage>(
    robot: &str,
    outlet: &Outlet,
    msg: &M,
    description: String,
) -> Result<Sent, CommandError> {
    let payload = codec::encode(msg);
    let key = outlet.publisher.key_expr().to_string();
    let matched = matching(outlet)?;
    outlet
        .publisher
        .put(payload.clone())
        .wait()
        .map_err(ZenohError::doing(format!("publishing on {key}")))?;
    Ok(Sent {
        robot: robot.to_string(),
        key,
        encoding: codec::encoding::<M>(),
        payload,
        matched,
        description,
    })
}
