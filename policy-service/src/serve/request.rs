//! One inference request from bytes to model inputs: decode, validate, map to the unified space.
//!
//! Everything a client can get wrong is caught here, before a request joins a batch, so a bad
//! request costs one error reply and never fails the forward pass of other robots. Each failure
//! is a [`RequestError`] with the wire [`ErrorKind`] it is answered with.

use super::config::Limits;
use crate::encoders::{CacheStats, FrameKey, ImagePreprocessor, LruCache, RgbImage};
use schemas::codec::{self, DecodeError};
use schemas::embodiment::Embodiment;
use schemas::messages::{ErrorKind, InferenceRequest};
use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;
use zenoh::bytes::Encoding;

/// Why a request is refused: the kind answered on the wire and a message for a person.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{}: {message}", kind_name(*.kind))]
pub struct RequestError {
    pub kind: ErrorKind,
    pub message: String,
}

impl RequestError {
    pub fn new(kind: ErrorKind, message: impl Into<String>) -> Self {
        RequestError {
            kind,
            message: message.into(),
        }
    }
}

/// The short counter name of an error kind (`bad_image` for `ERROR_KIND_BAD_IMAGE`).
pub fn kind_name(kind: ErrorKind) -> String {
    kind.as_str_name()
        .trim_start_matches("ERROR_KIND_")
        .to_ascii_lowercase()
}

/// A client's string as an error message quotes it: at most 64 characters, so that a reply
/// echoing a megabyte of "embodiment name" stays a small ErrorReply.
pub fn echo(s: &str) -> String {
    match s.char_indices().nth(64) {
        None => format!("{s:?}"),
        Some((cut, _)) => format!("{:?}... ({} bytes)", &s[..cut], s.len()),
    }
}

/// The wire kind a decode failure is answered with.
fn decode_error_kind(e: &DecodeError) -> ErrorKind {
    match e {
        DecodeError::Oversize { .. } => ErrorKind::TooLarge,
        DecodeError::ProtocolVersion { .. } => ErrorKind::ProtocolVersion,
        DecodeError::NonFinite { field, .. }
        | DecodeError::WrongDims { field, .. }
        | DecodeError::Invalid { field, .. }
            if field.starts_with("state") =>
        {
            ErrorKind::BadState
        }
        DecodeError::NonFinite { field, .. }
        | DecodeError::WrongDims { field, .. }
        | DecodeError::Invalid { field, .. }
            if field.starts_with("prefix") =>
        {
            ErrorKind::BadPrefix
        }
        DecodeError::Invalid { field, .. } if field.starts_with("images") => ErrorKind::BadImage,
        _ => ErrorKind::Decode,
    }
}

/// The embodiments a service accepts: the built-in files plus those its config names.
#[derive(Debug, Clone)]
pub struct Embodiments {
    by_name: HashMap<String, Arc<Embodiment>>,
}

/// An embodiment file from the service config that cannot be used.
#[derive(Debug, thiserror::Error)]
#[error("embodiment {path}: {source}")]
pub struct EmbodimentFileError {
    pub path: PathBuf,
    #[source]
    pub source: schemas::embodiment::EmbodimentError,
}

impl Embodiments {
    /// The built-in embodiments and the given files (a file may replace a built-in by name).
    pub fn load(files: &[PathBuf]) -> Result<Self, EmbodimentFileError> {
        let mut by_name = HashMap::new();
        for (name, _) in schemas::embodiment::BUILTIN {
            let e = Embodiment::builtin(name).map_err(|source| EmbodimentFileError {
                path: PathBuf::from(format!("built-in {name}")),
                source,
            })?;
            by_name.insert(name.to_string(), Arc::new(e));
        }
        for path in files {
            let e = Embodiment::load(path).map_err(|source| EmbodimentFileError {
                path: path.clone(),
                source,
            })?;
            by_name.insert(e.name.clone(), Arc::new(e));
        }
        Ok(Embodiments { by_name })
    }

    /// The embodiment of that name.
    pub fn get(&self, name: &str) -> Option<&Arc<Embodiment>> {
        self.by_name.get(name)
    }

    /// Names, sorted, for error messages.
    pub fn names(&self) -> Vec<&str> {
        let mut names: Vec<&str> = self.by_name.keys().map(String::as_str).collect();
        names.sort_unstable();
        names
    }
}

