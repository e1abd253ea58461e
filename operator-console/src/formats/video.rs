//! H.264 in MP4, the video half of a LeRobotDataset: one file per camera, one frame per row.
//!
//! H.264 rather than LeRobot's default AV1: both decode in LeRobot's readers (PyAV, torchcodec),
//! but the `openh264` crate encodes *and* decodes (the import needs both) from Cisco's C source
//! vendored in the crate and compiled with `cc`, while AV1 in Rust means rav1e to encode (a
//! long build, nasm for speed) and a C decoder (dav1d, meson) to read back. Baseline profile,
//! yuv420p, every row a frame (frame skipping off), a keyframe every [`KEYFRAME_INTERVAL`]
//! frames so a reader seeking to any row decodes at most one frame before it.

use std::fs::File;
use std::io::{BufWriter, Cursor};
use std::path::{Path, PathBuf};

use openh264::decoder::{Decoder, DecoderConfig, Flush};
use openh264::encoder::{
    Complexity, Encoder, EncoderConfig, FrameRate, IntraFramePeriod, QpRange, RateControlMode,
};
use openh264::formats::{RgbSliceU8, YUVBuffer, YUVSource};
use openh264::OpenH264API;

/// Frames between keyframes: LeRobot's own encoder setting (`g = 2`).
pub const KEYFRAME_INTERVAL: u32 = 2;
/// Quantiser range (rate control off: quality, not bitrate, is fixed): near-transparent at
/// camera resolutions.
const QP: QpRange = QpRange::new(16, 26);
/// Track time units per frame (ffmpeg's 12800 per second at 25 fps).
const TICKS_PER_FRAME: u32 = 512;

/// Why a video could not be written or read.
#[derive(Debug, thiserror::Error)]
pub enum VideoError {
    #[error("{path}: {message}")]
    Codec { path: PathBuf, message: String },
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
}

fn codec(path: &Path, message: impl std::fmt::Display) -> VideoError {
    VideoError::Codec {
        path: path.to_path_buf(),
        message: message.to_string(),
    }
}

/// The NAL units of an Annex B stream, without their start codes.
fn nal_units(annex_b: &[u8]) -> impl Iterator<Item = &[u8]> {
    let mut starts = Vec::new();
    let mut i = 0;
    while i + 3 <= annex_b.len() {
        if annex_b[i..i + 3] == [0, 0, 1] {
            starts.push((i, i + 3));
            i += 3;
        } else {
            i += 1;
        }
    }
    let ends: Vec<usize> = starts
        .iter()
        .skip(1)
        .map(|&(s, _)| {
            if s > 0 && annex_b[s - 1] == 0 {
                s - 1
            } else {
                s
            }
        })
        .chain(std::iter::once(annex_b.len()))
        .collect();
    starts
        .into_iter()
        .zip(ends)
        .map(move |((_, body), end)| &annex_b[body..end])
}

/// One camera's video being written.
pub struct VideoWriter {
    path: PathBuf,
    encoder: Encoder,
    mp4: mp4::Mp4Writer<BufWriter<File>>,
    width: usize,
    height: usize,
    fps: u32,
    frames: u64,
    track: bool,
    yuv: YUVBuffer,
}

