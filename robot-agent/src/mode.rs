//! The agent's operating modes and the Control commands that move between them.
//!
//! ```text
//!   idle ──start──> running ──pause──> paused ──resume──> running
//!    ^  \            │  \                │
//!    │   home        stop  home          stop/home
//!    │    v          v      v            v
//!    │   homing ──(reached)──> idle    stopped ──start──> running
//!    └──reset── (any mode, and the only way out of estop) <──estop── (any mode)
//! ```
//! Start begins a new episode (from idle or stopped). Reset drops the queue and clears the
//! e-stop latch. Only `running` executes chunks and sends inference requests.

use schemas::messages::{ControlCommand, Mode as WireMode};

/// What the control loop is doing.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    Idle,
    Running,
    Paused,
    Stopped,
    Estop,
    Homing,
}

impl Mode {
    pub fn to_wire(self) -> WireMode {
        match self {
            Mode::Idle => WireMode::Idle,
            Mode::Running => WireMode::Running,
            Mode::Paused => WireMode::Paused,
            Mode::Stopped => WireMode::Stopped,
            Mode::Estop => WireMode::Estop,
            Mode::Homing => WireMode::Homing,
        }
    }

    /// The counter of entries into this mode.
    pub fn counter(self) -> &'static str {
        match self {
            Mode::Idle => "mode.idle",
            Mode::Running => "mode.running",
            Mode::Paused => "mode.paused",
            Mode::Stopped => "mode.stopped",
            Mode::Estop => "mode.estop",
            Mode::Homing => "mode.homing",
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Mode::Idle => "idle",
            Mode::Running => "running",
            Mode::Paused => "paused",
            Mode::Stopped => "stopped",
            Mode::Estop => "estop",
            Mode::Homing => "homing",
        }
    }
}

/// What a command does besides changing the mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Effect {
    /// Begin a new episode: new episode id, empty queue, watchdog restarted.
    NewEpisode,
    /// Continue the current episode (resume): watchdog restarted.
    Resume,
    /// Drop the queue and hold.
    Hold,
    /// Latch the e-stop.
    LatchEstop,
    /// Clear the e-stop latch and the queue.
    Reset,
    /// Start moving to the home pose.
    Home,
}

/// A command that does not apply in the current mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("{command} is not allowed while {from}")]
pub struct Refused {
    pub from: &'static str,
    pub command: &'static str,
}

/// Short name of a command, for events and counters.
pub fn command_name(c: ControlCommand) -> &'static str {
    match c {
        ControlCommand::Unspecified => "unspecified",
        ControlCommand::Start => "start",
        ControlCommand::Pause => "pause",
        ControlCommand::Resume => "resume",
        ControlCommand::Stop => "stop",
        ControlCommand::Estop => "estop",
        ControlCommand::Reset => "reset",
        ControlCommand::Home => "home",
    }
}

/// The mode after `command` in `mode`, and what else it does.
pub fn transition(mode: Mode, command: ControlCommand) -> Result<(Mode, Effect), Refused> {
    use ControlCommand as C;
    use Mode as M;
    let next = match (mode, command) {
        (_, C::Estop) => (M::Estop, Effect::LatchEstop),
        (_, C::Reset) => (M::Idle, Effect::Reset),
        (M::Estop, _) => return Err(refused(mode, command)),
        (M::Idle | M::Stopped, C::Start) => (M::Running, Effect::NewEpisode),
        (M::Paused, C::Start | C::Resume) => (M::Running, Effect::Resume),
        (M::Running | M::Homing, C::Pause) => (M::Paused, Effect::Hold),
        (M::Running | M::Paused | M::Homing | M::Idle, C::Stop) => (M::Stopped, Effect::Hold),
        (M::Idle | M::Running | M::Paused | M::Stopped, C::Home) => (M::Homing, Effect::Home),
        _ => return Err(refused(mode, command)),
    };
    Ok(next)
}

fn refused(mode: Mode, command: ControlCommand) -> Refused {
    Refused {
        from: mode.name(),
        command: command_name(command),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ControlCommand as C;

    #[test]
    fn estop_latches_until_reset() {
        let (m, e) = transition(Mode::Running, C::Estop).unwrap();
        assert_eq!((m, e), (Mode::Estop, Effect::LatchEstop));
        for c in [C::Start, C::Resume, C::Home, C::Pause, C::Stop] {
            assert!(transition(Mode::Estop, c).is_err(), "{c:?}");
        }
        assert_eq!(
            transition(Mode::Estop, C::Reset).unwrap(),
            (Mode::Idle, Effect::Reset)
        );
    }

    #[test]
    fn episodes_start_from_idle_or_stopped_only() {
        assert_eq!(
            transition(Mode::Idle, C::Start).unwrap().1,
            Effect::NewEpisode
        );
        assert_eq!(
            transition(Mode::Stopped, C::Start).unwrap().1,
            Effect::NewEpisode
        );
        assert_eq!(
            transition(Mode::Paused, C::Resume).unwrap(),
            (Mode::Running, Effect::Resume)
        );
        assert!(transition(Mode::Running, C::Start).is_err());
        assert!(transition(Mode::Idle, C::Resume).is_err());
        assert_eq!(
            transition(Mode::Running, C::Pause).unwrap(),
            (Mode::Paused, Effect::Hold)
        );
    }
}
