//! `policy.toml`: what a service loads, where it listens, and how it batches.
//!
//! Every section but `[model]` has defaults, so the smallest useful file is two lines
//! (`service_id` and `model.config`). Paths in a file (checkpoints, model and tower configs,
//! encoders, embodiments, the Zenoh config file) are relative to the file's folder, as in the
//! agent's config, so a config works from any working directory.

use schemas::config_file::{parse_toml, read_text, relative_to_file, ConfigFileError};
use schemas::transport::{TransportError, ZenohSettings};
use serde::Deserialize;
use std::path::{Path, PathBuf};
use std::time::Duration;

/// A `policy.toml` that cannot be used, naming the file and the field.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error(transparent)]
    File(#[from] ConfigFileError),
    #[error("zenoh config: {0}")]
    Zenoh(#[from] TransportError),
}

/// The whole service configuration.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ServeConfig {
    /// The `<service>` chunk of `rdt/policy/<service>/...`; replicas need distinct ids.
    pub service_id: String,
    pub model: ModelSection,
    #[serde(default)]
    pub vision: VisionSection,
    #[serde(default)]
    pub language: LanguageSection,
    /// `[zenoh]`: `config_file`, `connect`, `listen`, `multicast_scouting` (the table all three
    /// programs share).
    #[serde(default)]
    pub zenoh: ZenohSettings,
    #[serde(default)]
    pub batching: BatchingSection,
    #[serde(default)]
    pub limits: Limits,
    #[serde(default)]
    pub caches: CacheSection,
    /// Embodiment files accepted besides the built-in ones (requests name embodiments; a
    /// request can never make the service read a path of its choosing).
    #[serde(default)]
    pub embodiments: Vec<PathBuf>,
    /// Answer queries on the whole `rdt/policy/*/infer` space, not only on this service's key.
    /// Replicas of one model keep this on: each query is then computed by exactly one of them,
    /// whichever key it names. Turn it off on every service when services with *different*
    /// models share a network and agents address them by name (a query on the wildcard then
    /// reaches all of them and each computes it).
    #[serde(default = "default_true")]
    pub anycast: bool,
    /// How often PolicyStatus is published.
    #[serde(default = "default_status_period_ms")]
    pub status_period_ms: u64,
}

/// `[model]`: the RDT runner.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelSection {
    /// `small` (the built-in demo model), `rdt-1b`, `rdt-170m`, or a path to a `config.json`.
    pub config: String,
    /// `pytorch_model.bin`, a `.safetensors` file, or a directory in the official layout.
    #[serde(default)]
    pub weights: Option<PathBuf>,
    /// Seeded random weights instead of a checkpoint: every chunk is then marked untrained.
    #[serde(default)]
    pub random_weights: bool,
    /// Seed of the random weights.
    #[serde(default)]
    pub seed: u64,
    /// Name reported in chunks and status; defaults to `config` (plus `-random`).
    #[serde(default)]
    pub model_id: Option<String>,
    #[serde(default)]
    pub dtype: DTypeName,
    /// `cpu`, `cuda` or `cuda:<ordinal>` (CUDA needs the crate's `cuda` feature).
    #[serde(default = "default_device")]
    pub device: String,
    /// How requests with a real-time-chunking prefix are guided: `identity` (RTC's inpainting
    /// with the identity Jacobian, about free) or `vjp` (the true Jacobian: one backward pass
    /// through a second, differentiable copy of the network per denoising step).
    #[serde(default)]
    pub rtc_guidance: crate::rdt::GuidanceForm,
    /// Scale of the initial diffusion noise (1: the official sampler). Below 1 the chunk moves
    /// from a sample toward the mean the model predicts (0: the mean's denoising path), trading
    /// the spread of its samples for precision where one mode is expected.
    #[serde(default = "default_noise_scale")]
    pub noise_scale: f32,
    /// How many samples each chunk is the mean of (1: the official sampler). Each sample draws
    /// its own initial noise, so where the model expects one mode their mean keeps it with a
    /// K-th of one sample's variance, for K times the DiT's work per request.
    #[serde(default = "default_samples")]
    pub samples: usize,
}

fn default_noise_scale() -> f32 {
    1.0
}

fn default_samples() -> usize {
    1
}

/// The most samples `[model] samples` may average.
pub const MAX_SAMPLES: usize = 64;

/// Weight dtypes a service can run in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DTypeName {
    #[default]
    F32,
    Bf16,
    F16,
}