/// One camera frame that passed validation.
#[derive(Debug, Clone)]
pub struct PreparedFrame {
    /// Content key for the image-feature cache.
    pub key: FrameKey,
    pub pixels: FramePixels,
}

/// A valid frame's pixels, in the form the image encoder takes them.
#[derive(Debug, Clone)]
pub enum FramePixels {
    /// Decoded here, padded to a square and resized to the vision tower's input (RDT's
    /// `expand2square` + bicubic), so the inference thread only normalises it.
    Resized(RgbImage),
    /// A frame validated by an earlier request (the t-1 frame that was the previous t frame):
    /// not decoded again; the encoder decodes it only if its features left the cache meanwhile.
    Jpeg(Vec<u8>),
}

/// A request ready for the model: validated, in the unified action space, frames decoded.
#[derive(Debug, Clone)]
pub struct PreparedRequest {
    pub request_id: u64,
    pub robot_id: String,
    pub embodiment: Arc<Embodiment>,
    /// The state in the 128-slot unified space (state units divided by the embodiment scales).
    pub unified_state: Vec<f32>,
    /// RDT's state and action mask: 1 on the slots the robot has.
    pub mask: Vec<f32>,
    pub control_hz: f32,
    pub instruction: String,
    pub instruction_id: u64,
    pub episode_id: u64,
    pub state_stamp_ns: u64,
    /// Seed of the initial diffusion noise (never 0 here: 0 on the wire is replaced).
    pub noise_seed: u64,
    /// Real-time chunking: the queue the robot will still execute, which the chunk continues.
    pub prefix: Option<Prefix>,
    /// Six frames in RDT's order `[ext, right, left]` of t-1, then of t; `None` = missing camera.
    pub frames: Vec<Option<PreparedFrame>>,
    /// Protobuf decode and message checks.
    pub decode_ns: u64,
    /// Embodiment mapping and JPEG decoding.
    pub preprocess_ns: u64,
}

/// A request's committed prefix (real-time chunking), in the unified space.
#[derive(Debug, Clone, PartialEq)]
pub struct Prefix {
    /// `steps x 128` row-major; step `j` is the action due at tick `j`.
    pub unified: Vec<f32>,
    pub steps: usize,
    /// Leading steps that execute before the reply arrives; the reply starts after them.
    pub committed: usize,
}

impl Prefix {
    /// The prefix of a decoded request (the codec checked its shape), or `None` without one.
    fn of(req: &mut InferenceRequest) -> Option<Prefix> {
        (req.prefix_steps > 0).then(|| Prefix {
            unified: std::mem::take(&mut req.prefix),
            steps: req.prefix_steps as usize,
            committed: req.committed_steps as usize,
        })
    }

    /// Refuses a prefix the model cannot continue: longer than its horizon, or committing
    /// every step (the reply would be empty).
    pub fn check(&self, horizon: usize) -> Result<(), RequestError> {
        if self.steps > horizon || self.committed >= horizon {
            return Err(RequestError::new(
                ErrorKind::BadPrefix,
                format!(
                    "prefix of {} steps ({} committed) for a model with a {horizon}-step horizon",
                    self.steps, self.committed
                ),
            ));
        }
        Ok(())
    }
}

/// Decodes the protobuf and checks what the message can check about itself.
pub fn decode(
    payload: &[u8],
    encoding: Option<&Encoding>,
    limits: &Limits,
) -> Result<InferenceRequest, RequestError> {
    if payload.len() > limits.max_request_bytes {
        return Err(RequestError::new(
            ErrorKind::TooLarge,
            format!(
                "request of {} bytes exceeds the {}-byte limit",
                payload.len(),
                limits.max_request_bytes
            ),
        ));
    }
    let encoding = encoding.cloned().unwrap_or_default();
    codec::decode::<InferenceRequest>(payload, &encoding)
        .map_err(|e| RequestError::new(decode_error_kind(&e), e.to_string()))
}

/// The request id inside bytes that failed validation (0 when they are not a request at all),
/// so that the error reply names the request it refuses.
pub fn request_id_of(payload: &[u8]) -> u64 {
    <InferenceRequest as prost::Message>::decode(payload)
        .map(|r| r.request_id)
        .unwrap_or(0)
}

/// Turns decoded requests into model inputs for one service: its embodiments, limits and image
/// input size, and a memo of the frames already found valid.
pub struct Preparer {
    pub embodiments: Embodiments,
    pub limits: Limits,
    pub images: ImagePreprocessor,
    validated: LruCache<FrameKey, ()>,
}

