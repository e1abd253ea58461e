//! The model stack a service runs: the RDT runner, the SigLIP tower and the language path, built
//! from `policy.toml`, and one batched forward over prepared requests.
//!
//! Batching is exact: each request keeps its own noise (drawn from its own seed exactly as the
//! runner draws a batch of one), its instruction is padded and masked, and its frames are cached
//! by content, so a request gets the same chunk alone or in a batch (to float rounding).

use super::config::{parse_device, DeviceName, Grounding, LanguageKind, ServeConfig};
use super::request::{FramePixels, PreparedRequest};
use super::small;
use super::status::CacheCounts;
use crate::encoders::designed::NamedColourGrounding;
use crate::encoders::siglip::VisionConfig;
use crate::encoders::{
    self, CachedInstructionEncoder, EncoderError, Frame as ImageFrame, FrameSource, ImageEncoder,
    ImagePreprocessor, InstructionEncoder, PrecomputedEmbeddings, SiglipVision, T5Encoder,
    T5Tokenizer,
};
use crate::rdt::{
    self, Conditions, FrameId, Guidance, GuidanceForm, ImageInput, InitialNoise, PrefixTarget,
    RdtError, RdtRunner, RunnerConfig, RunnerOptions, VjpGuide,
};
use crate::train::model::{GradConditions, GradNet};
use crate::train::TrainError;
use candle_core::{DType, Device, Tensor};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// A model that cannot be built or run, naming the part. (Sources are boxed: these errors
/// travel through every `Result` of the serving path.)
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    #[error("RDT: {0}")]
    Rdt(Box<RdtError>),
    #[error("{part}: {source}")]
    Encoder {
        part: &'static str,
        #[source]
        source: Box<EncoderError>,
    },
    #[error("{field}: {message}")]
    Config {
        field: &'static str,
        message: String,
    },
    #[error("device {0:?} needs CUDA, but this binary was built without the `cuda` feature (cargo build --release --features cuda)")]
    CudaNotBuilt(String),
    #[error("device {device:?}: {message}")]
    Device { device: String, message: String },
    #[error("{context}: {source}")]
    Tensor {
        context: &'static str,
        #[source]
        source: Box<candle_core::Error>,
    },
}

impl From<RdtError> for ModelError {
    fn from(e: RdtError) -> Self {
        ModelError::Rdt(Box::new(e))
    }
}

impl ModelError {
    /// The encoder error inside, if this is one.
    pub fn encoder_error(&self) -> Option<&EncoderError> {
        match self {
            ModelError::Encoder { source, .. } => Some(source),
            _ => None,
        }
    }
}

fn tensor_err(context: &'static str) -> impl FnOnce(candle_core::Error) -> ModelError {
    move |source| ModelError::Tensor {
        context,
        source: Box::new(source),
    }
}

fn encoder_err(part: &'static str) -> impl FnOnce(EncoderError) -> ModelError {
    move |source| ModelError::Encoder {
        part,
        source: Box::new(source),
    }
}

/// The chunks of one forward pass and what its stages cost.
#[derive(Debug)]
pub struct BatchOutput {
    /// Per request: `horizon x 128` unified actions (row-major), or why that request failed.
    pub actions: Vec<Result<Vec<f32>, ModelError>>,
    pub horizon: usize,
    pub image_encode_ns: u64,
    pub language_encode_ns: u64,
    pub sample_ns: u64,
}

/// RDT with its encoders, ready to serve.
pub struct ModelStack {
    runner: RdtRunner,
    /// The differentiable copy of the network `rtc_guidance = "vjp"` guides with.
    vjp: Option<GradNet>,
    encoders: ConditionEncoders,
    device: Device,
    device_name: String,
    trained: bool,
    /// `[model] noise_scale`.
    noise_scale: f32,
    /// `[model] samples`: each chunk is the mean of this many samples.
    samples: usize,
}

/// The frozen encoders in front of RDT: the SigLIP tower (with its per-frame feature cache)
/// and the language path (with its per-instruction cache). Serving and training datasets both
/// go through here, so a policy is trained on exactly the features it is served.
pub struct ConditionEncoders {
    images: ImageEncoder,
    language: CachedInstructionEncoder,
    /// `[vision] ground`, applied to each request's frame tokens after the tower (and its cache).
    grounding: Option<NamedColourGrounding>,
}

/// The encoder outputs of one prepared request: what RDT's adaptors take.
#[derive(Debug, Clone)]
pub struct EncodedConditions {
    /// `(img_cond_len, img_token_dim)` row-major: the six frames' tokens in RDT's order.
    pub img_tokens: Vec<f32>,
    /// `(lang_len, lang_token_dim)` row-major.
    pub lang_tokens: Vec<f32>,
    pub lang_len: usize,
}

