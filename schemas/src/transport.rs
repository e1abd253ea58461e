//! Zenoh session settings shared by all three programs: a config file and/or explicit
//! endpoints, with multicast scouting off unless asked for (deployments name their peers).

use serde::Deserialize;
use std::path::PathBuf;

/// A Zenoh configuration that could not be built.
#[derive(Debug, thiserror::Error)]
pub enum TransportError {
    #[error("zenoh config {path}: {message}")]
    File { path: PathBuf, message: String },
    #[error("zenoh setting {field}: {message}")]
    Setting {
        field: &'static str,
        message: String,
    },
}

/// A Zenoh operation that failed, saying which (Zenoh's own errors are untyped boxes).
#[derive(Debug, thiserror::Error)]
#[error("zenoh: {what}: {source}")]
pub struct ZenohError {
    /// What was being done, e.g. `opening the session` or `declaring rdt/aloha_1/chunk`.
    pub what: String,
    pub source: zenoh::Error,
}

impl ZenohError {
    /// `map_err(ZenohError::doing("opening the session"))`.
    pub fn doing(what: impl Into<String>) -> impl FnOnce(zenoh::Error) -> ZenohError {
        let what = what.into();
        move |source| ZenohError { what, source }
    }
}

/// A loopback TCP port nothing listens on now, never handed out twice by this process (the OS
/// picks it; remembering the ones given out keeps two callers from racing onto the same one).
pub fn free_local_port() -> std::io::Result<u16> {
    static GIVEN: std::sync::Mutex<Vec<u16>> = std::sync::Mutex::new(Vec::new());
    let mut given = GIVEN.lock().unwrap_or_else(|p| p.into_inner());
    loop {
        let port = std::net::TcpListener::bind("127.0.0.1:0")?
            .local_addr()?
            .port();
        if !given.contains(&port) {
            given.push(port);
            return Ok(port);
        }
    }
}

/// How a program joins the Zenoh network. Used as a `[zenoh]` table in TOML configs and
/// filled from `--zenoh-config`, `--connect` and `--listen` on command lines.
#[derive(Debug, Clone, Default, PartialEq, Eq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ZenohSettings {
    /// A Zenoh JSON5 config file (TLS, access control, routers...). Endpoints below are added to it.
    pub config_file: Option<PathBuf>,
    /// Endpoints to connect to, e.g. `tcp/10.0.0.2:7447`.
    pub connect: Vec<String>,
    /// Endpoints to listen on, e.g. `tcp/0.0.0.0:7447`.
    pub listen: Vec<String>,
    /// Enable multicast scouting (off by default: deployments name their peers explicitly).
    pub multicast_scouting: bool,
}

impl ZenohSettings {
    /// Settings for a peer on loopback (tests, the one-machine demo).
    pub fn loopback(listen_port: Option<u16>, connect_ports: &[u16]) -> Self {
        ZenohSettings {
            config_file: None,
            connect: connect_ports
                .iter()
                .map(|p| format!("tcp/127.0.0.1:{p}"))
                .collect(),
            listen: listen_port
                .map(|p| format!("tcp/127.0.0.1:{p}"))
                .into_iter()
                .collect(),
            multicast_scouting: false,
        }
    }

    /// The Zenoh config these settings describe.
    pub fn to_config(&self) -> Result<zenoh::Config, TransportError> {
        let mut config = match &self.config_file {
            Some(path) => zenoh::Config::from_file(path).map_err(|e| TransportError::File {
                path: path.clone(),
                message: e.to_string(),
            })?,
            None => {
                let mut c = zenoh::Config::default();
                set(&mut c, "mode", "mode", "\"peer\"")?;
                c
            }
        };
        if self.config_file.is_none() || self.multicast_scouting {
            let on = if self.multicast_scouting {
                "true"
            } else {
                "false"
            };
            set(
                &mut config,
                "multicast_scouting",
                "scouting/multicast/enabled",
                on,
            )?;
        }
        for (field, key, endpoints) in [
            ("connect", "connect/endpoints", &self.connect),
            ("listen", "listen/endpoints", &self.listen),
        ] {
            if !endpoints.is_empty() {
                let json = serde_json_list(endpoints);
                set(&mut config, field, key, &json)?;
            }
        }
        Ok(config)
    }
}

fn set(
    config: &mut zenoh::Config,
    field: &'static str,
    key: &str,
    json5: &str,
) -> Result<(), TransportError> {
    config
        .insert_json5(key, json5)
        .map_err(|e| TransportError::Setting {
            field,
            message: format!("{json5}: {e}"),
        })
}

fn serde_json_list(items: &[String]) -> String {
    let quoted: Vec<String> = items.iter().map(|s| format!("{s:?}")).collect();
    format!("[{}]", quoted.join(","))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn loopback_settings_build_a_peer_config() {
        let c = ZenohSettings::loopback(Some(17001), &[17002])
            .to_config()
            .unwrap();
        assert_eq!(c.get_json("mode").unwrap(), "\"peer\"");
        assert_eq!(c.get_json("scouting/multicast/enabled").unwrap(), "false");
        assert!(c
            .get_json("listen/endpoints")
            .unwrap()
            .contains("tcp/127.0.0.1:17001"));
        assert!(c
            .get_json("connect/endpoints")
            .unwrap()
            .contains("tcp/127.0.0.1:17002"));
    }

    #[test]
    fn free_ports_are_distinct_and_bindable() {
        let a = free_local_port().unwrap();
        let b = free_local_port().unwrap();
        assert_ne!(a, b);
        std::net::TcpListener::bind(("127.0.0.1", a)).unwrap();
    }

    #[test]
    fn zenoh_errors_say_what_was_being_done() {
        let e = ZenohError::doing("opening the session")("refused".into());
        assert_eq!(e.to_string(), "zenoh: opening the session: refused");
    }

    #[test]
    fn bad_settings_name_the_field() {
        let bad = ZenohSettings {
            connect: vec!["nonsense".into()],
            ..Default::default()
        };
        let err = bad.to_config().unwrap_err().to_string();
        assert!(err.contains("connect"), "{err}");
        let missing = ZenohSettings {
            config_file: Some("/nonexistent.json5".into()),
            ..Default::default()
        };
        assert!(missing
            .to_config()
            .unwrap_err()
            .to_string()
            .contains("/nonexistent.json5"));
    }
}