impl Preparer {
    /// `validated_frames` bounds the memo of valid frames (0 decodes every frame every time).
    pub fn new(
        embodiments: Embodiments,
        limits: Limits,
        images: ImagePreprocessor,
        validated_frames: usize,
    ) -> Self {
        Preparer {
            embodiments,
            limits,
            images,
            validated: LruCache::new(validated_frames),
        }
    }

    /// Hits and misses of the valid-frame memo.
    pub fn validated_stats(&self) -> CacheStats {
        self.validated.stats()
    }

    /// Validates a decoded request against its embodiment and the limits, maps its state to the
    /// unified space, and decodes and resizes the frames it has not seen before.
    pub fn prepare(
        &self,
        mut req: InferenceRequest,
        fallback_seed: u64,
        decode_ns: u64,
    ) -> Result<PreparedRequest, RequestError> {
        let started = Instant::now();
        let (embodiments, limits) = (&self.embodiments, &self.limits);
        let embodiment = embodiments.get(&req.embodiment).cloned().ok_or_else(|| {
            RequestError::new(
                ErrorKind::UnknownEmbodiment,
                format!(
                    "embodiment {} is not served here; known: {}",
                    echo(&req.embodiment),
                    embodiments.names().join(", ")
                ),
            )
        })?;
        let (unified, mask) = embodiment.state_to_unified(&req.state).map_err(|e| {
            RequestError::new(
                ErrorKind::BadState,
                format!("state for {}: {e}", embodiment.name),
            )
        })?;
        check_state_range(&embodiment, &req.state, limits.state_limit_margin)?;
        if req.instruction.len() > limits.max_instruction_bytes {
            return Err(RequestError::new(
                ErrorKind::TooLarge,
                format!(
                    "instruction of {} bytes exceeds the {}-byte limit",
                    req.instruction.len(),
                    limits.max_instruction_bytes
                ),
            ));
        }
        let frames = self.prepare_frames(&mut req, &embodiment)?;
        let prefix = Prefix::of(&mut req);
        let header = req.header.unwrap_or_default();
        Ok(PreparedRequest {
            request_id: req.request_id,
            robot_id: header.robot_id,
            embodiment,
            unified_state: unified.to_vec(),
            mask: mask.to_vec(),
            control_hz: req.control_hz,
            instruction: req.instruction,
            instruction_id: req.instruction_id,
            episode_id: req.episode_id,
            state_stamp_ns: req.state_stamp_ns,
            noise_seed: if req.noise_seed == 0 {
                fallback_seed.max(1)
            } else {
                req.noise_seed
            },
            prefix,
            frames,
            decode_ns,
            preprocess_ns: started.elapsed().as_nanos() as u64,
        })
    }
}

/// Refuses states far outside the joint limits (wrong units or wrong joint order); states just
/// past a limit, as sensors report at an end stop, pass.
fn check_state_range(
    embodiment: &Embodiment,
    state: &[f32],
    margin: f32,
) -> Result<(), RequestError> {
    for (j, &v) in embodiment.joints.iter().zip(state) {
        let slack = margin * (j.position_max - j.position_min);
        if v < j.position_min - slack || v > j.position_max + slack {
            return Err(RequestError::new(
                ErrorKind::BadState,
                format!(
                    "{} = {v} is outside its limits [{}, {}] (state units; margin {margin} of the range)",
                    j.name, j.position_min, j.position_max
                ),
            ));
        }
    }
    Ok(())
}

