//! RDT's observation and instruction encoders: what turns camera frames into the
//! `(1, 6 * 729, 1152)` image tokens and an instruction into the `(1, L, 4096)` language tokens.
//!
//! # Images
//!
//! - [`ImagePreprocessor`] / [`preprocess_jpeg`]: RDT's exact preprocessing (JPEG -> RGB ->
//!   `expand2square` with grey 127 -> Pillow-exact bicubic resize -> `(x/255 - 0.5) / 0.5`, CHW).
//! - [`SiglipVision`]: the so400m-patch14-384 tower (or any SigLIP vision config), loaded strictly
//!   from safetensors under `vision_model.*`; `forward((N,3,S,S)) -> (N, 729, 1152)`.
//! - [`ImageEncoder`]: frames -> tokens with a frame-feature cache keyed by [`FrameKey`]
//!   (`FrameKey::of_jpeg(camera, bytes)`), so the `t-1` frames of a request that were the `t`
//!   frames of the previous one are not encoded again.
//!   [`ImageEncoder::encode_observation`] takes the `t-1` and `t` [`CameraFrames`] and returns the
//!   tokens in RDT's order `[ext, right, left]_{t-1} ++ [ext, right, left]_t`; a `None` camera is a
//!   grey image, as in RDT.
//!
//! ```no_run
//! # use policy_service::encoders::*;
//! # fn demo(jpeg_prev: &[u8], jpeg_now: &[u8]) -> Result<(), EncoderError> {
//! let dev = candle_core::Device::Cpu;
//! let tower = SiglipVision::from_files("siglip/config.json".as_ref(), &["siglip/model.safetensors"], &dev, candle_core::DType::F32)?;
//! let images = ImageEncoder::new(tower, 64);
//! let prev = CameraFrames { exterior: Some(Frame::jpeg("cam_high", jpeg_prev)), ..Default::default() };
//! let now = CameraFrames { exterior: Some(Frame::jpeg("cam_high", jpeg_now)), ..Default::default() };
//! let img_tokens = images.encode_observation(&prev, &now)?; // (1, 4374, 1152)
//! println!("{:?}", images.cache_stats());
//! # let _ = img_tokens; Ok(()) }
//! ```
//!
//! # Instructions
//!
//! - [`InstructionEncoder::T5`]: [`T5Encoder`] (own implementation with attention-mask support,
//!   HF names) with a [`T5Tokenizer`] read from `tokenizer.json` or converted from the
//!   `spiece.model` that `google/t5-v1_1-xxl` ships ([`T5Tokenizer::from_spiece_model`]).
//! - [`InstructionEncoder::Precomputed`]: a [`PrecomputedEmbeddings`] table loaded from RDT's
//!   `.pt` files (`{"instruction", "embeddings": (1,L,4096)}` or a bare `(L,4096)` tensor) or from
//!   safetensors whose tensor names are the instruction texts.
//! - [`CachedInstructionEncoder`]: either of them behind a text-keyed cache.
//!
//! Both caches are [`LruCache`]s and report [`CacheStats`] (hits, misses, evictions).
//!
//! # Benchmark
//!
//! [`bench::bench_rows`] times RDT's preprocessing of a 640x480 frame and the so400m tower with
//! random weights, for `policy-service bench` to print.
//!
//! # Parity
//!
//! `policy-service verify` checks all of it against `golden/encoders.safetensors` (HF
//! `transformers` outputs; golden kind `encoders`, checked in the `verify` module, which depends
//! on this one and not the other way round).

pub mod bench;
pub mod cache;
pub mod designed;
pub mod error;
pub mod image;
pub mod image_encoder;
pub mod instruction;
pub mod siglip;
pub mod t5;
pub mod tokenizer;
pub mod torch_pt;
pub mod weights;

pub use cache::{CacheStats, LruCache};
pub use error::EncoderError;
pub use image::{preprocess_jpeg, ImagePreprocessor, PixelValues, RgbImage, RDT_BACKGROUND};
pub use image_encoder::{
    rdt_image_order, CameraFrames, Frame, FrameKey, FrameSource, ImageEncoder,
};
pub use instruction::{CachedInstructionEncoder, InstructionEncoder, PrecomputedEmbeddings};
pub use siglip::SiglipVision;
pub use t5::{T5Config, T5Encoder};
pub use tokenizer::{T5Tokenizer, TokenBatch, RDT_MAX_TOKENS};
pub use torch_pt::{read_pt_embedding, PtEmbedding};
pub use weights::WeightFiles;
