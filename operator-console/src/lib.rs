//! operator-console
pub mod commands;
pub mod foxglove_ws;
pub mod live;
pub mod tui;
pub mod zenoh_config;
