//! Datasets in and out: sessions exported as a LeRobotDataset v3.0 folder or as RDT / ALOHA
//! HDF5 episodes, and both read back into [`Episode`]s, the form `train --data` turns into
//! samples (so a dataset trains exactly like the sessions it came from).
//!
//! Export works on the episodes the dataset reader cuts from a session (running segments, one
//! instruction each, failed episodes left out and listed): one row per control tick, each
//! camera's nearest earlier frame, timestamps on the nominal grid `frame_index / fps`. What that
//! resampling moves is reported: the tick's offset from its grid time and the frame's age at
//! its tick, per camera.

pub mod bench;
pub mod hdf5;
pub mod lerobot;
pub mod video;

use std::collections::BTreeMap;
use std::fmt;
use std::path::{Path, PathBuf};
use std::time::Instant;

use policy_service::serve::request::Embodiments;
use schemas::embodiment::Embodiment;
use serde::Serialize;

use crate::dataset::{p50_max, session_episodes, DatasetError, Episode, SkipReason};
use video::VideoError;

/// Why a dataset could not be written or read. Import errors name the file and the field.
#[derive(Debug, thiserror::Error)]
pub enum FormatError {
    #[error(transparent)]
    Dataset(#[from] DatasetError),
    #[error(transparent)]
    Video(#[from] VideoError),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{file}: {field}: {message}")]
    Field {
        file: PathBuf,
        field: String,
        message: String,
    },
    #[error("--out {0} exists and is not empty; export never overwrites a dataset")]
    OutExists(PathBuf),
    #[error("{0}: no episodes to export (every session was empty, failed or unknown)")]
    NoEpisodes(String),
}

impl FormatError {
    /// A missing or mis-shaped field of `file`.
    pub fn field(file: &Path, field: impl Into<String>, message: impl fmt::Display) -> Self {
        FormatError::Field {
            file: file.to_path_buf(),
            field: field.into(),
            message: message.to_string(),
        }
    }
}

/// `path`'s I/O error.
pub(crate) fn io(path: &Path) -> impl FnOnce(std::io::Error) -> FormatError + '_ {
    move |source| FormatError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// The dataset formats `export` writes and `train --data` reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Format {
    /// LeRobotDataset v3.0: parquet tables and one H.264 MP4 per camera.
    Lerobot,
    /// RDT / ALOHA HDF5: one file per episode, JPEG frames, the instruction JSON beside them.
    Hdf5,
}

/// A session left out of an export, and why.
#[derive(Debug, Clone, Serialize)]
pub struct Skipped {
    pub file: PathBuf,
    pub reason: String,
}

/// What an export wrote and how the resampling moved things.
#[derive(Debug, Clone, Serialize)]
pub struct ExportReport {
    pub format: Format,
    pub out: PathBuf,
    pub sessions: usize,
    pub episodes: usize,
    /// Rows (control ticks) written.
    pub frames: usize,
    /// Camera frames written (rows x cameras).
    pub camera_frames: usize,
    /// Size of everything written under `out`.
    pub bytes: u64,
    /// Wall time of the whole export, reading the sessions included.
    pub seconds: f64,
    /// Seconds of robot time the rows cover (frames / fps).
    pub recorded_s: f64,
    /// |tick stamp - grid time| over all rows, ms (p50, max).
    pub tick_offset_ms: (f64, f64),
    /// Age of each camera's nearest-earlier frame at its tick, ms (p50, max).
    pub frame_lag_ms: BTreeMap<String, (f64, f64)>,
    /// Ticks the episodes left out, by reason (not running, no state, ...).
    pub ticks_left_out: BTreeMap<String, usize>,
    pub skipped: Vec<Skipped>,
}

impl ExportReport {
    pub fn frames_per_s(&self) -> f64 {
        self.frames as f64 / self.seconds.max(1e-9)
    }