impl VideoWriter {
    /// Starts `path` for `width x height` frames at `fps` (even dimensions: 4:2:0 chroma).
    pub fn create(path: &Path, width: usize, height: usize, fps: u32) -> Result<Self, VideoError> {
        if !width.is_multiple_of(2) || !height.is_multiple_of(2) || width == 0 || height == 0 {
            return Err(codec(
                path,
                format!("{width}x{height}: H.264 4:2:0 needs even, non-zero dimensions"),
            ));
        }
        let config = EncoderConfig::new()
            .max_frame_rate(FrameRate::from_hz(fps as f32))
            .rate_control_mode(RateControlMode::Off)
            .qp(QP)
            .skip_frames(false)
            .complexity(Complexity::Low)
            .intra_frame_period(IntraFramePeriod::from_num_frames(KEYFRAME_INTERVAL))
            .num_threads(1);
        let encoder = Encoder::with_api_config(OpenH264API::from_source(), config)
            .map_err(|e| codec(path, e))?;
        let file = File::create(path).map_err(|source| VideoError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let config = mp4::Mp4Config {
            major_brand: "isom".parse().map_err(|e| codec(path, e))?,
            minor_version: 512,
            compatible_brands: ["isom", "iso2", "avc1", "mp41"]
                .iter()
                .map(|b| b.parse())
                .collect::<Result<_, _>>()
                .map_err(|e| codec(path, e))?,
            timescale: fps * TICKS_PER_FRAME,
        };
        let mp4 = mp4::Mp4Writer::write_start(BufWriter::new(file), &config)
            .map_err(|e| codec(path, e))?;
        Ok(VideoWriter {
            path: path.to_path_buf(),
            encoder,
            mp4,
            width,
            height,
            fps,
            frames: 0,
            track: false,
            yuv: YUVBuffer::new(width, height),
        })
    }

    /// Appends one RGB frame (`width * height * 3` bytes).
    pub fn push_rgb(&mut self, rgb: &[u8]) -> Result<(), VideoError> {
        if rgb.len() != self.width * self.height * 3 {
            return Err(codec(
                &self.path,
                format!(
                    "frame {}: {} bytes for {}x{} RGB",
                    self.frames,
                    rgb.len(),
                    self.width,
                    self.height
                ),
            ));
        }
        self.yuv
            .read_rgb8(RgbSliceU8::new(rgb, (self.width, self.height)));
        let stream = self
            .encoder
            .encode(&self.yuv)
            .map_err(|e| codec(&self.path, e))?;
        let annex_b = stream.to_vec();
        let (mut sps, mut pps, mut sample, mut sync) = (None, None, Vec::new(), false);
        for nal in nal_units(&annex_b) {
            match nal.first().map(|b| b & 0x1f) {
                Some(7) => sps = Some(nal.to_vec()),
                Some(8) => pps = Some(nal.to_vec()),
                Some(t) => {
                    sync |= t == 5;
                    sample.extend_from_slice(&(nal.len() as u32).to_be_bytes());
                    sample.extend_from_slice(nal);
                }
                None => {}
            }
        }
        if !self.track {
            let (Some(sps), Some(pps)) = (sps, pps) else {
                return Err(codec(&self.path, "the first frame carried no SPS/PPS"));
            };
            let avc = mp4::AvcConfig {
                width: self.width as u16,
                height: self.height as u16,
                seq_param_set: sps,
                pic_param_set: pps,
            };
            let mut track = mp4::TrackConfig::from(avc);
            track.timescale = self.fps * TICKS_PER_FRAME;
            self.mp4
                .add_track(&track)
                .map_err(|e| codec(&self.path, e))?;
            self.track = true;
        }
        if sample.is_empty() {
            return Err(codec(
                &self.path,
                format!("frame {}: the encoder skipped it", self.frames),
            ));
        }
        let s = mp4::Mp4Sample {
            start_time: self.frames * u64::from(TICKS_PER_FRAME),
            duration: TICKS_PER_FRAME,
            rendering_offset: 0,
            is_sync: sync,
            bytes: sample.into(),
        };
        self.mp4
            .write_sample(1, &s)
            .map_err(|e| codec(&self.path, e))?;
        self.frames += 1;
        Ok(())
    }

    /// Writes the index and closes the file; returns its size in bytes.
    pub fn finish(mut self) -> Result<u64, VideoError> {
        self.mp4.write_end().map_err(|e| codec(&self.path, e))?;
        let file = self
            .mp4
            .into_writer()
            .into_inner()
            .map_err(|e| codec(&self.path, e))?;
        file.sync_all().map_err(|source| VideoError::Io {
            path: self.path.clone(),
            source,
        })?;
        let len = file
            .metadata()
            .map_err(|source| VideoError::Io {
                path: self.path.clone(),
                source,
            })?
            .len();
        Ok(len)
    }
}

/// Decodes every frame of the H.264 track of `path` in order, handing `each` the frame's
/// index, its presentation time in seconds and its RGB pixels with width and height.
pub fn read<E: From<VideoError>>(
    path: &Path,
    mut each: impl FnMut(usize, f64, &[u8], usize, usize) -> Result<(), E>,
) -> Result<(), E> {
    let bytes = std::fs::read(path).map_err(|source| VideoError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let size = bytes.len() as u64;
    let mut mp4 =
        mp4::Mp4Reader::read_header(Cursor::new(bytes), size).map_err(|e| codec(path, e))?;
    let (id, track) = mp4
        .tracks()
        .iter()
        .find(|(_, t)| matches!(t.media_type(), Ok(mp4::MediaType::H264)))
        .ok_or_else(|| codec(path, "no H.264 track (only H.264 videos are read)"))?;
    let (id, count, timescale) = (*id, track.sample_count(), track.timescale().max(1));
    let (width, height) = (usize::from(track.width()), usize::from(track.height()));
    let mut params = Vec::new();
    for set in [
        track.sequence_parameter_set().map_err(|e| codec(path, e))?,
        track.picture_parameter_set().map_err(|e| codec(path, e))?,
    ] {
        params.extend_from_slice(&[0, 0, 0, 1]);
        params.extend_from_slice(set);
    }
    let mut decoder = Decoder::with_api_config(
        OpenH264API::from_source(),
        DecoderConfig::new().flush_after_decode(Flush::Flush),
    )
    .map_err(|e| codec(path, e))?;
    let mut packet = Vec::new();
    let mut rgb = vec![0; width * height * 3];
    for i in 1..=count {
        let Some(sample) = mp4.read_sample(id, i).map_err(|e| codec(path, e))? else {
            return Err(codec(path, format!("sample {i} of {count} is missing")).into());
        };
        packet.clear();
        if sample.is_sync {
            packet.extend_from_slice(&params);
        }
        let mut rest = &sample.bytes[..];
        while rest.len() >= 4 {
            let n = u32::from_be_bytes([rest[0], rest[1], rest[2], rest[3]]) as usize;
            let nal = rest
                .get(4..4 + n)
                .ok_or_else(|| codec(path, format!("sample {i}: NAL unit runs past the sample")))?;
            packet.extend_from_slice(&[0, 0, 0, 1]);
            packet.extend_from_slice(nal);
            rest = &rest[4 + n..];
        }
        let image = decoder
            .decode(&packet)
            .map_err(|e| codec(path, format!("sample {i}: {e}")))?
            .ok_or_else(|| codec(path, format!("sample {i} gave no picture")))?;
        let (w, h) = image.dimensions();
        if (w, h) != (width, height) {
            return Err(codec(
                path,
                format!("sample {i} is {w}x{h}, the track says {width}x{height}"),
            )
            .into());
        }
        image.write_rgb8(&mut rgb);
        let t = sample.start_time as f64 / f64::from(timescale);
        each(i as usize - 1, t, &rgb, w, h)?;
    }
    Ok(())
}