impl DTypeName {
    /// The candle dtype.
    pub fn dtype(self) -> candle_core::DType {
        match self {
            DTypeName::F32 => candle_core::DType::F32,
            DTypeName::Bf16 => candle_core::DType::BF16,
            DTypeName::F16 => candle_core::DType::F16,
        }
    }

    /// The name as written in configs and status.
    pub fn name(self) -> &'static str {
        match self {
            DTypeName::F32 => "f32",
            DTypeName::Bf16 => "bf16",
            DTypeName::F16 => "f16",
        }
    }
}

/// `[vision]`: the SigLIP tower.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VisionSection {
    /// `so400m-patch14-384`, `small`, `so400m-shape` (so400m's token grid at 378 px, for random
    /// stand-ins), or a path to an HF `config.json`; defaults to the tower that matches the model
    /// (`small` for `small`, so400m otherwise).
    #[serde(default)]
    pub config: Option<String>,
    /// Safetensors file(s) of the tower (HF names, `vision_model.*`), or a directory holding
    /// `model.safetensors`. Required unless `model.random_weights`.
    #[serde(default)]
    pub weights: Option<PathBuf>,
    /// Keep only the first N transformer layers of a random tower (timing real-width models on
    /// a CPU without their checkpoints); refused with real weights.
    #[serde(default)]
    pub layers: Option<usize>,
    /// A seeded random tower instead of `weights`, frozen: what a checkpoint trained on such
    /// stand-in features (see `MODEL.md`) must be served with. Defaults to one derived from
    /// `model.seed` when `model.random_weights`.
    #[serde(default)]
    pub seed: Option<u64>,
    /// How the instruction reorders the tower's tokens before the DiT sees them (default:
    /// not at all).
    #[serde(default)]
    pub ground: Grounding,
}

/// `[vision] ground`: a designed step between the tower and the DiT that reads the instruction.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Grounding {
    /// The tower's tokens as they are.
    #[default]
    None,
    /// For a colour-centroid tower (`policy-service designed-tower --design centroids-only`):
    /// the colour the instruction names moves into the first colour's channels
    /// (`encoders::designed::NamedColourGrounding`).
    NamedColour,
}

/// `[language]`: how instructions become RDT's language tokens.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LanguageSection {
    /// `t5` (an encoder and its tokenizer), `precomputed` (a file of instruction embeddings) or
    /// `builtin` (an untrained T5 of the model's token width behind a character tokenizer built
    /// into the binary; random weights only). Defaults to `builtin` with random weights and
    /// `t5` otherwise.
    #[serde(default)]
    pub kind: Option<LanguageKind>,
    /// Layers of the `builtin` encoder (default: 2 for `small`, 1 otherwise).
    #[serde(default)]
    pub layers: Option<usize>,
    /// Seed of the `builtin` encoder's random weights: a checkpoint trained on its (frozen)
    /// features names it. Defaults to one derived from `model.seed` when `model.random_weights`.
    #[serde(default)]
    pub seed: Option<u64>,
    /// T5: a directory with `config.json`, `tokenizer.json` and `model*.safetensors`.
    #[serde(default)]
    pub t5: Option<PathBuf>,
    /// Precomputed: a safetensors file of instruction embeddings.
    #[serde(default)]
    pub embeddings: Option<PathBuf>,
}

/// Language paths.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LanguageKind {
    T5,
    Precomputed,
    Builtin,
}

/// `[batching]`: how concurrent requests share forward passes.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BatchingSection {
    /// Most requests in one forward pass.
    pub max_batch: usize,
    /// How long the first request of a batch may wait for others.
    pub max_wait_ms: f64,
    /// Requests waiting in all queues together before new ones are refused as overloaded.
    pub queue_capacity: usize,
    /// Threads that decode and validate requests (JPEG decoding) ahead of the model.
    pub preprocess_workers: usize,
    /// Requests of one robot (by header robot id) waiting for or in a forward pass; more are
    /// refused as overloaded, so one client cannot take the batch queue that all robots share
    /// (an agent has one request out, two while a chunk overlaps).
    pub max_in_flight_per_robot: usize,
    /// Holds every batch's replies this long after the forward pass, as a slower model or link
    /// would (latency experiments: `operator-console eval --added-latency-ms`); 0 in service.
    pub added_latency_ms: f64,
}

impl Default for BatchingSection {
    fn default() -> Self {
        BatchingSection {
            max_batch: 8,
            max_wait_ms: 5.0,
            queue_capacity: 64,
            preprocess_workers: 2,
            max_in_flight_per_robot: 4,
            added_latency_ms: 0.0,
        }
    }
}