impl ConditionEncoders {
    /// The tower and language path `cfg` names, shaped for `runner` (its token widths and counts).
    pub fn load(
        cfg: &ServeConfig,
        runner: &RunnerConfig,
        device: &Device,
        dtype: DType,
    ) -> Result<Self, ModelError> {
        let vision = load_vision(cfg, runner, device, dtype)?;
        let language = load_language(cfg, runner, device, dtype)?;
        let grounding = match cfg.vision.ground {
            Grounding::None => None,
            Grounding::NamedColour => Some(
                NamedColourGrounding::new(vision.config(), small::PIXEL_CELLS, device)
                    .map_err(encoder_err("vision.ground"))?,
            ),
        };
        Ok(ConditionEncoders {
            grounding,
            images: ImageEncoder::new(vision, cfg.caches.frames),
            language: CachedInstructionEncoder::new(
                language,
                cfg.caches.instructions,
                cfg.caches.instruction_bytes,
            ),
        })
    }

    /// The encoders `cfg` serves with, on its device, shaped for the model it names.
    pub fn from_config(cfg: &ServeConfig) -> Result<Self, ModelError> {
        let runner = runner_config(&cfg.model.config)?;
        let device = open_device(&cfg.model.device)?;
        Self::load(cfg, &runner, &device, cfg.model.dtype.dtype())
    }

    /// The preprocessing the vision tower expects.
    pub fn image_preprocessor(&self) -> &ImagePreprocessor {
        self.images.preprocessor()
    }

    /// Image and language tokens of each request, as f32 rows (for training sets and caches).
    pub fn encode(
        &self,
        requests: &[&PreparedRequest],
    ) -> Result<Vec<EncodedConditions>, ModelError> {
        let frames = self.encode_frames(requests)?;
        let mut out = Vec::with_capacity(requests.len());
        for (r, row) in requests.iter().zip(frames) {
            let tokens: Vec<&Tensor> = row.iter().map(|f| &f.tokens).collect();
            let img_tokens = Tensor::cat(&tokens, 0)
                .and_then(|t| t.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>())
                .map_err(tensor_err("reading image tokens"))?;
            let lang = self
                .language
                .encode(&r.instruction)
                .map_err(encoder_err("instruction"))?;
            let lang_len = lang.dims().get(1).copied().unwrap_or(0);
            let lang_tokens = lang
                .to_dtype(DType::F32)
                .and_then(|t| t.flatten_all()?.to_vec1::<f32>())
                .map_err(tensor_err("reading language tokens"))?;
            out.push(EncodedConditions {
                img_tokens,
                lang_tokens,
                lang_len,
            });
        }
        Ok(out)
    }

    /// SigLIP features of every frame of every request (cached by frame content), as the runner's
    /// per-frame inputs keyed by the same content.
    fn encode_frames(
        &self,
        requests: &[&PreparedRequest],
    ) -> Result<Vec<Vec<rdt::Frame>>, ModelError> {
        let slots: Vec<Option<ImageFrame<'_>>> = requests
            .iter()
            .flat_map(|r| r.frames.iter())
            .map(|f| {
                f.as_ref().map(|f| ImageFrame {
                    key: Some(f.key),
                    source: match &f.pixels {
                        FramePixels::Resized(img) => FrameSource::Rgb(img),
                        FramePixels::Jpeg(bytes) => FrameSource::Jpeg(bytes),
                    },
                })
            })
            .collect();
        let features = self
            .images
            .encode_frames(&slots)
            .map_err(encoder_err("image encoder"))?;
        let per_request = requests.first().map_or(0, |r| r.frames.len());
        let mut out = Vec::with_capacity(requests.len());
        for (i, r) in requests.iter().enumerate() {
            let mut row = Vec::with_capacity(per_request);
            let named = self
                .grounding
                .as_ref()
                .and_then(|_| encoders::designed::colour_named(&r.instruction));
            for (j, f) in r.frames.iter().enumerate() {
                let mut tokens = features
                    .get(i * per_request + j)
                    .map_err(tensor_err("splitting frame features"))?;
                // The missing-camera image is always the same grey frame: one id for all of them.
                let mut id = f
                    .as_ref()
                    .map_or(FrameId(0), |f| FrameId((f.key.0 as u64).max(1)));
                if let Some(g) = &self.grounding {
                    tokens = g
                        .ground(&tokens, named)
                        .map_err(encoder_err("vision.ground"))?;
                    // Tokens reordered for a colour are other tokens: another id.
                    if let Some(c) = named.filter(|&c| c > 0) {
                        id = FrameId(id.0.rotate_left(2) ^ c as u64);
                    }
                }
                row.push(rdt::Frame {
                    id: Some(id),
                    tokens,
                });
            }
            out.push(row);
        }
        Ok(out)
    }
}

