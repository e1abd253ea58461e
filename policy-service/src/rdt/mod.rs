//! RDT (Robotics Diffusion Transformer) in candle, faithful to the official PyTorch code
//! (`thu-ml/RoboticsDiffusionTransformer`, timm 1.0.3, diffusers 0.27.2) so official weights load
//! strictly and match to f32 precision.
//!
//! - [`config`]: sizes and the JSON formats they come in.
//! - Weights come through [`crate::weights`] (shared with the encoders): safetensors /
//!   torch-pickle state dicts, strict loading, random init.
//! - [`model::Rdt`]: the transformer; [`runner::RdtRunner`]: adaptors + sampler (`predict`).
//! - [`scheduler`]: `squaredcos_cap_v2`, DDPM `add_noise`, DPM-Solver++ 2M.
//!
//! The layers run f32 on the CPU through the fused kernels of [`crate::kernels`], and through
//! candle's ops otherwise.

pub mod adaptor;
pub mod attention;
pub mod block;
pub mod config;
pub mod embedding;
pub mod error;
pub mod frame_cache;
pub mod guidance;
pub mod linear;
pub mod model;
pub mod norm;
pub mod runner;
pub mod scheduler;
pub mod trace;
pub use crate::weights::{StateDict, WeightsError};
pub use config::{AdaptorKind, NormKind, RdtConfig, RunnerConfig, SchedulerConfig};
pub use error::{InputError, RdtError};
pub use frame_cache::{FrameCacheStats, FrameId};
pub use guidance::{Guidance, GuidanceForm, PrefixTarget, VjpGuide};
pub use model::Rdt;
pub use runner::{Conditions, Frame, ImageInput, InitialNoise, RdtRunner, RunnerOptions};
pub use trace::Trace;