impl BatchingSection {
    /// `max_wait_ms` as a duration.
    pub fn max_wait(&self) -> Duration {
        Duration::from_secs_f64(self.max_wait_ms.max(0.0) / 1000.0)
    }
}

/// `[limits]`: what a request may contain.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Limits {
    /// Whole encoded request.
    pub max_request_bytes: usize,
    /// One JPEG.
    pub max_image_bytes: usize,
    /// Width or height of one decoded image.
    pub max_image_side: usize,
    /// Width x height of one image, read from its header before it is decoded (a JPEG of a few
    /// hundred bytes can declare 4096x4096, 48 MiB of RGB).
    pub max_image_pixels: usize,
    /// Long side over short side of one image: RDT pads a frame to a square, so a 4096x1 frame
    /// would cost a 4096x4096 buffer.
    pub max_image_aspect: f32,
    /// Request bytes the service holds at once, from arrival to reply, over all clients; a
    /// query past it is answered "overloaded" at arrival.
    pub max_in_flight_bytes: usize,
    /// Instruction text, in UTF-8 bytes.
    pub max_instruction_bytes: usize,
    /// A state may lie outside its joint's limits by this fraction of the joint's range (sensor
    /// noise at an end stop) before it is refused (a units mix-up, degrees for radians).
    pub state_limit_margin: f32,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            max_request_bytes: schemas::codec::MAX_REQUEST_BYTES,
            max_image_bytes: 4 << 20,
            max_image_side: 4096,
            // 4K UHD.
            max_image_pixels: 3840 * 2160,
            // 32:9 panoramas pass.
            max_image_aspect: 4.0,
            // Eight requests of the largest size, or hundreds of typical ones (~200 KiB).
            max_in_flight_bytes: 128 << 20,
            max_instruction_bytes: 4096,
            state_limit_margin: 0.05,
        }
    }
}

/// `[caches]`: capacities (0 disables a cache).
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CacheSection {
    /// Instruction embeddings, by text.
    pub instructions: usize,
    /// Bytes the instruction embeddings may hold together (an RDT-1B embedding is 16 KiB per
    /// token in f32, so 256 long instructions would hold gigabytes).
    pub instruction_bytes: usize,
    /// Image features, by frame content.
    pub frames: usize,
}

impl Default for CacheSection {
    fn default() -> Self {
        // Frames: the t frames of 16 robots with 3 cameras, which become their t-1 frames.
        CacheSection {
            instructions: 256,
            instruction_bytes: 128 << 20,
            frames: 96,
        }
    }
}

fn default_device() -> String {
    "cpu".into()
}

fn default_true() -> bool {
    true
}

fn default_status_period_ms() -> u64 {
    1000
}

impl ServeConfig {
    /// Reads and checks a `policy.toml`; its paths are taken from the file's folder.
    pub fn load(path: impl AsRef<Path>) -> Result<Self, ConfigError> {
        let path = path.as_ref();
        let origin = path.display().to_string();
        let mut cfg: ServeConfig = parse_toml(&read_text(path)?, &origin)?;
        cfg.make_paths_relative_to(path);
        cfg.validate(&origin)?;
        Ok(cfg)
    }

    /// Parses and checks TOML text; `origin` names it in errors. With no file to be relative
    /// to, paths are taken as written (from the working directory).
    pub fn from_toml(text: &str, origin: &str) -> Result<Self, ConfigError> {
        let cfg: ServeConfig = parse_toml(text, origin)?;
        cfg.validate(origin)?;
        Ok(cfg)
    }

    /// Takes every relative path of the config from the folder of `file`. `model.config` and
    /// `vision.config` are paths only when they are not a built-in name.
    fn make_paths_relative_to(&mut self, file: &Path) {
        let name_or_path = |s: &mut String, is_builtin: fn(&str) -> bool| {
            if !is_builtin(s) {
                *s = relative_to_file(file, Path::new(s.as_str()))
                    .display()
                    .to_string();
            }
        };
        name_or_path(&mut self.model.config, |s| {
            super::model::builtin_runner_config(s).is_some()
        });
        if let Some(c) = &mut self.vision.config {
            name_or_path(c, |s| super::model::builtin_vision_config(s).is_some());
        }
        let paths = [
            &mut self.model.weights,
            &mut self.vision.weights,
            &mut self.language.t5,
            &mut self.language.embeddings,
            &mut self.zenoh.config_file,
        ];
        for p in paths.into_iter().flatten().chain(&mut self.embodiments) {
            *p = relative_to_file(file, p);
        }
    }

