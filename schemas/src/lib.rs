//! The contract shared by the robot agent, the policy service and the operator console.
//!
//! - [`messages`]: the protobuf messages compiled from `proto/rdt.proto`, plus the
//!   descriptor set that recorders embed as MCAP schemas ([`schema_for`]).
//! - [`keys`]: every Zenoh key expression of the system, built and parsed in one place.
//! - [`codec`]: encode/decode with a Zenoh `Encoding` that names the message type, and typed
//!   errors for anything malformed.
//! - [`action_space`]: RDT's 128-slot unified action space.
//! - [`embodiment`]: robots as data files mapping native joints onto unified slots.
//! - [`transport`]: Zenoh session settings (config file, endpoints) shared by every program.

pub mod action_space;
pub mod codec;
pub mod embodiment;
pub mod keys;
pub mod messages;
pub mod time;
pub mod transport;

pub use codec::{DecodeError, WireMessage, PROTOCOL_VERSION};
pub use messages::{schema_for, MessageSchema};