impl ModelStack {
    /// Builds every part the config names. Random weights are seeded from `model.seed`.
    pub fn load(cfg: &ServeConfig) -> Result<Self, ModelError> {
        let m = &cfg.model;
        let device = open_device(&m.device)?;
        let dtype = m.dtype.dtype();
        let random = m.random_weights;
        let runner_cfg = runner_config(&m.config)?;
        let opts = RunnerOptions {
            frame_cache_frames: cfg.caches.frames,
            ..RunnerOptions::default()
        };
        let runner = if random {
            RdtRunner::random_with(runner_cfg.clone(), m.seed, &device, dtype, opts)?
        } else {
            let weights = m.weights.as_deref().ok_or(ModelError::Config {
                field: "model.weights",
                message: "no checkpoint given".into(),
            })?;
            RdtRunner::load_with(
                runner_cfg.clone(),
                &rdt_weights_file(weights)?,
                &device,
                dtype,
                opts,
            )?
        };
        let vjp =
            match m.rtc_guidance {
                GuidanceForm::Identity => None,
                GuidanceForm::Vjp => {
                    let field = "model.rtc_guidance";
                    let weights = m.weights.as_deref().filter(|_| !random).ok_or_else(|| {
                        ModelError::Config {
                            field,
                            message: "\"vjp\" needs checkpoint weights".into(),
                        }
                    })?;
                    let net = GradNet::from_file(&runner_cfg, &rdt_weights_file(weights)?, &device)
                        .map_err(|e| ModelError::Config {
                            field,
                            message: e.to_string(),
                        })?;
                    Some(net)
                }
            };
        let encoders = ConditionEncoders::load(cfg, &runner_cfg, &device, dtype)?;
        Ok(ModelStack {
            runner,
            vjp,
            encoders,
            device_name: m.device.clone(),
            device,
            trained: !random,
            noise_scale: m.noise_scale,
            samples: m.samples,
        })
    }

    /// Whether the weights are a checkpoint (not random).
    pub fn trained(&self) -> bool {
        self.trained
    }

    /// The device as configured (`cpu`, `cuda:0`).
    pub fn device_name(&self) -> String {
        self.device_name.clone()
    }

    /// The preprocessing the vision tower expects (requests are resized to it ahead of the batch).
    pub fn image_preprocessor(&self) -> &ImagePreprocessor {
        self.encoders.image_preprocessor()
    }

    /// The runner's configuration.
    pub fn runner_config(&self) -> &RunnerConfig {
        self.runner.config()
    }

    /// Hits and misses of the three caches: instruction embeddings, SigLIP features per frame,
    /// and image K/V projections per frame.
    pub fn cache_counts(&self) -> Vec<(&'static str, CacheCounts)> {
        let l = self.encoders.language.cache_stats();
        let f = self.encoders.images.cache_stats();
        let kv = self.runner.frame_cache_stats();
        vec![
            (
                "instructions",
                CacheCounts {
                    hits: l.hits,
                    misses: l.misses,
                },
            ),
            (
                "frame_features",
                CacheCounts {
                    hits: f.hits,
                    misses: f.misses,
                },
            ),
            (
                "frame_kv",
                CacheCounts {
                    hits: kv.hits,
                    misses: kv.misses,
                },
            ),
        ]
    }

    /// One forward pass for all `requests`. A request whose instruction cannot be encoded fails
    /// alone; a failure of the shared pass fails the batch.
    pub fn run_batch(&self, requests: &[&PreparedRequest]) -> Result<BatchOutput, ModelError> {
        let horizon = self.runner.config().model.horizon;
        let t0 = Instant::now();
        let mut actions: Vec<Option<Result<Vec<f32>, ModelError>>> =
            Vec::with_capacity(requests.len());
        let mut lang = Vec::new();
        for r in requests {
            match self.encoders.language.encode(&r.instruction) {
                Ok(t) => {
                    lang.push(t);
                    actions.push(None);
                }
                Err(e) => actions.push(Some(Err(encoder_err("instruction")(e)))),
            }
        }
        let language_encode_ns = t0.elapsed().as_nanos() as u64;
        let live: Vec<&PreparedRequest> = requests
            .iter()
            .zip(&actions)
            .filter(|(_, a)| a.is_none())
            .map(|(r, _)| *r)
            .collect();
        let (mut image_encode_ns, mut sample_ns) = (0, 0);
        if !live.is_empty() {
            let t1 = Instant::now();
            let frames = self.encoders.encode_frames(&live)?;
            image_encode_ns = t1.elapsed().as_nanos() as u64;
            let t2 = Instant::now();
            // Each request's samples are consecutive rows of one batch; they share its encoded
            // frames (and their cached K/V) and differ in their noise.
            let k = self.samples;
            let live: Vec<&PreparedRequest> = live
                .iter()
                .flat_map(|r| std::iter::repeat_n(*r, k))
                .collect();
            let lang: Vec<Tensor> = lang
                .iter()
                .flat_map(|t| std::iter::repeat_n(t.clone(), k))
                .collect();
            let frames = frames
                .into_iter()
                .flat_map(|f| std::iter::repeat_n(f, k))
                .collect();
            let conditions = self.conditions(&live, &lang, frames)?;
            let out = match (self.guidance(&live)?, &self.vjp) {
                (Some(g), Some(net)) => {
                    let vjp = BatchVjp::new(net, &conditions)?;
                    self.runner.predict_guided(&conditions, &g, Some(&vjp))?
                }
                (Some(g), None) => self.runner.predict_guided(&conditions, &g, None)?,
                (None, _) => self.runner.predict(&conditions)?,
            };
            let out = out
                .to_dtype(DType::F32)
                .and_then(|t| t.to_vec3::<f32>())
                .map_err(tensor_err("reading actions"))?;
            sample_ns = t2.elapsed().as_nanos() as u64;
            let mut out = out.chunks(k).map(mean_of_samples);
            for a in actions.iter_mut().filter(|a| a.is_none()) {
                *a = Some(Ok(out.next().unwrap_or_default()));
            }
        }
        Ok(BatchOutput {
            actions: actions
                .into_iter()
                .map(|a| a.unwrap_or_else(|| Ok(Vec::new())))
                .collect(),
            horizon,
            image_encode_ns,
            language_encode_ns,
            sample_ns,
        })
    }