    /// The configuration `--random-weights <model>` stands for: seeded random weights of
    /// `model` (`small`, `rdt-170m`, `rdt-1b` or a config.json) on the CPU, every encoder random.
    /// Beside a real-sized RDT the encoders are one-layer stand-ins of the right token shapes
    /// (a full random so400m and T5-XXL would take minutes per chunk on a CPU).
    pub fn random(service_id: &str, model: &str) -> Self {
        let stand_in = model != super::small::NAME;
        ServeConfig {
            service_id: service_id.to_string(),
            model: ModelSection {
                config: model.to_string(),
                weights: None,
                random_weights: true,
                seed: 0,
                model_id: None,
                dtype: DTypeName::F32,
                device: default_device(),
                rtc_guidance: Default::default(),
                noise_scale: default_noise_scale(),
                samples: default_samples(),
            },
            vision: VisionSection {
                config: stand_in.then(|| super::small::SO400M_SHAPE.to_string()),
                weights: None,
                layers: stand_in.then_some(1),
                ..VisionSection::default()
            },
            language: LanguageSection::default(),
            zenoh: ZenohSettings::default(),
            batching: BatchingSection::default(),
            limits: Limits::default(),
            caches: CacheSection::default(),
            embodiments: Vec::new(),
            anycast: true,
            status_period_ms: default_status_period_ms(),
        }
    }

    /// Checks the fields that do not need any file.
    pub fn validate(&self, origin: &str) -> Result<(), ConfigError> {
        let field = |field: &str, message: String| -> ConfigError {
            ConfigFileError::field(origin, field, message).into()
        };
        schemas::keys::policy_infer(&self.service_id)
            .map_err(|e| field("service_id", e.to_string()))?;
        if self.model.config.trim().is_empty() {
            return Err(field("model.config", "must name a model".into()));
        }
        if !self.model.random_weights && self.model.weights.is_none() {
            return Err(field(
                "model.weights",
                "no checkpoint given; set it or `random_weights = true`".into(),
            ));
        }
        parse_device(&self.model.device).map_err(|message| field("model.device", message))?;
        let scale = self.model.noise_scale;
        if !(scale.is_finite() && (0.0..=1.0).contains(&scale)) {
            return Err(field(
                "model.noise_scale",
                format!("{scale} is not in [0, 1]"),
            ));
        }
        if !(1..=MAX_SAMPLES).contains(&self.model.samples) {
            return Err(field(
                "model.samples",
                format!("{} is not in 1..={MAX_SAMPLES}", self.model.samples),
            ));
        }
        let b = &self.batching;
        if b.max_batch == 0 || b.max_batch > 256 {
            return Err(field(
                "batching.max_batch",
                format!("{} is not in 1..=256", b.max_batch),
            ));
        }
        if !(b.added_latency_ms.is_finite() && (0.0..=10_000.0).contains(&b.added_latency_ms)) {
            return Err(field(
                "batching.added_latency_ms",
                format!("{} is not in [0, 10000]", b.added_latency_ms),
            ));
        }
        if !(b.max_wait_ms.is_finite() && (0.0..=10_000.0).contains(&b.max_wait_ms)) {
            return Err(field(
                "batching.max_wait_ms",
                format!("{} is not in [0, 10000]", b.max_wait_ms),
            ));
        }
        if b.queue_capacity < b.max_batch {
            return Err(field(
                "batching.queue_capacity",
                format!("{} is below max_batch {}", b.queue_capacity, b.max_batch),
            ));
        }
        if b.max_in_flight_per_robot == 0 {
            return Err(field(
                "batching.max_in_flight_per_robot",
                "must be positive".into(),
            ));
        }
        if b.preprocess_workers == 0 || b.preprocess_workers > 64 {
            return Err(field(
                "batching.preprocess_workers",
                format!("{} is not in 1..=64", b.preprocess_workers),
            ));
        }
        let l = &self.limits;
        if l.max_request_bytes == 0
            || l.max_image_bytes == 0
            || l.max_image_side == 0
            || l.max_image_pixels == 0
            || l.max_instruction_bytes == 0
        {
            return Err(field("limits", "every size limit must be positive".into()));
        }
        if l.max_in_flight_bytes < l.max_request_bytes {
            return Err(field(
                "limits.max_in_flight_bytes",
                format!(
                    "{} is below max_request_bytes {}: no request of the largest size could be served",
                    l.max_in_flight_bytes, l.max_request_bytes
                ),
            ));
        }
        if !(l.max_image_aspect.is_finite() && l.max_image_aspect >= 1.0) {
            return Err(field(
                "limits.max_image_aspect",
                format!("{} must be >= 1", l.max_image_aspect),
            ));
        }
        if !(l.state_limit_margin.is_finite() && l.state_limit_margin >= 0.0) {
            return Err(field(
                "limits.state_limit_margin",
                format!("{} must be >= 0", l.state_limit_margin),
            ));
        }
        if !self.model.random_weights {
            if self.vision.weights.is_none() && self.vision.seed.is_none() {
                return Err(field(
                    "vision.weights",
                    "no SigLIP checkpoint given (or set vision.seed or model.random_weights)"
                        .into(),
                ));
            }
            if self.vision.layers.is_some() && self.vision.seed.is_none() {
                return Err(field(
                    "vision.layers",
                    "truncating a tower is only for random weights".into(),
                ));
            }
            let default_kind = if self.language.seed.is_some() {
                LanguageKind::Builtin
            } else {
                LanguageKind::T5
            };
            match self.language.kind.unwrap_or(default_kind) {
                LanguageKind::T5 if self.language.t5.is_none() => {
                    return Err(field(
                        "language.t5",
                        "kind = \"t5\" needs the T5 directory".into(),
                    ))
                }
                LanguageKind::Precomputed if self.language.embeddings.is_none() => {
                    return Err(field(
                        "language.embeddings",
                        "kind = \"precomputed\" needs an embeddings file".into(),
                    ))
                }
                LanguageKind::Builtin if self.language.seed.is_none() => {
                    return Err(field(
                        "language.kind",
                        "the builtin encoder is untrained: give language.seed (the one the checkpoint was trained with) or use random weights".into(),
                    ))
                }
                _ => {}
            }
        }
        if self.vision.layers == Some(0) || self.language.layers == Some(0) {
            return Err(field("layers", "a tower needs at least one layer".into()));
        }
        self.zenoh
            .to_config()
            .map_err(|e| field("zenoh", e.to_string()))?;
        if self.status_period_ms == 0 {
            return Err(field("status_period_ms", "must be positive".into()));
        }
        Ok(())
    }

