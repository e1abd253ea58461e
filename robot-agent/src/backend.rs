//! The robot a config's `[backend]` section names, built for the agent to drive.

use crate::config::{AgentConfig, BackendConfig};
use crate::robot::Robot;
use crate::sim::{tasks::Task, SimConfig, SimError, SimRobot};
use schemas::embodiment::Embodiment;
use std::sync::Arc;

/// A backend section that cannot be built.
#[derive(Debug, thiserror::Error)]
pub enum BackendError {
    #[error("field `backend.task`: {0}")]
    Task(String),
    #[error("backend: {0}")]
    Sim(#[from] SimError),
}

/// Builds the robot `config` names, shared by the control and camera threads.
pub fn robot_from_config(
    config: &AgentConfig,
    embodiment: &Embodiment,
) -> Result<Arc<dyn Robot>, BackendError> {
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
                pregrasp_jitter: sim.expert_pregrasp_jitter_m,
                ..SimConfig::default()
            };
            Ok(Arc::new(SimRobot::new(embodiment.clone(), sim_config)?))
        }
    }
}