impl Preparer {
    /// Checks that each camera of the embodiment has exactly one entry per history slot (a frame
    /// or a `missing` mark) and decodes the new frames, in RDT's order. Takes the JPEG bytes
    /// out of the request.
    fn prepare_frames(
        &self,
        req: &mut InferenceRequest,
        embodiment: &Embodiment,
    ) -> Result<Vec<Option<PreparedFrame>>, RequestError> {
        let cams = &embodiment.cameras;
        let mut slots: Vec<Option<usize>> = vec![None; 2 * cams.len()];
        for (i, img) in req.images.iter().enumerate() {
            let c = cams.iter().position(|c| *c == img.camera).ok_or_else(|| {
                RequestError::new(
                    ErrorKind::BadImage,
                    format!(
                        "images[{i}]: camera {} is not one of {}'s cameras {cams:?}",
                        echo(&img.camera),
                        embodiment.name
                    ),
                )
            })?;
            let slot = img.history_index as usize * cams.len() + c;
            if slots[slot].replace(i).is_some() {
                return Err(RequestError::new(
                    ErrorKind::BadImage,
                    format!(
                        "images[{i}]: a second entry for camera {} at history index {}",
                        echo(&img.camera),
                        img.history_index
                    ),
                ));
            }
        }
        let mut frames = Vec::with_capacity(slots.len());
        for (slot, entry) in slots.into_iter().enumerate() {
            let camera = &cams[slot % cams.len()];
            let when = if slot < cams.len() {
                "t-1 (history_index 0)"
            } else {
                "t (history_index 1)"
            };
            let Some(i) = entry else {
                return Err(RequestError::new(
                    ErrorKind::MissingCamera,
                    format!("camera {camera:?} frame {when} is neither sent nor marked missing"),
                ));
            };
            let img = &mut req.images[i];
            if img.missing {
                frames.push(None);
                continue;
            }
            let at = format!("images[{i}] ({camera} at {when})");
            let data = std::mem::take(&mut img.data);
            let (key, pixels) = self
                .check_frame(camera, &img.format, data)
                .map_err(|(kind, m)| RequestError::new(kind, format!("{at}: {m}")))?;
            frames.push(Some(PreparedFrame { key, pixels }));
        }
        Ok(frames)
    }

    /// One frame's checks: format, size, dimensions, and (unless it was seen before) a full
    /// decode and resize.
    fn check_frame(
        &self,
        camera: &str,
        format: &str,
        data: Vec<u8>,
    ) -> Result<(FrameKey, FramePixels), (ErrorKind, String)> {
        let limits = &self.limits;
        if !format.eq_ignore_ascii_case("jpeg") {
            return Err((
                ErrorKind::BadImage,
                format!("format {}; only \"jpeg\" is accepted", echo(format)),
            ));
        }
        if data.is_empty() {
            return Err((
                ErrorKind::BadImage,
                "no image bytes and not marked missing".into(),
            ));
        }
        if data.len() > limits.max_image_bytes {
            return Err((
                ErrorKind::TooLarge,
                format!(
                    "{} bytes exceed the {}-byte image limit",
                    data.len(),
                    limits.max_image_bytes
                ),
            ));
        }
        let key = FrameKey::of_jpeg(camera, &data);
        if self.validated.get(&key).is_some() {
            return Ok((key, FramePixels::Jpeg(data)));
        }
        let (w, h) = jpeg_dimensions(&data).map_err(|m| (ErrorKind::BadImage, m))?;
        check_dimensions(w, h, limits)?;
        let bad = |e: crate::encoders::EncoderError| (ErrorKind::BadImage, e.to_string());
        let image = RgbImage::from_jpeg(&data).map_err(bad)?;
        let image = image
            .expand_to_square(self.images.background)
            .resize_bicubic(self.images.size, self.images.size)
            .map_err(bad)?;
        self.validated.insert(key, ());
        Ok((key, FramePixels::Resized(image)))
    }
}

/// The bounds on a frame's declared size, checked before any pixel is decoded: what decoding,
/// padding to a square and resizing would allocate is set by the header, not by the bytes sent.
fn check_dimensions(w: usize, h: usize, limits: &Limits) -> Result<(), (ErrorKind, String)> {
    let too_large = |m: String| Err((ErrorKind::TooLarge, m));
    if w > limits.max_image_side || h > limits.max_image_side {
        return too_large(format!(
            "{w}x{h} exceeds the {} pixel side limit",
            limits.max_image_side
        ));
    }
    if w * h > limits.max_image_pixels {
        return too_large(format!(
            "{w}x{h} = {} pixels exceeds the {}-pixel limit",
            w * h,
            limits.max_image_pixels
        ));
    }
    let (long, short) = (w.max(h), w.min(h).max(1));
    if long as f32 > limits.max_image_aspect * short as f32 {
        return too_large(format!(
            "{w}x{h} exceeds the aspect ratio limit {}:1 (padded to a square for the model)",
            limits.max_image_aspect
        ));
    }
    Ok(())
}

