//! `operator-console bench-export`: export speed on real sessions, one row per format against
//! the baseline of reading and resampling the same sessions (what every export pays before it
//! writes anything), in `bench-record`'s table style.

use std::path::{Path, PathBuf};
use std::time::Instant;

use policy_service::serve::request::Embodiments;
use serde::Serialize;

use super::{export, Format, FormatError};
use crate::dataset::session_episodes;

/// One row of the table.
#[derive(Debug, Clone, Serialize)]
pub struct ExportBenchRow {
    /// `read` (baseline), `lerobot` or `hdf5`.
    pub path: String,
    pub frames: usize,
    pub camera_frames: usize,
    pub seconds: f64,
    pub frames_per_s: f64,
    /// Written bytes per second (for `read`: the session files' bytes read per second).
    pub mb_per_s: f64,
    /// Seconds of robot time per second of export.
    pub x_real_time: f64,
}

pub fn table_header() -> String {
    format!(
        "{:<8} {:>7} {:>8} {:>7} {:>9} {:>7} {:>8}",
        "path", "frames", "cam_frm", "secs", "frames/s", "MB/s", "x_real"
    )
}

impl std::fmt::Display for ExportBenchRow {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{:<8} {:>7} {:>8} {:>7.2} {:>9.0} {:>7.1} {:>8.1}",
            self.path,
            self.frames,
            self.camera_frames,
            self.seconds,
            self.frames_per_s,
            self.mb_per_s,
            self.x_real_time
        )
    }
}

/// Runs the baseline and both exports of `sessions` into folders under `dir` (removed after),
/// calling `row` after each.
pub fn run(
    sessions: &[PathBuf],
    embodiments: &Embodiments,
    dir: &Path,
    mut row: impl FnMut(&ExportBenchRow),
) -> Result<Vec<ExportBenchRow>, FormatError> {
    let mut rows = Vec::new();
    let started = Instant::now();
    let (mut frames, mut camera_frames, mut hz) = (0, 0, 25.0f64);
    for s in sessions {
        for e in session_episodes(s, embodiments)?.0 {
            frames += e.rows.len();
            camera_frames += e.rows.len() * e.cameras.len();
            hz = f64::from(e.control_hz);
        }
    }
    let seconds = started.elapsed().as_secs_f64();
    let bytes: u64 = sessions
        .iter()
        .filter_map(|s| std::fs::metadata(s).ok())
        .map(|m| m.len())
        .sum();
    let baseline = ExportBenchRow {
        path: "read".into(),
        frames,
        camera_frames,
        seconds,
        frames_per_s: frames as f64 / seconds.max(1e-9),
        mb_per_s: bytes as f64 / 1e6 / seconds.max(1e-9),
        x_real_time: frames as f64 / hz / seconds.max(1e-9),
    };
    row(&baseline);
    rows.push(baseline);
    for (name, format) in [("lerobot", Format::Lerobot), ("hdf5", Format::Hdf5)] {
        let out = dir.join(format!("bench-export-{}-{name}", std::process::id()));
        let result = export(sessions, format, &out, embodiments);
        let _ = std::fs::remove_dir_all(&out);
        let r = result?;
        let line = ExportBenchRow {
            path: name.into(),
            frames: r.frames,
            camera_frames: r.camera_frames,
            seconds: r.seconds,
            frames_per_s: r.frames_per_s(),
            mb_per_s: r.mb_per_s(),
            x_real_time: r.recorded_s / r.seconds.max(1e-9),
        };
        row(&line);
        rows.push(line);
    }
    Ok(rows)
}