    /// Real-time-chunking guidance for the requests that carry a prefix (`None` when none does).
    fn guidance(&self, requests: &[&PreparedRequest]) -> Result<Option<Guidance>, ModelError> {
        if requests.iter().all(|r| r.prefix.is_none()) {
            return Ok(None);
        }
        let cfg = self.runner.config();
        let items: Vec<Option<PrefixTarget<'_>>> = requests
            .iter()
            .map(|r| {
                r.prefix.as_ref().map(|p| PrefixTarget {
                    values: &p.unified,
                    steps: p.steps,
                    committed: p.committed,
                })
            })
            .collect();
        let g = Guidance::new(
            &items,
            cfg.model.horizon,
            cfg.model.output_dim,
            &self.device,
        )?;
        Ok(Some(g))
    }

    /// The runner's batched inputs: one row per sample, a request's `samples` rows consecutive.
    fn conditions(
        &self,
        requests: &[&PreparedRequest],
        lang: &[Tensor],
        frames: Vec<Vec<rdt::Frame>>,
    ) -> Result<Conditions, ModelError> {
        let dev = &self.device;
        let b = requests.len();
        let cfg = self.runner.config();
        let (horizon, adim) = (cfg.model.horizon, cfg.model.output_dim);
        let longest = lang.iter().map(|t| t.dims()[1]).max().unwrap_or(1);
        let mut padded = Vec::with_capacity(b);
        let mut mask = Vec::with_capacity(b * longest);
        for t in lang {
            let l = t.dims()[1];
            let p = t
                .pad_with_zeros(1, 0, longest - l)
                .map_err(tensor_err("padding instructions"))?;
            padded.push(
                p.to_device(dev)
                    .map_err(tensor_err("instructions to device"))?,
            );
            mask.extend((0..longest).map(|i| if i < l { 1f32 } else { 0.0 }));
        }
        let lang_tokens = Tensor::cat(&padded, 0).map_err(tensor_err("batching instructions"))?;
        let lang_mask =
            Tensor::from_vec(mask, (b, longest), dev).map_err(tensor_err("instruction mask"))?;
        let state: Vec<f32> = requests
            .iter()
            .flat_map(|r| r.unified_state.iter().copied())
            .collect();
        let action_mask: Vec<f32> = requests
            .iter()
            .flat_map(|r| r.mask.iter().copied())
            .collect();
        let s = cfg.state_token_dim;
        let freqs: Vec<f32> = requests.iter().map(|r| r.control_hz).collect();
        let mut noise = Vec::with_capacity(b * horizon * adim);
        for (i, r) in requests.iter().enumerate() {
            noise.extend(
                seeded_noise(sample_seed(r.noise_seed, i % self.samples), horizon * adim)
                    .into_iter()
                    .map(|v| v * self.noise_scale),
            );
        }
        Ok(Conditions {
            lang_tokens,
            lang_mask: Some(lang_mask),
            images: ImageInput::Frames(frames),
            state: Tensor::from_vec(state, (b, 1, s), dev).map_err(tensor_err("state"))?,
            action_mask: Tensor::from_vec(action_mask, (b, 1, s), dev)
                .map_err(tensor_err("action mask"))?,
            ctrl_freqs: Tensor::from_vec(freqs, b, dev).map_err(tensor_err("control rates"))?,
            noise: InitialNoise::Tensor(
                Tensor::from_vec(noise, (b, horizon, adim), dev).map_err(tensor_err("noise"))?,
            ),
        })
    }
}

/// The vector-Jacobian guidance of one batch: the differentiable network on the batch's
/// conditions (adapted once, as the inference path does).
struct BatchVjp<'a> {
    net: &'a GradNet,
    cond: GradConditions,
}

impl<'a> BatchVjp<'a> {
    fn new(net: &'a GradNet, c: &Conditions) -> Result<Self, ModelError> {
        let err = |e: TrainError| ModelError::Config {
            field: "model.rtc_guidance",
            message: e.to_string(),
        };
        let ImageInput::Frames(items) = &c.images else {
            return Err(ModelError::Config {
                field: "model.rtc_guidance",
                message: "the service always passes frames".into(),
            });
        };
        let rows = items
            .iter()
            .map(|frames| {
                let tokens: Vec<&Tensor> = frames.iter().map(|f| &f.tokens).collect();
                Tensor::cat(&tokens, 0)
            })
            .collect::<candle_core::Result<Vec<_>>>()
            .and_then(|rows| Tensor::stack(&rows, 0))
            .map_err(tensor_err("image tokens for the VJP"))?;
        let lang_mask = match &c.lang_mask {
            Some(m) => m.clone(),
            None => Tensor::ones(
                c.lang_tokens.dims()[..2].to_vec(),
                DType::F32,
                c.lang_tokens.device(),
            )
            .map_err(tensor_err("language mask"))?,
        };
        let freqs = c
            .ctrl_freqs
            .to_dtype(DType::F32)
            .and_then(|t| t.to_vec1::<f32>())
            .map_err(tensor_err("control rates"))?;
        let cond = net
            .conditions(
                &c.lang_tokens,
                &lang_mask,
                &rows,
                &c.state,
                &c.action_mask,
                freqs,
            )
            .map_err(err)?;
        Ok(BatchVjp { net, cond })
    }
}