/// Width and height from the JPEG headers, without decoding the pixels. Also refuses a stream
/// without its end-of-image marker: the decoder fills a truncated frame with grey instead of
/// failing, and half a frame is not an observation.
fn jpeg_dimensions(bytes: &[u8]) -> Result<(usize, usize), String> {
    use zune_jpeg::zune_core::bytestream::ZCursor;
    let end = bytes.iter().rposition(|&b| b != 0).map_or(0, |i| i + 1);
    if end < 2 || bytes[end - 2..end] != [0xFF, 0xD9] {
        return Err("JPEG stream has no end-of-image marker (truncated?)".into());
    }
    use zune_jpeg::zune_core::options::DecoderOptions;
    // Any size a header can state (u16), so that an oversized frame is refused by the service's
    // own limits as too large, not by the decoder's as a bad image.
    let any = usize::from(u16::MAX);
    let options = DecoderOptions::default()
        .set_max_width(any)
        .set_max_height(any);
    let mut decoder = zune_jpeg::JpegDecoder::new_with_options(ZCursor::new(bytes), options);
    decoder
        .decode_headers()
        .map_err(|e| format!("not a JPEG: {e:?}"))?;
    let info = decoder.info().ok_or("not a JPEG: no frame header")?;
    Ok((usize::from(info.width), usize::from(info.height)))
}

#[cfg(test)]
mod tests {
    use super::*;
    use schemas::messages::CameraImage;
    use schemas::messages::HeaderSource;

    fn jpeg(w: usize, h: usize) -> Vec<u8> {
        let rgb: Vec<u8> = (0..w * h * 3).map(|i| (i * 7 % 251) as u8).collect();
        let mut out = Vec::new();
        jpeg_encoder::Encoder::new(&mut out, 90)
            .encode(&rgb, w as u16, h as u16, jpeg_encoder::ColorType::Rgb)
            .unwrap();
        out
    }

    fn request() -> InferenceRequest {
        let e = Embodiment::builtin("agilex_aloha").unwrap();
        let frame = jpeg(32, 24);
        let mut images = Vec::new();
        for h in 0..2 {
            for cam in &e.cameras {
                images.push(CameraImage {
                    camera: cam.clone(),
                    history_index: h,
                    missing: h == 0 && cam == "left_wrist",
                    stamp_ns: 1,
                    format: "jpeg".into(),
                    data: if h == 0 && cam == "left_wrist" {
                        vec![]
                    } else {
                        frame.clone()
                    },
                });
            }
        }
        InferenceRequest {
            header: Some(HeaderSource::new("r1").next()),
            request_id: 7,
            embodiment: e.name.clone(),
            state: e.home_state(),
            state_stamp_ns: 5,
            control_hz: 25.0,
            instruction: "pick".into(),
            images,
            ..Default::default()
        }
    }

    fn run(req: &InferenceRequest) -> Result<PreparedRequest, RequestError> {
        let limits = Limits::default();
        let bytes = codec::encode(req);
        let decoded = decode(
            &bytes,
            Some(&codec::encoding::<InferenceRequest>()),
            &limits,
        )?;
        Preparer::new(
            Embodiments::load(&[]).unwrap(),
            limits,
            ImagePreprocessor::rdt(16),
            0,
        )
        .prepare(decoded, 99, 0)
    }

    #[test]
    fn frames_seen_before_are_not_decoded_again() {
        let limits = Limits::default();
        let preparer = Preparer::new(
            Embodiments::load(&[]).unwrap(),
            limits.clone(),
            ImagePreprocessor::rdt(16),
            16,
        );
        let enc = codec::encoding::<InferenceRequest>();
        let bytes = codec::encode(&request());
        let first = preparer
            .prepare(decode(&bytes, Some(&enc), &limits).unwrap(), 1, 0)
            .unwrap();
        let second = preparer
            .prepare(decode(&bytes, Some(&enc), &limits).unwrap(), 1, 0)
            .unwrap();
        let kinds = |p: &PreparedRequest| -> Vec<&str> {
            p.frames
                .iter()
                .map(|f| match f.as_ref().map(|f| &f.pixels) {
                    None => "missing",
                    Some(FramePixels::Resized(img)) => {
                        assert_eq!((img.width(), img.height()), (16, 16));
                        "decoded"
                    }
                    Some(FramePixels::Jpeg(_)) => "seen",
                })
                .collect()
        };
        // One JPEG per camera is repeated at t-1 and t: decoded once, then recognised.
        assert_eq!(
            kinds(&first),
            ["decoded", "decoded", "missing", "seen", "seen", "decoded"]
        );
        assert_eq!(
            kinds(&second),
            ["seen", "seen", "missing", "seen", "seen", "seen"]
        );
        assert_eq!(preparer.validated_stats().misses, 3);
    }

