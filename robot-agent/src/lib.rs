//! robot-agent

pub mod robot;
pub mod sim;

// The runtime: config, control loop, chunk executor, safety filter, requester, publishing.
pub mod agent;
pub mod backend;
pub mod bench;
pub mod camera;
pub mod clock;
pub mod config;
pub mod control;
pub mod executor;
pub mod fleet;
pub mod inbound;
pub mod mode;
pub mod priority;
pub mod publish;
pub mod requester;
pub mod safety;
pub mod stats;
pub mod status;

pub use agent::{Agent, AgentError, AgentHandle};
pub use config::AgentConfig;