    pub fn mb_per_s(&self) -> f64 {
        self.bytes as f64 / 1e6 / self.seconds.max(1e-9)
    }
}

impl fmt::Display for ExportReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "exported {} sessions -> {} episodes, {} frames ({} camera frames, {:.1} s of robot time) to {} ({:?})",
            self.sessions,
            self.episodes,
            self.frames,
            self.camera_frames,
            self.recorded_s,
            self.out.display(),
            self.format
        )?;
        writeln!(
            f,
            "{:.1} MB in {:.2} s: {:.0} frames/s, {:.1} MB/s ({:.1}x real time)",
            self.bytes as f64 / 1e6,
            self.seconds,
            self.frames_per_s(),
            self.mb_per_s(),
            self.recorded_s / self.seconds.max(1e-9)
        )?;
        writeln!(
            f,
            "resampling (nearest earlier frame onto the control grid): tick vs grid time p50 {:.2} ms, max {:.2} ms",
            self.tick_offset_ms.0, self.tick_offset_ms.1
        )?;
        for (cam, (p50, max)) in &self.frame_lag_ms {
            writeln!(
                f,
                "  {cam}: frame age at its tick p50 {p50:.2} ms, max {max:.2} ms"
            )?;
        }
        if !self.ticks_left_out.is_empty() {
            writeln!(f, "ticks left out: {:?}", self.ticks_left_out)?;
        }
        for s in &self.skipped {
            writeln!(f, "skipped {}: {}", s.file.display(), s.reason)?;
        }
        Ok(())
    }
}

/// The control rate as the integer frame rate both formats store.
pub(crate) fn fps_of(e: &Embodiment) -> Result<u32, FormatError> {
    let fps = e.control_hz.round();
    if (e.control_hz - fps).abs() > 1e-6 || fps < 1.0 {
        return Err(FormatError::field(
            Path::new(&e.name),
            "control_hz",
            format!(
                "{}: a dataset's fps is a whole number of frames per second",
                e.control_hz
            ),
        ));
    }
    Ok(fps as u32)
}

/// Exports `sessions` to `out` in `format`; `out` must not exist or be empty.
pub fn export(
    sessions: &[PathBuf],
    format: Format,
    out: &Path,
    embodiments: &Embodiments,
) -> Result<ExportReport, FormatError> {
    let started = Instant::now();
    if out.read_dir().is_ok_and(|mut d| d.next().is_some()) {
        return Err(FormatError::OutExists(out.to_path_buf()));
    }
    let mut episodes: Vec<Episode> = Vec::new();
    let mut skipped = Vec::new();
    let mut ticks_left_out: BTreeMap<String, usize> = BTreeMap::new();
    for file in sessions {
        let (eps, report) = session_episodes(file, embodiments)?;
        for (reason, n) in &report.skipped {
            *ticks_left_out.entry(reason.to_string()).or_default() += n;
        }
        if report
            .skipped
            .contains_key(SkipReason::FailedEpisode.name())
        {
            skipped.push(Skipped {
                file: file.clone(),
                reason: "the episode record says it failed: not a demonstration".into(),
            });
        } else if eps.is_empty() {
            skipped.push(Skipped {
                file: file.clone(),
                reason: format!(
                    "no running ticks with state and instruction ({:?})",
                    report.skipped
                ),
            });
        }
        episodes.extend(eps);
    }
    let Some(first) = episodes.first() else {
        return Err(FormatError::NoEpisodes(out.display().to_string()));
    };
    let embodiment = embodiments
        .get(&first.embodiment)
        .cloned()
        .ok_or_else(|| FormatError::field(&first.source, "embodiment", &first.embodiment))?;
    if let Some(other) = episodes.iter().find(|e| e.embodiment != embodiment.name) {
        return Err(FormatError::field(
            &other.source,
            "embodiment",
            format!(
                "{} differs from {} of the first session: one dataset is one embodiment",
                other.embodiment, embodiment.name
            ),
        ));
    }
    let fps = fps_of(&embodiment)?;
    std::fs::create_dir_all(out).map_err(io(out))?;
    let bytes = match format {
        Format::Lerobot => lerobot::write(&episodes, &embodiment, fps, out)?,
        Format::Hdf5 => hdf5::write(&episodes, &embodiment, fps, out)?,
    };
    let (offsets, lags) = resampling(&episodes, fps);
    let frames: usize = episodes.iter().map(|e| e.rows.len()).sum();
    Ok(ExportReport {
        format,
        out: out.to_path_buf(),
        sessions: sessions.len(),
        episodes: episodes.len(),
        frames,
        camera_frames: frames * embodiment.cameras.len(),
        bytes,
        seconds: started.elapsed().as_secs_f64(),
        recorded_s: frames as f64 / f64::from(fps),
        tick_offset_ms: p50_max(&offsets),
        frame_lag_ms: lags.into_iter().map(|(c, v)| (c, p50_max(&v))).collect(),
        ticks_left_out,
        skipped,
    })
}