impl VjpGuide for BatchVjp<'_> {
    fn guided_x0(&self, x_t: &Tensor, t: usize, g: &Guidance) -> rdt::error::Result<Tensor> {
        let (x0, jt_v) = self
            .net
            .x0_vjp(&self.cond, x_t, t as f32, |x0| g.residual(x0))
            .map_err(|e| RdtError::from(candle_core::Error::Msg(e.to_string())))?;
        Ok((x0 + jt_v)?)
    }
}

/// The noise seed of sample `j` of a request seeded `seed`. Sample 0 keeps the request's seed,
/// so a one-sample chunk is exactly the official sampler's.
fn sample_seed(seed: u64, j: usize) -> u64 {
    seed.wrapping_add((j as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15))
}

/// One chunk (its rows concatenated) from a request's samples: their element-wise mean.
fn mean_of_samples(samples: &[Vec<Vec<f32>>]) -> Vec<f32> {
    let mut mean = samples[0].concat();
    for s in &samples[1..] {
        for (m, v) in mean.iter_mut().zip(s.iter().flatten()) {
            *m += v;
        }
    }
    let k = samples.len() as f32;
    mean.iter_mut().for_each(|m| *m /= k);
    mean
}

/// A request's initial noise: what the runner draws for a batch of one from
/// `InitialNoise::Seed(seed)` (ChaCha8, standard normal), so seeds mean the same everywhere.
pub fn seeded_noise(seed: u64, n: usize) -> Vec<f32> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n).map(|_| StandardNormal.sample(&mut rng)).collect()
}

/// The device `cpu`, `cuda` or `cuda:<n>` names (`[model] device`, `train --device`); CUDA
/// needs the crate's `cuda` feature.
pub fn open_device(name: &str) -> Result<Device, ModelError> {
    match parse_device(name).map_err(|message| ModelError::Config {
        field: "model.device",
        message,
    })? {
        DeviceName::Cpu => Ok(Device::Cpu),
        DeviceName::Cuda(n) => {
            if !cfg!(feature = "cuda") {
                return Err(ModelError::CudaNotBuilt(name.to_string()));
            }
            Device::new_cuda(n).map_err(|e| ModelError::Device {
                device: name.to_string(),
                message: e.to_string(),
            })
        }
    }
}

/// The built-in model of that name (`small`, `rdt-1b`, `rdt-170m`), if it is one.
pub(crate) fn builtin_runner_config(name: &str) -> Option<RunnerConfig> {
    if name == small::NAME {
        return Some(small::runner_config());
    }
    RunnerConfig::preset(name)
}

/// The built-in vision tower of that name (`small`, `so400m-patch14-384`, `so400m-shape`).
pub(super) fn builtin_vision_config(name: &str) -> Option<VisionConfig> {
    match name {
        small::NAME => Some(small::vision_config()),
        "so400m-patch14-384" => Some(encoders::siglip::so400m_patch14_384()),
        small::SO400M_SHAPE => Some(small::so400m_shape()),
        _ => None,
    }
}

/// The runner config of a built-in model name or a `config.json` path.
pub fn runner_config(name: &str) -> Result<RunnerConfig, ModelError> {
    match builtin_runner_config(name) {
        Some(cfg) => Ok(cfg),
        None => Ok(RunnerConfig::from_name_or_path(name).map_err(RdtError::from)?),
    }
}

/// A checkpoint file, or the file inside a directory in the official layout
/// (`pytorch_model.bin`, or `model.safetensors` / `ema/model.safetensors` from fine-tuning).
fn rdt_weights_file(path: &Path) -> Result<PathBuf, ModelError> {
    if path.is_file() {
        return Ok(path.to_path_buf());
    }
    let candidates = [
        "pytorch_model.bin",
        "model.safetensors",
        "ema/model.safetensors",
    ];
    candidates
        .iter()
        .map(|c| path.join(c))
        .find(|p| p.is_file())
        .ok_or_else(|| ModelError::Config {
            field: "model.weights",
            message: format!(
                "{} is neither a file nor a directory holding one of {candidates:?}",
                path.display()
            ),
        })
}

