//! Reading the programs' TOML files: one error type that names the file and the field, and the
//! rule for paths inside a file (relative to the file that names them).

use serde::de::DeserializeOwned;
use std::path::{Path, PathBuf};

/// A config or data file that cannot be used, naming where and what.
#[derive(Debug, thiserror::Error)]
pub enum ConfigFileError {
    #[error("{path}: cannot read: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{origin}: {message}")]
    Parse { origin: String, message: String },
    #[error("{origin}: field `{field}`: {message}")]
    Field {
        origin: String,
        field: String,
        message: String,
    },
}

impl ConfigFileError {
    /// A bad value in field `field` of `origin`.
    pub fn field(origin: &str, field: impl Into<String>, message: impl Into<String>) -> Self {
        ConfigFileError::Field {
            origin: origin.to_string(),
            field: field.into(),
            message: message.into(),
        }
    }
}

/// Reads a file to a string, naming it in the error.
pub fn read_text(path: &Path) -> Result<String, ConfigFileError> {
    std::fs::read_to_string(path).map_err(|source| ConfigFileError::Io {
        path: path.to_path_buf(),
        source,
    })
}

/// Parses TOML text into `T`; `origin` names the text in errors.
pub fn parse_toml<T: DeserializeOwned>(text: &str, origin: &str) -> Result<T, ConfigFileError> {
    toml::from_str(text).map_err(|e| ConfigFileError::Parse {
        origin: origin.to_string(),
        message: e.to_string(),
    })
}

/// `path` as named inside the file `file`: absolute paths stay, relative ones are taken from the
/// file's folder (so a config works from any working directory).
pub fn relative_to_file(file: &Path, path: &Path) -> PathBuf {
    if path.is_absolute() {
        return path.to_path_buf();
    }
    match file.parent() {
        Some(dir) => dir.join(path),
        None => path.to_path_buf(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, serde::Deserialize)]
    #[allow(dead_code)]
    struct Small {
        rate_hz: f64,
    }

    #[test]
    fn parse_errors_name_the_origin() {
        let e = parse_toml::<Small>("rate_hz = \"fast\"", "agent.toml").unwrap_err();
        let text = e.to_string();
        assert!(text.starts_with("agent.toml: "), "{text}");
        assert!(text.contains("rate_hz"), "{text}");
    }

    #[test]
    fn missing_files_name_the_path() {
        let e = read_text(Path::new("/nonexistent/agent.toml")).unwrap_err();
        assert!(matches!(e, ConfigFileError::Io { .. }));
        assert!(e
            .to_string()
            .starts_with("/nonexistent/agent.toml: cannot read"));
    }

    #[test]
    fn relative_paths_are_taken_from_the_files_folder() {
        let file = Path::new("/etc/rdt/agent.toml");
        assert_eq!(
            relative_to_file(file, Path::new("peer.json5")),
            Path::new("/etc/rdt/peer.json5")
        );
        assert_eq!(
            relative_to_file(file, Path::new("/abs/peer.json5")),
            Path::new("/abs/peer.json5")
        );
        assert_eq!(
            relative_to_file(Path::new("agent.toml"), Path::new("peer.json5")),
            Path::new("peer.json5")
        );
    }
}
