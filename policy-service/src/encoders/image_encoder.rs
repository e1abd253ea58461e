//! Camera frames -> SigLIP tokens in RDT's order, with a per-frame feature cache.
//!
//! Consecutive requests share a frame: the `t` frame of one request is the `t-1` frame of the
//! next, so with the cache only the new frames pass through the tower (three instead of six for
//! three cameras).

use super::cache::{CacheStats, LruCache};
use super::error::{EncoderError, TensorContext};
use super::image::{ImagePreprocessor, PixelValues, RgbImage};
use super::siglip::SiglipVision;
use candle_core::Tensor;
use std::collections::HashMap;
use std::hash::{DefaultHasher, Hash, Hasher};

/// Identity of one camera frame, supplied by the caller (see [`FrameKey::of_jpeg`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct FrameKey(pub u128);

impl FrameKey {
    /// The key under which the features of the missing-camera image are cached.
    const MISSING: FrameKey = FrameKey(0);

    /// A 128-bit content hash of a camera's JPEG bytes: equal frames from the same camera get the
    /// same key however they arrive.
    pub fn of_jpeg(camera: &str, jpeg: &[u8]) -> FrameKey {
        let half = |salt: u8| {
            let mut h = DefaultHasher::new();
            salt.hash(&mut h);
            camera.hash(&mut h);
            jpeg.hash(&mut h);
            h.finish()
        };
        // Never collide with the reserved missing-camera key.
        FrameKey((u128::from(half(1)) << 64 | u128::from(half(2))).max(1))
    }
}

/// The pixels of one frame.
#[derive(Clone, Copy, Debug)]
pub enum FrameSource<'a> {
    /// Encoded JPEG bytes, as they travel in `foxglove.CompressedImage`.
    Jpeg(&'a [u8]),
    /// An already decoded image.
    Rgb(&'a RgbImage),
}

/// One camera frame; `key: None` means "do not cache".
#[derive(Clone, Copy, Debug)]
pub struct Frame<'a> {
    /// Cache key, usually [`FrameKey::of_jpeg`].
    pub key: Option<FrameKey>,
    /// The pixels.
    pub source: FrameSource<'a>,
}

impl<'a> Frame<'a> {
    /// A JPEG frame keyed by its content and camera name.
    pub fn jpeg(camera: &str, bytes: &'a [u8]) -> Self {
        Self {
            key: Some(FrameKey::of_jpeg(camera, bytes)),
            source: FrameSource::Jpeg(bytes),
        }
    }
}

/// The three RDT camera slots at one time step; `None` is a missing camera (a grey image).
#[derive(Clone, Copy, Debug, Default)]
pub struct CameraFrames<'a> {
    /// The exterior (high) camera.
    pub exterior: Option<Frame<'a>>,
    /// The right wrist camera.
    pub right_wrist: Option<Frame<'a>>,
    /// The left wrist camera.
    pub left_wrist: Option<Frame<'a>>,
}

impl<'a> CameraFrames<'a> {
    /// Slots in RDT's per-step order: exterior, right wrist, left wrist.
    pub fn ordered(&self) -> [Option<Frame<'a>>; 3] {
        [self.exterior, self.right_wrist, self.left_wrist]
    }
}

/// RDT's image order for one request: `[ext, right, left]` of `t-1`, then of `t`.
pub fn rdt_image_order<'a>(
    previous: &CameraFrames<'a>,
    current: &CameraFrames<'a>,
) -> [Option<Frame<'a>>; 6] {
    let [a, b, c] = previous.ordered();
    let [d, e, f] = current.ordered();
    [a, b, c, d, e, f]
}

/// The SigLIP tower with RDT's preprocessing and a frame-feature cache.
pub struct ImageEncoder {
    vision: SiglipVision,
    preprocessor: ImagePreprocessor,
    cache: LruCache<FrameKey, Tensor>,
}

