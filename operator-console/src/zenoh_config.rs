//! The console's Zenoh command-line flags, one set for every mode (TUI, `send`, `control`,
//! `record`, `replay`), turned into the workspace's [`ZenohSettings`] so that the agent, the
//! policy service and the console build sessions the same way.

use std::path::PathBuf;

use schemas::transport::{TransportError, ZenohError, ZenohSettings};
use zenoh::Wait;

/// Zenoh endpoint options, flattened into each subcommand that opens a session.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct ZenohArgs {
    /// A Zenoh JSON5 configuration file; `--connect`/`--listen` are added to it.
    #[arg(long, value_name = "FILE", env = "RDT_ZENOH_CONFIG")]
    pub zenoh_config: Option<PathBuf>,
    /// Endpoint to connect to (repeatable), e.g. `tcp/192.168.1.20:7447`.
    #[arg(long, value_name = "ENDPOINT")]
    pub connect: Vec<String>,
    /// Endpoint to listen on (repeatable), e.g. `tcp/0.0.0.0:7447`.
    #[arg(long, value_name = "ENDPOINT")]
    pub listen: Vec<String>,
    /// Find peers by multicast scouting too (off by default: deployments name their peers).
    #[arg(long)]
    pub multicast: bool,
}

/// A session that could not be opened.
#[derive(Debug, thiserror::Error)]
pub enum ZenohConfigError {
    #[error(transparent)]
    Config(#[from] TransportError),
    #[error(transparent)]
    Open(#[from] ZenohError),
}

impl ZenohArgs {
    /// The workspace-wide settings these flags describe.
    pub fn settings(&self) -> ZenohSettings {
        ZenohSettings {
            config_file: self.zenoh_config.clone(),
            connect: self.connect.clone(),
            listen: self.listen.clone(),
            multicast_scouting: self.multicast,
        }
    }

    /// Opens a session with these options.
    pub fn open(&self) -> Result<zenoh::Session, ZenohConfigError> {
        open(&self.settings())
    }
}

/// Opens a session from workspace settings (the TUI's in-process demo passes its own).
pub fn open(settings: &ZenohSettings) -> Result<zenoh::Session, ZenohConfigError> {
    Ok(zenoh::open(settings.to_config()?)
        .wait()
        .map_err(ZenohError::doing("opening the session"))?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        zenoh: ZenohArgs,
    }

    #[test]
    fn flags_become_settings() {
        let cli = Cli::parse_from([
            "console",
            "--connect",
            "tcp/127.0.0.1:27602",
            "--connect",
            "tcp/127.0.0.1:27603",
            "--listen",
            "tcp/127.0.0.1:27601",
        ]);
        let settings = cli.zenoh.settings();
        assert_eq!(settings.connect.len(), 2);
        assert_eq!(settings.listen, vec!["tcp/127.0.0.1:27601".to_string()]);
        assert!(!settings.multicast_scouting);
        let config = settings.to_config().unwrap();
        assert!(config
            .get_json("connect/endpoints")
            .unwrap()
            .contains("27603"));
    }

    #[test]
    fn bad_endpoint_is_a_typed_error() {
        let args = ZenohArgs {
            connect: vec!["not an endpoint".into()],
            ..Default::default()
        };
        assert!(matches!(args.open(), Err(ZenohConfigError::Config(_))));
    }
}
