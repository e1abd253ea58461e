//! What the agent drives: a [`Robot`], plus what only a simulator can do (judge task success,
//! lay out a fresh scene for a new episode).

use crate::config::{AgentConfig, BackendConfig};
use crate::robot::Robot;
use crate::sim::{tasks::Task, SimConfig, SimError, SimRobot};
use schemas::embodiment::Embodiment;
use std::sync::Arc;

/// A robot and its kind.
#[derive(Clone)]
pub enum Backend {
    /// The built-in simulator.
    Sim(Arc<SimRobot>),
    /// Any other [`Robot`] implementation (hardware drivers, test doubles).
    Robot(Arc<dyn Robot>),
}

/// A backend section that cannot be built.
#[derive(Debug, thiserror::Error)]
pub enum BackendError {
    #[error("field `backend.task`: {0}")]
    Task(String),
    #[error("backend: {0}")]
    Sim(#[from] SimError),
}

impl Backend {
    /// Builds the backend a config names.
    pub fn from_config(
        config: &AgentConfig,
        embodiment: &Embodiment,
    ) -> Result<Backend, BackendError> {
        match &config.backend {
            BackendConfig::Sim(sim) => {
                let task: Task = sim
                    .task
                    .parse()
                    .map_err(|e: SimError| BackendError::Task(e.to_string()))?;
                let sim_config = SimConfig {
                    task,
                    seed: sim.seed,
                    width: sim.width,
                    height: sim.height,
                    ..SimConfig::default()
                };
                Ok(Backend::Sim(Arc::new(SimRobot::new(
                    embodiment.clone(),
                    sim_config,
                )?)))
            }
        }
    }

    /// The robot, shared by the control and camera threads.
    pub fn robot(&self) -> Arc<dyn Robot> {
        match self {
            Backend::Sim(s) => s.clone(),
            Backend::Robot(r) => r.clone(),
        }
    }

    /// Whether the task is done, where something can judge it (the simulator).
    pub fn task_success(&self) -> Option<bool> {
        match self {
            Backend::Sim(s) => Some(s.success()),
            Backend::Robot(_) => None,
        }
    }

    /// The instruction to use when the config gives none (the sim task's own text).
    pub fn default_instruction(&self) -> Option<String> {
        match self {
            Backend::Sim(s) => Some(s.task().instruction().to_string()),
            Backend::Robot(_) => None,
        }
    }

    /// Prepares episode `episode` (1, 2, ...). The simulator lays out a fresh scene from
    /// `seed + episode - 1` for every episode after the first (the first uses the scene it
    /// was built with); hardware is left as it is.
    pub fn new_episode(&self, episode: u64) -> Result<(), SimError> {
        match self {
            Backend::Sim(s) if episode > 1 => s.reset(s.config().seed.wrapping_add(episode - 1)),
            _ => Ok(()),
        }
    }
}