impl ImageEncoder {
    /// Wraps a tower; `cache_frames` bounds the feature cache (0 disables it). Two requests'
    /// worth (`2 * 2 * cameras * replicas`) is enough for the t-1 reuse.
    pub fn new(vision: SiglipVision, cache_frames: usize) -> Self {
        let preprocessor = vision.preprocessor();
        Self {
            vision,
            preprocessor,
            cache: LruCache::new(cache_frames),
        }
    }

    /// The tower.
    pub fn vision(&self) -> &SiglipVision {
        &self.vision
    }

    /// The preprocessing applied to each frame.
    pub fn preprocessor(&self) -> &ImagePreprocessor {
        &self.preprocessor
    }

    /// Hits and misses of the frame cache.
    pub fn cache_stats(&self) -> CacheStats {
        self.cache.stats()
    }

    /// Encodes frames (a `None` slot is a missing camera) -> `(N, tokens, hidden)`. Frames not in
    /// the cache are preprocessed and run through the tower as one batch; keyed ones are cached.
    pub fn encode_frames(&self, frames: &[Option<Frame<'_>>]) -> Result<Tensor, EncoderError> {
        if frames.is_empty() {
            return Err(EncoderError::BadInput {
                what: "image encoder",
                reason: "no frames".into(),
            });
        }
        let key_of = |f: &Option<Frame<'_>>| match f {
            None => Some(FrameKey::MISSING),
            Some(f) => f.key,
        };
        let mut features: Vec<Option<Tensor>> = vec![None; frames.len()];
        // A frame that appears twice in one request (e.g. two missing cameras) is looked up and
        // encoded once.
        let mut found: HashMap<FrameKey, Tensor> = HashMap::new();
        // Frames to encode: (pixels, key, slots that receive the result).
        let mut todo: Vec<(PixelValues, Option<FrameKey>, Vec<usize>)> = Vec::new();
        for (slot, frame) in frames.iter().enumerate() {
            let key = key_of(frame);
            if let Some(k) = key {
                if let Some(pending) = todo.iter_mut().find(|t| t.1 == Some(k)) {
                    pending.2.push(slot);
                    continue;
                }
                if let Some(t) = found.get(&k).cloned().or_else(|| self.cache.get(&k)) {
                    found.insert(k, t.clone());
                    features[slot] = Some(t);
                    continue;
                }
            }
            let pixels = match frame {
                None => self.preprocessor.missing()?,
                Some(Frame {
                    source: FrameSource::Jpeg(b),
                    ..
                }) => self.preprocessor.preprocess_jpeg(b)?,
                Some(Frame {
                    source: FrameSource::Rgb(img),
                    ..
                }) => self.preprocessor.preprocess(img)?,
            };
            todo.push((pixels, key, vec![slot]));
        }
        if !todo.is_empty() {
            let pixels: Vec<PixelValues> = todo.iter().map(|t| t.0.clone()).collect();
            let out = self.vision.encode(&pixels)?;
            for (i, (_, key, slots)) in todo.into_iter().enumerate() {
                let f = out.get(i).ctx("splitting image features")?;
                if let Some(k) = key {
                    self.cache.insert(k, f.clone());
                }
                for s in slots {
                    features[s] = Some(f.clone());
                }
            }
        }
        let features: Vec<Tensor> = features.into_iter().flatten().collect();
        Tensor::stack(&features, 0).ctx("stacking image features")
    }

    /// One request's image tokens: the six frames in RDT's order, flattened to
    /// `(1, 6 * tokens, hidden)` (`(1, 4374, 1152)` for so400m), the layout `img_cond_pos_embed`
    /// expects.
    pub fn encode_observation(
        &self,
        previous: &CameraFrames<'_>,
        current: &CameraFrames<'_>,
    ) -> Result<Tensor, EncoderError> {
        let feats = self.encode_frames(&rdt_image_order(previous, current))?;
        let (n, t, h) = feats.dims3().ctx("image features")?;
        feats
            .reshape((1, n * t, h))
            .ctx("flattening image features")
    }
}