    #[test]
    fn a_good_request_maps_to_unified_order() {
        let p = run(&request()).unwrap();
        assert_eq!(p.unified_state.len(), 128);
        assert_eq!(p.mask.iter().sum::<f32>(), 14.0);
        assert_eq!(p.frames.len(), 6);
        assert!(p.frames[2].is_none(), "left wrist t-1 is missing");
        assert!(p
            .frames
            .iter()
            .enumerate()
            .all(|(i, f)| i == 2 || f.is_some()));
        assert_eq!(p.noise_seed, 99);
        assert_eq!(p.robot_id, "r1");
        // The same bytes from the same camera share a cache key across history slots.
        assert_eq!(
            p.frames[0].as_ref().unwrap().key,
            p.frames[3].as_ref().unwrap().key
        );
        assert_ne!(
            p.frames[0].as_ref().unwrap().key,
            p.frames[1].as_ref().unwrap().key
        );
    }

    #[test]
    fn aloha_slots_and_gripper_scales_are_pinned_in_and_out() {
        // scripts/agilex_model.py: [left j0..j5, left gripper, right j0..j5, right gripper] ->
        // unified [50..55, 60, 0..5, 10]; the state's grippers / 4.7908 and / 4.7888, the
        // action's x 11.8997 and x 13.9231; cameras [exterior, right, left] per history slot.
        let mut r = request();
        r.state = vec![
            0.1, 0.5, -0.6, 0.2, -0.3, 0.4, 2.0, -0.2, 0.9, -1.1, -0.15, 0.25, -0.35, 3.1,
        ];
        let p = run(&r).unwrap();
        let u = &p.unified_state;
        assert_eq!((u[50], u[55]), (r.state[0], r.state[5]), "left arm");
        assert_eq!((u[0], u[5]), (r.state[7], r.state[12]), "right arm");
        assert_eq!(u[60], r.state[6] / 4.7908, "left gripper");
        assert_eq!(u[10], r.state[13] / 4.7888, "right gripper");
        let on: Vec<usize> = (0..128).filter(|&i| p.mask[i] == 1.0).collect();
        assert_eq!(on, [0, 1, 2, 3, 4, 5, 10, 50, 51, 52, 53, 54, 55, 60]);
        assert!((0..128)
            .filter(|i| !on.contains(i))
            .all(|i| u[i] == 0.0 && p.mask[i] == 0.0));
        let data = &r.images[0].data;
        let key = |f: &Option<PreparedFrame>| f.as_ref().unwrap().key;
        assert_eq!(key(&p.frames[0]), FrameKey::of_jpeg("exterior", data));
        assert_eq!(key(&p.frames[1]), FrameKey::of_jpeg("right_wrist", data));
        assert_eq!(key(&p.frames[5]), FrameKey::of_jpeg("left_wrist", data));

        let mut unified = vec![0f32; 2 * 128];
        unified[50] = 0.25;
        unified[60] = 0.5;
        unified[0] = -0.75;
        unified[10] = 1.0;
        unified[128 + 55] = 0.125;
        let native = p.embodiment.unified_to_native_chunk(&unified, 2).unwrap();
        assert_eq!((native[0], native[7]), (0.25, -0.75), "arms");
        assert_eq!(native[6], 0.5 * 11.8997, "left gripper");
        assert_eq!(native[13], 13.9231, "right gripper");
        assert_eq!(native[14 + 5], 0.125, "second step, left j5");
    }