/// The safetensors files of an HF model directory (`model.safetensors` or the shards).
fn safetensors_in(path: &Path, field: &'static str) -> Result<Vec<PathBuf>, ModelError> {
    if path.is_file() {
        return Ok(vec![path.to_path_buf()]);
    }
    let mut files: Vec<PathBuf> = std::fs::read_dir(path)
        .map_err(|e| ModelError::Config {
            field,
            message: format!("{}: {e}", path.display()),
        })?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "safetensors"))
        .collect();
    files.sort();
    if files.is_empty() {
        return Err(ModelError::Config {
            field,
            message: format!("no .safetensors file in {}", path.display()),
        });
    }
    Ok(files)
}

/// Refuses encoder files that say they must run in another dtype than `dtype` (the designed
/// encoders need f32), instead of serving features a 16-bit float has rounded into noise.
fn check_required_dtype(
    files: &[PathBuf],
    dtype: DType,
    part: &'static str,
) -> Result<(), ModelError> {
    for file in files {
        let required = crate::weights::required_dtype(file).map_err(|e| ModelError::Config {
            field: part,
            message: e.to_string(),
        })?;
        if let Some(required) = required.filter(|r| r != dtype.as_str()) {
            return Err(ModelError::Config {
                field: "model.dtype",
                message: format!(
                    "{part} {} runs correctly only in {required}, not {}: set dtype = \"{required}\"",
                    file.display(),
                    dtype.as_str()
                ),
            });
        }
    }
    Ok(())
}

fn load_vision(
    cfg: &ServeConfig,
    runner: &RunnerConfig,
    device: &Device,
    dtype: DType,
) -> Result<SiglipVision, ModelError> {
    let v = &cfg.vision;
    let default = if cfg.model.config == small::NAME {
        small::NAME
    } else {
        "so400m-patch14-384"
    };
    let name = v.config.as_deref().unwrap_or(default);
    let mut vcfg: VisionConfig = match builtin_vision_config(name) {
        Some(cfg) => cfg,
        None => {
            let json = std::fs::read_to_string(name).map_err(|e| ModelError::Config {
                field: "vision.config",
                message: format!("{name}: {e}"),
            })?;
            encoders::siglip::parse_vision_config(&json).map_err(encoder_err("vision.config"))?
        }
    };
    if let Some(n) = v.layers {
        vcfg.num_hidden_layers = n.min(vcfg.num_hidden_layers);
    }
    let (per, slots) = runner.model.frame_layout();
    let patches = (vcfg.image_size / vcfg.patch_size).pow(2);
    if vcfg.hidden_size != runner.img_token_dim || patches != per || slots != 6 {
        return Err(ModelError::Config {
            field: "vision.config",
            message: format!(
                "the tower gives {patches} tokens of width {} per frame; the model wants 6 frames of {per} tokens of width {}",
                vcfg.hidden_size, runner.img_token_dim
            ),
        });
    }
    // Random model weights take a random tower unless a tower file is given.
    let seed =
        v.seed.or((cfg.model.random_weights && v.weights.is_none())
            .then_some(cfg.model.seed ^ 0x5161_1100));
    if let Some(seed) = seed {
        return SiglipVision::random(&vcfg, seed, device, dtype).map_err(encoder_err("vision"));
    }
    let weights = v.weights.as_deref().ok_or(ModelError::Config {
        field: "vision.weights",
        message: "not set".into(),
    })?;
    let files = safetensors_in(weights, "vision.weights")?;
    check_required_dtype(&files, dtype, "vision.weights")?;
    let w = encoders::WeightFiles::open(&files).map_err(encoder_err("vision.weights"))?;
    SiglipVision::load(&vcfg, w, "", device, dtype).map_err(encoder_err("vision.weights"))
}

