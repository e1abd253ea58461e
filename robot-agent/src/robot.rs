//! The boundary between the agent and a robot: joint state in, joint targets out, camera frames.
//! What only a simulator can do (judge task success, lay out a fresh scene per episode, name its
//! task's instruction) are default methods that hardware leaves as they are, so the simulator is
//! just another implementation (as ros2_control's mock hardware is just another plugin).
//!
//! Every method takes `&self` so one robot can be shared (`Arc<dyn Robot>`) by the control thread
//! and the camera threads; implementations use interior mutability and keep the locks the control
//! path takes short (a camera must never hold up a joint command).

use schemas::embodiment::Embodiment;
use std::time::Duration;

/// Joint positions and velocities in the embodiment's state units, native joint order.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct JointReading {
    pub positions: Vec<f32>,
    pub velocities: Vec<f32>,
    /// When the joints were read, on the agent's timeline ([`crate::clock::now_ns`]: UNIX ns
    /// advanced by the monotonic clock). A driver must not stamp with the wall clock: chunk due
    /// times derive from this stamp.
    pub stamp_ns: u64,
}

/// One JPEG-encoded camera image.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraFrame {
    pub camera: String,
    pub jpeg: Vec<u8>,
    pub width: u32,
    pub height: u32,
    /// When the image was exposed, on the agent's timeline ([`crate::clock::now_ns`]).
    pub stamp_ns: u64,
}

/// What a robot refuses or fails to do.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RobotError {
    #[error("command has {got} values; the embodiment has {expected} joints")]
    CommandLength { expected: usize, got: usize },
    #[error("command for joint {joint} is not finite: {value}")]
    NonFinite { joint: String, value: f32 },
    #[error("no camera named {camera:?}; this robot has {known}")]
    UnknownCamera { camera: String, known: String },
    #[error("camera {camera}: JPEG encoding failed: {message}")]
    Encode { camera: String, message: String },
    #[error("robot hardware: {0}")]
    Hardware(String),
    /// A new episode could not be prepared (a simulator could not lay out its scene).
    #[error("{0}")]
    Episode(String),
    /// An instruction the robot cannot score (a simulator knows only its tasks' texts).
    #[error("no task for instruction {text:?}; known: {known}")]
    UnknownInstruction { text: String, known: String },
}

/// How an episode stands, as far as a robot that can judge its task knows. Timing out is the
/// caller's decision, not the robot's.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum TaskOutcome {
    /// Nothing decisive yet.
    Running,
    /// The named cube lifted by the named arm and held.
    Success,
    /// The named cube lifted by the other arm.
    WrongArm,
    /// Another cube lifted.
    WrongCube,
}

impl TaskOutcome {
    /// The stable name used in status, events and episode metadata.
    pub fn name(self) -> &'static str {
        match self {
            TaskOutcome::Running => "running",
            TaskOutcome::Success => "success",
            TaskOutcome::WrongArm => "wrong_arm",
            TaskOutcome::WrongCube => "wrong_cube",
        }
    }

    /// Whether the episode is decided (success or a failure).
    pub fn is_decided(self) -> bool {
        self != TaskOutcome::Running
    }
}

impl std::fmt::Display for TaskOutcome {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// A bimanual (or any) robot as the agent drives it.
pub trait Robot: Send + Sync {
    /// Joint order, units and limits.
    fn embodiment(&self) -> &Embodiment;

    /// The latest joint state.
    fn read_state(&self) -> Result<JointReading, RobotError>;

    /// [`Robot::read_state`] into `out`, which the control loop reuses every tick. Override it
    /// to fill `out`'s vectors in place: then reading allocates nothing on the real-time
    /// thread. The default allocates a fresh reading.
    fn read_state_into(&self, out: &mut JointReading) -> Result<(), RobotError> {
        *out = self.read_state()?;
        Ok(())
    }

    /// Sets joint targets in the embodiment's command units, one per joint in native order.
    /// The robot moves toward them under its own velocity limits.
    fn command(&self, targets: &[f32]) -> Result<(), RobotError>;

    /// Captures and encodes one frame of the named camera (one of `embodiment().cameras`).
    fn capture(&self, camera: &str) -> Result<CameraFrame, RobotError>;

    /// Moves simulated time forward by `dt`. Hardware moves on its own, so the default does
    /// nothing; a control loop calls this once per tick with the tick's period so a simulator
    /// runs in step with it.
    fn advance(&self, dt: Duration) {
        let _ = dt;
    }

    /// Prepares episode `episode` (1, 2, ...) before it starts. Hardware is left as it is.
    fn new_episode(&self, episode: u64) -> Result<(), RobotError> {
        let _ = episode;
        Ok(())
    }

    /// How the task stands, where the robot can judge it (a simulator knows its scene);
    /// `None` for hardware.
    fn task_outcome(&self) -> Option<TaskOutcome> {
        None
    }

    /// The instruction to use when the config gives none (a simulated task's own text).
    fn default_instruction(&self) -> Option<String> {
        None
    }

    /// Called when the agent accepts a new instruction, so a robot that scores its task (a
    /// simulator) scores the goal the operator asked for. Hardware ignores it; an error means
    /// the robot kept its previous goal.
    fn set_instruction(&self, text: &str) -> Result<(), RobotError> {
        let _ = text;
        Ok(())
    }

    /// A scripted demonstrator's next command (command units, native order) for the current
    /// task, where the robot has one (a simulator with privileged state); `None` otherwise.
    /// The agent's expert mode plays these instead of policy chunks.
    fn expert_command(&self) -> Option<Vec<f32>> {
        None
    }
}
