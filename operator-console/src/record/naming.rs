//! Names of session files: where the TUI and the demo put each recording.

use std::path::{Path, PathBuf};

/// Where the TUI records the session.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum RecordTarget {
    Off,
    /// `rdt-<robot>-<UTC time>.mcap` in this directory.
    Auto(PathBuf),
    /// This file for the first robot; `<stem>-<robot>-<n>.mcap` beside it for later ones.
    File(PathBuf),
}

/// The file for the `index`-th recording of this TUI run (index 0 is the first).
pub fn record_path(target: &RecordTarget, robot: &str, index: u32, now_ns: u64) -> PathBuf {
    match target {
        RecordTarget::File(path) if index == 0 => path.clone(),
        RecordTarget::File(path) => {
            let stem = path
                .file_stem()
                .and_then(|s| s.to_str())
                .unwrap_or("session");
            path.with_file_name(format!("{stem}-{robot}-{index}.mcap"))
        }
        RecordTarget::Auto(dir) => auto_name(dir, robot, now_ns),
        // Not reached (Off never records); named like Auto in the working directory.
        RecordTarget::Off => auto_name(Path::new("."), robot, now_ns),
    }
}

/// `rdt-<robot>-<YYYYMMDDTHHMMSSZ>.mcap`.
fn auto_name(dir: &Path, robot: &str, now_ns: u64) -> PathBuf {
    let secs = now_ns / 1_000_000_000;
    let (y, m, d) = civil_from_days((secs / 86_400) as i64);
    let t = secs % 86_400;
    dir.join(format!(
        "rdt-{robot}-{y:04}{m:02}{d:02}T{:02}{:02}{:02}Z.mcap",
        t / 3600,
        (t / 60) % 60,
        t % 60
    ))
}

/// Days since 1970-01-01 to a proleptic Gregorian (year, month, day) (H. Hinnant's algorithm).
fn civil_from_days(days: i64) -> (i64, u32, u32) {
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = (doy - (153 * mp + 2) / 5 + 1) as u32;
    let m = if mp < 10 { mp + 3 } else { mp - 9 } as u32;
    let y = yoe + era * 400 + i64::from(m <= 2);
    (y, m, d)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn auto_names_carry_robot_and_utc_time() {
        // 2024-02-29T13:05:09Z
        let ns = 1_709_211_909u64 * 1_000_000_000;
        let path = record_path(&RecordTarget::Auto("/data".into()), "r1", 0, ns);
        assert_eq!(path, PathBuf::from("/data/rdt-r1-20240229T130509Z.mcap"));
        assert_eq!(civil_from_days(0), (1970, 1, 1));
        assert_eq!(civil_from_days(-1), (1969, 12, 31));
    }

    #[test]
    fn a_named_file_is_used_once_then_suffixed() {
        let target = RecordTarget::File("/tmp/run.mcap".into());
        assert_eq!(
            record_path(&target, "a", 0, 0),
            PathBuf::from("/tmp/run.mcap")
        );
        assert_eq!(
            record_path(&target, "b", 1, 0),
            PathBuf::from("/tmp/run-b-1.mcap")
        );
    }
}
