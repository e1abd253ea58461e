//! The contract shared by the robot agent, the policy service and the operator console.
//!
//! - [`messages`]: the protobuf messages compiled from `proto/rdt.proto`, plus the
//!   descriptor set that recorders embed as MCAP schemas ([`schema_for`]).
//! - [`keys`]: every Zenoh key expression of the system, built and parsed in one place.
//! - [`codec`]: encode/decode with a Zenoh `Encoding` that names the message type, and typed
//!   errors for anything malformed.
//! - [`action_space`]: RDT's 128-slot unified action space.
//! - [`embodiment`]: robots as data files mapping native joints onto unified slots.
//! - [`transport`]: Zenoh session settings (config file, endpoints) shared by every program,
//!   the typed [`transport::ZenohError`] and loopback ports for tests and one-machine runs.
//! - [`config_file`]: the TOML-file error every program reports and the path rule for files.
//! - [`stats`]: nearest-rank quantiles, as every report computes them.
//! - [`shutdown`]: SIGINT/SIGTERM handled one way by every program.

pub mod action_space;
pub mod codec;
pub mod config_file;
pub mod embodiment;
pub mod keys;
pub mod messages;
pub mod shutdown;
pub mod stats;
pub mod time;
pub mod transport;

pub use codec::{DecodeError, WireMessage, PROTOCOL_VERSION};
pub use messages::{schema_for, MessageSchema};