    #[test]
    fn each_bad_input_has_its_kind() {
        let limits = Limits::default();
        let mut cases: Vec<(InferenceRequest, ErrorKind)> = Vec::new();
        let mut r = request();
        r.embodiment = "unknown_bot".into();
        cases.push((r, ErrorKind::UnknownEmbodiment));
        let mut r = request();
        r.state.pop();
        cases.push((r, ErrorKind::BadState));
        let mut r = request();
        r.state[0] = f32::NAN;
        cases.push((r, ErrorKind::BadState));
        let mut r = request();
        r.state[0] = 90.0; // degrees where radians are expected
        cases.push((r, ErrorKind::BadState));
        let mut r = request();
        r.images.remove(4);
        cases.push((r, ErrorKind::MissingCamera));
        let mut r = request();
        r.images[0].data = b"not a jpeg at all".to_vec();
        cases.push((r, ErrorKind::BadImage));
        let mut r = request();
        let half = r.images[0].data.len() / 2;
        r.images[0].data.truncate(half);
        cases.push((r, ErrorKind::BadImage));
        let mut r = request();
        r.images[1].camera = "top".into();
        cases.push((r, ErrorKind::BadImage));
        let mut r = request();
        let dup = r.images[0].clone();
        r.images.push(dup);
        cases.push((r, ErrorKind::BadImage));
        let mut r = request();
        r.images[0].format = "png".into();
        cases.push((r, ErrorKind::BadImage));
        let mut r = request();
        r.images[0].data = vec![0xff; limits.max_image_bytes + 1];
        cases.push((r, ErrorKind::TooLarge));
        let mut r = request();
        r.images[0].data = jpeg(8, limits.max_image_side + 1);
        cases.push((r, ErrorKind::TooLarge));
        let mut r = request();
        r.instruction = "x".repeat(limits.max_instruction_bytes + 1);
        cases.push((r, ErrorKind::TooLarge));
        let mut r = request();
        r.header.as_mut().unwrap().protocol_version = 99;
        cases.push((r, ErrorKind::ProtocolVersion));
        let mut r = request();
        r.control_hz = 0.0;
        cases.push((r, ErrorKind::Decode));
        for (i, (r, kind)) in cases.into_iter().enumerate() {
            let err = run(&r).expect_err(&format!("case {i} should fail"));
            assert_eq!(err.kind, kind, "case {i}: {err}");
        }
        let garbage = decode(
            b"\xff\xff\xff",
            Some(&codec::encoding::<InferenceRequest>()),
            &limits,
        )
        .unwrap_err();
        assert_eq!(garbage.kind, ErrorKind::Decode);
        let wrong_type = decode(
            &codec::encode(&request()),
            Some(&Encoding::TEXT_PLAIN),
            &limits,
        )
        .unwrap_err();
        assert_eq!(wrong_type.kind, ErrorKind::Decode);
        let big = decode(&vec![0; limits.max_request_bytes + 1], None, &limits).unwrap_err();
        assert_eq!(big.kind, ErrorKind::TooLarge);
    }

    /// A real 16x16 JPEG whose frame header claims `w x h`: a few hundred bytes.
    fn declaring(w: u16, h: u16) -> Vec<u8> {
        let mut j = jpeg(16, 16);
        let sof = j.windows(2).position(|m| m == [0xFF, 0xC0]).unwrap();
        j[sof + 5..sof + 7].copy_from_slice(&h.to_be_bytes());
        j[sof + 7..sof + 9].copy_from_slice(&w.to_be_bytes());
        j
    }

    #[test]
    fn declared_dimensions_are_refused_before_decoding() {
        for (w, h, mention) in [
            (60000, 60000, "side limit"),
            (4000, 4000, "16000000 pixels"),
            (4096, 16, "aspect ratio"),
        ] {
            let mut r = request();
            r.images[3].data = declaring(w, h);
            assert!(r.images[3].data.len() < 1024);
            let t = Instant::now();
            let err = run(&r).expect_err("refused");
            let took = t.elapsed();
            assert_eq!(err.kind, ErrorKind::TooLarge, "{w}x{h}: {err}");
            assert!(err.message.contains(mention), "{w}x{h}: {err}");
            assert!(
                took < std::time::Duration::from_millis(50),
                "{w}x{h} took {took:?}"
            );
        }
        // Within the bounds the same forged header is decoded (the decoder pads the missing
        // scan data): the refusals above come from the bounds, not from the forgery.
        let mut r = request();
        r.images[3].data = declaring(640, 480);
        run(&r).expect("a forged but small header decodes");
    }

    #[test]
    fn remote_strings_are_quoted_short() {
        let mut r = request();
        r.embodiment = "x".repeat(100_000);
        let err = run(&r).unwrap_err();
        assert_eq!(err.kind, ErrorKind::UnknownEmbodiment);
        assert!(err.message.len() < 300, "{} bytes", err.message.len());
        assert!(err.message.contains("(100000 bytes)"), "{}", err.message);
        assert_eq!(echo("wrist"), "\"wrist\"");
    }

    #[test]
    fn kind_names_are_short() {
        assert_eq!(kind_name(ErrorKind::BadImage), "bad_image");
        assert_eq!(kind_name(ErrorKind::TooLarge), "too_large");
    }
}