    /// The model name reported in chunks and status.
    pub fn model_id(&self) -> String {
        if let Some(id) = &self.model.model_id {
            return id.clone();
        }
        let base = Path::new(&self.model.config)
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_else(|| self.model.config.clone());
        if self.model.random_weights {
            format!("{base}-random")
        } else {
            base
        }
    }

    /// The Zenoh session config.
    pub fn zenoh_config(&self) -> Result<zenoh::Config, ConfigError> {
        Ok(self.zenoh.to_config()?)
    }
}

/// Where the model runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DeviceName {
    Cpu,
    Cuda(usize),
}

/// Parses `cpu`, `cuda` or `cuda:<n>`.
pub fn parse_device(s: &str) -> Result<DeviceName, String> {
    match s {
        "cpu" => Ok(DeviceName::Cpu),
        "cuda" => Ok(DeviceName::Cuda(0)),
        _ => match s.strip_prefix("cuda:").map(str::parse::<usize>) {
            Some(Ok(n)) => Ok(DeviceName::Cuda(n)),
            _ => Err(format!("{s:?} is not cpu, cuda or cuda:<ordinal>")),
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_shipped_configs_parse() {
        for path in [
            "configs/small.toml",
            "configs/rdt-1b.toml",
            "configs/rdt-170m-random.toml",
        ] {
            let full = Path::new(env!("CARGO_MANIFEST_DIR")).join(path);
            let cfg = ServeConfig::load(&full).unwrap_or_else(|e| panic!("{path}: {e}"));
            cfg.zenoh_config().unwrap_or_else(|e| panic!("{path}: {e}"));
        }
    }

    #[test]
    fn minimal_file_takes_defaults() {
        let cfg = ServeConfig::from_toml(
            "service_id = \"a\"\n[model]\nconfig = \"small\"\nrandom_weights = true\n",
            "p.toml",
        )
        .unwrap();
        assert_eq!(cfg.batching.max_batch, 8);
        assert_eq!(cfg.model.device, "cpu");
        assert_eq!(cfg.model_id(), "small-random");
    }

    #[test]
    fn paths_are_relative_to_the_file() {
        let dir = std::env::temp_dir().join(format!("policy_config_{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("policy.toml");
        let text = "service_id = \"a\"\n[model]\nconfig = \"rdt/config.json\"\nweights = \"rdt\"\n\
                    [vision]\nconfig = \"so400m-patch14-384\"\nweights = \"/abs/siglip\"\n\
                    [language]\nkind = \"precomputed\"\nembeddings = \"lang.safetensors\"\n";
        std::fs::write(&file, text).unwrap();
        let cfg = ServeConfig::load(&file).unwrap();
        let _ = std::fs::remove_dir_all(&dir);
        let in_dir = |p: &str| dir.join(p);
        assert_eq!(
            cfg.model.config,
            in_dir("rdt/config.json").display().to_string()
        );
        assert_eq!(cfg.model.weights, Some(in_dir("rdt")));
        assert_eq!(cfg.vision.config.as_deref(), Some("so400m-patch14-384"));
        assert_eq!(cfg.vision.weights, Some(PathBuf::from("/abs/siglip")));
        assert_eq!(cfg.language.embeddings, Some(in_dir("lang.safetensors")));
        assert_eq!(cfg.model_id(), "config");
    }

    #[test]
    fn a_checkpoint_trained_on_seeded_stand_in_encoders_names_their_seeds() {
        let trained =
            "service_id = \"a\"\n[model]\nconfig = \"small\"\nweights = \"w.safetensors\"\n";
        let seeded = format!(
            "{trained}[vision]\nconfig = \"small\"\nseed = 7\n[language]\nkind = \"builtin\"\nseed = 7\n"
        );
        let cfg = ServeConfig::from_toml(&seeded, "policy.toml").unwrap();
        assert_eq!((cfg.vision.seed, cfg.language.seed), (Some(7), Some(7)));
        // Without the seeds the stand-ins are not reproducible, so they are refused.
        let unseeded = format!(
            "{trained}[vision]\nconfig = \"small\"\nseed = 7\n[language]\nkind = \"builtin\"\n"
        );
        let err = ServeConfig::from_toml(&unseeded, "policy.toml").unwrap_err();
        assert!(err.to_string().contains("language.kind"), "{err}");
        let err = ServeConfig::from_toml(trained, "policy.toml").unwrap_err();
        assert!(err.to_string().contains("vision.weights"), "{err}");
    }

    #[test]
    fn bad_fields_are_named() {
        let base = "service_id = \"a\"\n[model]\nconfig = \"small\"\nrandom_weights = true\n";
        let cases = [
            (
                "service_id = \"a/b\"\n[model]\nconfig = \"small\"\nrandom_weights = true\n"
                    .to_string(),
                "service_id",
            ),
            (
                "service_id = \"a\"\n[model]\nconfig = \"small\"\n".to_string(),
                "model.weights",
            ),
            (format!("{base}device = \"tpu\"\n"), "model.device"),
            (
                format!("{base}[batching]\nmax_batch = 0\n"),
                "batching.max_batch",
            ),
            (
                format!("{base}[batching]\nmax_batch = 8\nqueue_capacity = 4\n"),
                "batching.queue_capacity",
            ),
            (
                format!("{base}[zenoh]\nconnect = [\"nonsense\"]\n"),
                "connect",
            ),
            (
                format!("{base}[batching]\nmax_wait_ms = -1.0\n"),
                "batching.max_wait_ms",
            ),
            (format!("{base}noise_scale = 1.5\n"), "model.noise_scale"),
            (format!("{base}noise_scale = -0.1\n"), "model.noise_scale"),
            (format!("{base}samples = 0\n"), "model.samples"),
            (format!("{base}samples = 65\n"), "model.samples"),
            (format!("{base}[vision]\nground = \"colour\"\n"), "ground"),
        ];
        for (text, field) in cases {
            let err = ServeConfig::from_toml(&text, "p.toml")
                .unwrap_err()
                .to_string();
            assert!(
                err.starts_with("p.toml") && err.contains(field),
                "{field}: {err}"
            );
        }
        let err = ServeConfig::from_toml(&format!("{base}typo = 1\n"), "p.toml")
            .unwrap_err()
            .to_string();
        assert!(err.contains("typo"), "{err}");
    }

    #[test]
    fn devices_parse() {
        assert_eq!(parse_device("cpu"), Ok(DeviceName::Cpu));
        assert_eq!(parse_device("cuda"), Ok(DeviceName::Cuda(0)));
        assert_eq!(parse_device("cuda:3"), Ok(DeviceName::Cuda(3)));
        assert!(parse_device("cuda:x").is_err());
    }
}