fn load_language(
    cfg: &ServeConfig,
    runner: &RunnerConfig,
    device: &Device,
    dtype: DType,
) -> Result<InstructionEncoder, ModelError> {
    let l = &cfg.language;
    let default = if cfg.model.random_weights || l.seed.is_some() {
        LanguageKind::Builtin
    } else {
        LanguageKind::T5
    };
    let width = runner.lang_token_dim;
    let encoder = match l.kind.unwrap_or(default) {
        LanguageKind::Builtin => {
            let layers = l.layers.unwrap_or(if cfg.model.config == small::NAME {
                2
            } else {
                1
            });
            let t5 = small::builtin_t5(width, layers);
            let seed = l.seed.unwrap_or(cfg.model.seed ^ 0x7505);
            let model =
                T5Encoder::random(&t5, seed, device, dtype).map_err(encoder_err("language"))?;
            let tokenizer = small::tokenizer().map_err(encoder_err("language tokenizer"))?;
            InstructionEncoder::T5 {
                model: Box::new(model),
                tokenizer,
            }
        }
        LanguageKind::T5 => {
            let dir = l.t5.as_deref().ok_or(ModelError::Config {
                field: "language.t5",
                message: "not set".into(),
            })?;
            let files = safetensors_in(dir, "language.t5")?;
            check_required_dtype(&files, dtype, "language.t5")?;
            let model = T5Encoder::from_files(&dir.join("config.json"), &files, device, dtype)
                .map_err(encoder_err("language.t5"))?;
            if model.hidden_size() != width {
                return Err(ModelError::Config {
                    field: "language.t5",
                    message: format!(
                        "T5 width {} but the model wants {width}",
                        model.hidden_size()
                    ),
                });
            }
            let tokenizer =
                T5Tokenizer::from_file(&dir.join("tokenizer.json"), encoders::RDT_MAX_TOKENS)
                    .map_err(encoder_err("language tokenizer"))?;
            InstructionEncoder::T5 {
                model: Box::new(model),
                tokenizer,
            }
        }
        LanguageKind::Precomputed => {
            let path = l.embeddings.as_deref().ok_or(ModelError::Config {
                field: "language.embeddings",
                message: "not set".into(),
            })?;
            let mut table = PrecomputedEmbeddings::new(device, dtype);
            let n = if path.is_dir() {
                table.load_dir(path)
            } else {
                table.load_file(path)
            }
            .map_err(encoder_err("language.embeddings"))?;
            if table.dim().is_some_and(|d| d != width) {
                return Err(ModelError::Config {
                    field: "language.embeddings",
                    message: format!(
                        "embeddings of width {:?} but the model wants {width}",
                        table.dim()
                    ),
                });
            }
            tracing::info!(
                instructions = n,
                "loaded precomputed instruction embeddings"
            );
            InstructionEncoder::Precomputed(table)
        }
    };
    Ok(encoder)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    #[cfg(not(feature = "cuda"))]
    fn cuda_without_the_feature_is_a_clear_error() {
        let mut cfg = ServeConfig::random("t", small::NAME);
        cfg.model.device = "cuda:0".into();
        let err = ModelStack::load(&cfg).err().expect("no CUDA in this build");
        assert!(matches!(err, ModelError::CudaNotBuilt(_)), "{err}");
        assert!(err.to_string().contains("--features cuda"), "{err}");
    }

    #[test]
    fn seeded_noise_is_what_the_runner_draws_for_a_seed() {
        let stack = ModelStack::load(&ServeConfig::random("t", small::NAME)).unwrap();
        let cfg = stack.runner.config().clone();
        let (h, d) = (cfg.model.horizon, cfg.model.output_dim);
        let b = 1;
        let t = |noise| Conditions {
            lang_tokens: Tensor::ones((b, 3, cfg.lang_token_dim), DType::F32, &Device::Cpu)
                .unwrap(),
            lang_mask: None,
            images: ImageInput::Tokens(
                Tensor::zeros(
                    (b, cfg.model.img_cond_len, cfg.img_token_dim),
                    DType::F32,
                    &Device::Cpu,
                )
                .unwrap(),
            ),
            state: Tensor::zeros((b, 1, 128), DType::F32, &Device::Cpu).unwrap(),
            action_mask: Tensor::ones((b, 1, 128), DType::F32, &Device::Cpu).unwrap(),
            ctrl_freqs: Tensor::new(&[25f32], &Device::Cpu).unwrap(),
            noise,
        };
        let by_seed = stack.runner.predict(&t(InitialNoise::Seed(42))).unwrap();
        let ours = Tensor::from_vec(seeded_noise(42, h * d), (1, h, d), &Device::Cpu).unwrap();
        let by_tensor = stack
            .runner
            .predict(&t(InitialNoise::Tensor(ours)))
            .unwrap();
        let diff = (by_seed - by_tensor)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert_eq!(diff, 0.0);
    }

    /// A simulated robot's second request (real JPEG frames at t-1 and t), prepared as the
    /// service prepares it for `stack`.
    fn simulated_request(
        stack: &ModelStack,
        cfg: &ServeConfig,
        instruction: &str,
    ) -> PreparedRequest {
        use super::super::bench_serve::SimulatedRobot;
        use super::super::request::{Embodiments, Preparer};
        let preparer = Preparer::new(
            Embodiments::load(&[]).unwrap(),
            cfg.limits.clone(),
            stack.image_preprocessor().clone(),
            0,
        );
        let mut robot = SimulatedRobot::new("r", "agilex_aloha", 96, 72).unwrap();
        robot.next_request(instruction, 1).unwrap();
        preparer
            .prepare(robot.next_request(instruction, 1).unwrap(), 1, 0)
            .unwrap()
    }

    /// At `noise_scale = 0` the chunk no longer depends on the noise seed; at 1 it does.
    #[test]
    fn a_zero_noise_scale_makes_the_chunk_independent_of_the_seed() {
        let chunks = |scale: f32| {
            let mut cfg = ServeConfig::random("t", small::NAME);
            cfg.model.noise_scale = scale;
            let stack = ModelStack::load(&cfg).unwrap();
            let a = simulated_request(&stack, &cfg, "lift");
            let mut b = a.clone();
            b.noise_seed = 2;
            let out = stack.run_batch(&[&a, &b]).unwrap();
            let mut chunks = out.actions.into_iter().map(|c| c.unwrap());
            (chunks.next().unwrap(), chunks.next().unwrap())
        };
        let (a, b) = chunks(1.0);
        assert_ne!(a, b);
        let (a, b) = chunks(0.0);
        assert_eq!(a, b);
    }

    /// With `samples = 3` a chunk is the mean of the three one-sample chunks its sample seeds
    /// give, and the first of them is the request's own seed.
    #[test]
    fn a_chunk_of_several_samples_is_their_mean() {
        let stack = |samples: usize| {
            let mut cfg = ServeConfig::random("t", small::NAME);
            cfg.model.samples = samples;
            cfg.validate("test").unwrap();
            (ModelStack::load(&cfg).unwrap(), cfg)
        };
        let (one, cfg) = stack(1);
        let request = simulated_request(&one, &cfg, "lift");
        let single: Vec<Vec<f32>> = (0..3)
            .map(|j| {
                let mut r = request.clone();
                r.noise_seed = sample_seed(request.noise_seed, j);
                one.run_batch(&[&r]).unwrap().actions.remove(0).unwrap()
            })
            .collect();
        assert_eq!(sample_seed(request.noise_seed, 0), request.noise_seed);
        assert_ne!(single[0], single[1]);
        let (three, _) = stack(3);
        let mean = three.run_batch(&[&request, &request]).unwrap();
        for chunk in mean.actions {
            let chunk = chunk.unwrap();
            assert_eq!(chunk.len(), single[0].len());
            for (i, m) in chunk.iter().enumerate() {
                let want = single.iter().map(|c| c[i]).sum::<f32>() / 3.0;
                assert!((m - want).abs() < 1e-4, "element {i}: {m} against {want}");
            }
        }
    }

    /// The designed tower and T5 say in their files that they need f32: a 16-bit dtype is a
    /// named config error, not features rounded into noise.
    #[test]
    fn designed_encoders_refuse_a_16_bit_dtype() {
        use crate::serve::config::DTypeName;
        let dir = std::env::temp_dir().join(format!("designed-dtype-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let tower = dir.join("tower.safetensors");
        let weights = encoders::designed::colour_centroid_weights(
            &small::vision_config(),
            small::PIXEL_CELLS,
            encoders::designed::CentroidTokens::Only,
        )
        .unwrap();
        crate::weights::save_safetensors_requiring(&weights, &tower, DType::F32).unwrap();
        let t5 = dir.join("language");
        small::write_instruction_word_encoder(&t5).unwrap();
        let mut cfg = ServeConfig::random("t", small::NAME);
        cfg.vision.weights = Some(tower.clone());
        cfg.language.kind = Some(LanguageKind::T5);
        cfg.language.t5 = Some(t5.clone());
        assert!(ModelStack::load(&cfg).is_ok());
        let refused = |result: Result<(), ModelError>, part: &str| match result {
            Err(ModelError::Config { field, message }) => {
                assert_eq!(field, "model.dtype");
                assert!(message.starts_with(part), "{message}");
            }
            Err(e) => panic!("{part}: {e}"),
            Ok(()) => panic!("{part} loaded in 16 bits"),
        };
        let runner = runner_config(small::NAME).unwrap();
        for dtype in [DTypeName::Bf16, DTypeName::F16] {
            cfg.model.dtype = dtype;
            // The whole stack stops at the tower; the T5 alone (a 16-bit tower needs a GPU).
            refused(ModelStack::load(&cfg).map(|_| ()), "vision.weights");
            let t5 = load_language(&cfg, &runner, &Device::Cpu, dtype.dtype());
            refused(t5.map(|_| ()), "language.t5");
        }
        // The shipped policy's designed encoders were written by these commands and say so.
        let shipped = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/sim-lift");
        for file in ["centroids-only.safetensors", "language/model.safetensors"] {
            let required = crate::weights::required_dtype(&shipped.join(file)).unwrap();
            assert_eq!(required.as_deref(), Some("f32"), "{file}");
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// Grounded tokens differ per named colour, so a frame's cached K/V under one colour must
    /// not serve another: green after red on a warm stack is green on a fresh one.
    #[test]
    fn grounded_frames_are_cached_per_named_colour() {
        let vcfg = small::vision_config();
        let tower =
            std::env::temp_dir().join(format!("grounded-{}.safetensors", std::process::id()));
        let weights = encoders::designed::colour_centroid_weights(
            &vcfg,
            small::PIXEL_CELLS,
            encoders::designed::CentroidTokens::Only,
        )
        .unwrap();
        crate::weights::save_safetensors(&weights, &tower).unwrap();
        let mut cfg = ServeConfig::random("t", small::NAME);
        cfg.vision.weights = Some(tower.clone());
        cfg.vision.ground = Grounding::NamedColour;
        let fresh = ModelStack::load(&cfg).unwrap();
        let warm = ModelStack::load(&cfg).unwrap();
        std::fs::remove_file(&tower).unwrap();
        let red = simulated_request(&fresh, &cfg, "lift the red cube with the left arm");
        let mut green = red.clone();
        green.instruction = "lift the green cube with the left arm".into();
        let chunk = |stack: &ModelStack, r: &PreparedRequest| {
            let out = stack.run_batch(&[r]).unwrap();
            out.actions.into_iter().next().unwrap().unwrap()
        };
        let green_alone = chunk(&fresh, &green);
        let red_chunk = chunk(&warm, &red);
        assert_ne!(
            red_chunk, green_alone,
            "the named colour changes the tokens"
        );
        assert_eq!(chunk(&warm, &green), green_alone);
    }
}