/// Each row's distance from its grid time (first tick + k / fps), and each frame's age at its
/// tick, in ms.
fn resampling(episodes: &[Episode], fps: u32) -> (Vec<f64>, BTreeMap<String, Vec<f64>>) {
    let mut offsets = Vec::new();
    let mut lags: BTreeMap<String, Vec<f64>> = BTreeMap::new();
    for e in episodes {
        let Some(t0) = e.rows.first().map(|r| r.stamp_ns) else {
            continue;
        };
        for (k, row) in e.rows.iter().enumerate() {
            let grid = k as f64 * 1e9 / f64::from(fps);
            offsets.push(((row.stamp_ns - t0) as f64 - grid).abs() * 1e-6);
            for (cam, f) in e.cameras.iter().zip(&row.frames) {
                if let Some(f) = f {
                    lags.entry(cam.clone())
                        .or_default()
                        .push(row.stamp_ns.saturating_sub(f.stamp_ns) as f64 * 1e-6);
                }
            }
        }
    }
    (offsets, lags)
}

/// Sum of the sizes of every file under `dir`.
pub(crate) fn tree_bytes(dir: &Path) -> u64 {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return 0;
    };
    entries
        .filter_map(Result::ok)
        .map(|e| {
            let p = e.path();
            if p.is_dir() {
                tree_bytes(&p)
            } else {
                e.metadata().map(|m| m.len()).unwrap_or(0)
            }
        })
        .sum()
}

/// JPEG quality of frames decoded from a video and handed to the sample path.
pub(crate) const REENCODE_QUALITY: u8 = 95;

/// RGB to the JPEG bytes a request carries.
pub(crate) fn rgb_to_jpeg(
    file: &Path,
    field: &str,
    rgb: &[u8],
    width: usize,
    height: usize,
) -> Result<Vec<u8>, FormatError> {
    let mut out = Vec::new();
    let (w, h) = (
        u16::try_from(width).map_err(|e| FormatError::field(file, field, e))?,
        u16::try_from(height).map_err(|e| FormatError::field(file, field, e))?,
    );
    jpeg_encoder::Encoder::new(&mut out, REENCODE_QUALITY)
        .encode(rgb, w, h, jpeg_encoder::ColorType::Rgb)
        .map_err(|e| FormatError::field(file, field, e))?;
    Ok(out)
}

/// A JPEG frame decoded to RGB (`width`, `height`, pixels), as the service decodes it.
pub(crate) fn jpeg_to_rgb(
    file: &Path,
    field: &str,
    jpeg: &[u8],
) -> Result<(usize, usize, Vec<u8>), FormatError> {
    let img = policy_service::encoders::image::RgbImage::from_jpeg(jpeg)
        .map_err(|e| FormatError::field(file, field, e))?;
    Ok((img.width(), img.height(), img.data().to_vec()))
}
