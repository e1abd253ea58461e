//! The SigLIP vision tower RDT conditions on: `SiglipVisionModel.last_hidden_state`, i.e. the
//! patch tokens after `post_layernorm`, without the pooling head.
//!
//! The modules follow HF's `modeling_siglip.py` one to one and keep its names (stride-`patch`
//! conv patch embedding, learned positions, pre-LN encoder layers with tanh GELU,
//! `post_layernorm`), so HF checkpoints load strictly; the golden file checks the output against
//! HF `transformers` 4.41. Written here rather than taken from candle-transformers, which would be
//! compiled whole (over a hundred models) for this one tower.

use super::error::{EncoderError, TensorContext};
use super::image::{ImagePreprocessor, PixelValues};
use super::weights::{expected_tensors, load_random, load_strict, WeightFiles};
use candle_core::{DType, Device, Module, Tensor};
use candle_nn::{Activation, Conv2d, Conv2dConfig, LayerNorm, Linear, VarBuilder};
use std::path::Path;

/// The fields of an HF `SiglipVisionConfig`, with HF's defaults for missing ones.
#[derive(Clone, Debug, PartialEq, serde::Deserialize)]
pub struct VisionConfig {
    /// Token width (1152 for so400m).
    #[serde(default = "default_hidden_size")]
    pub hidden_size: usize,
    /// Hidden width of the MLP.
    #[serde(default = "default_intermediate_size")]
    pub intermediate_size: usize,
    /// Number of encoder layers.
    #[serde(default = "default_num_layers")]
    pub num_hidden_layers: usize,
    /// Attention heads per layer.
    #[serde(default = "default_num_heads")]
    pub num_attention_heads: usize,
    /// Input channels (3).
    #[serde(default = "default_num_channels")]
    pub num_channels: usize,
    /// Input side length in pixels.
    #[serde(default = "default_image_size")]
    pub image_size: usize,
    /// Side length of a patch (the patch convolution's kernel and stride).
    #[serde(default = "default_patch_size")]
    pub patch_size: usize,
    /// The MLP's activation (`gelu_pytorch_tanh`).
    #[serde(default = "default_hidden_act")]
    pub hidden_act: Activation,
    /// LayerNorm epsilon.
    #[serde(default = "default_layer_norm_eps")]
    pub layer_norm_eps: f64,
}

fn default_hidden_size() -> usize {
    768
}
fn default_intermediate_size() -> usize {
    3072
}
fn default_num_layers() -> usize {
    12
}
fn default_num_heads() -> usize {
    12
}
fn default_num_channels() -> usize {
    3
}
fn default_image_size() -> usize {
    224
}
fn default_patch_size() -> usize {
    16
}
fn default_hidden_act() -> Activation {
    Activation::GeluPytorchTanh
}
fn default_layer_norm_eps() -> f64 {
    1e-6
}

impl VisionConfig {
    /// The so400m-patch14 tower at 224 px, as `google/paligemma-3b-pt-224` configures it: the
    /// base of the presets that change only the input size.
    pub fn paligemma_3b_224() -> Self {
        Self {
            hidden_size: 1152,
            intermediate_size: 4304,
            num_hidden_layers: 27,
            num_attention_heads: 16,
            num_channels: 3,
            image_size: 224,
            patch_size: 14,
            hidden_act: Activation::GeluPytorchTanh,
            layer_norm_eps: 1e-6,
        }
    }

    /// Tokens per image: patches per side squared (a remainder of the side is cut off).
    pub fn num_patches(&self) -> usize {
        (self.image_size / self.patch_size).pow(2)
    }
}

/// Parses a SigLIP vision config from HF JSON: either a `SiglipVisionConfig` or a full
/// `SiglipConfig` (as in `google/siglip-so400m-patch14-384/config.json`), whose
/// `vision_config` is used. Missing fields take HF's defaults.
pub fn parse_vision_config(json: &str) -> Result<VisionConfig, EncoderError> {
    let cfg_err = |reason: String| EncoderError::Config {
        what: "siglip",
        reason,
    };
    let value: serde_json::Value =
        serde_json::from_str(json).map_err(|e| cfg_err(format!("not JSON: {e}")))?;
    let vision = value.get("vision_config").cloned().unwrap_or(value);
    let cfg: VisionConfig = serde_json::from_value(vision)
        .map_err(|e| cfg_err(format!("not a SigLIP vision config: {e}")))?;
    validate(&cfg)?;
    Ok(cfg)
}

/// The vision config of `google/siglip-so400m-patch14-384`, the tower RDT uses.
pub fn so400m_patch14_384() -> VisionConfig {
    VisionConfig {
        image_size: 384,
        ..VisionConfig::paligemma_3b_224()
    }
}

pub(crate) fn validate(cfg: &VisionConfig) -> Result<(), EncoderError> {
    let cfg_err = |reason: String| {
        Err(EncoderError::Config {
            what: "siglip",
            reason,
        })
    };
    if cfg.hidden_size == 0
        || cfg.num_attention_heads == 0
        || cfg.patch_size == 0
        || cfg.num_channels == 0
    {
        return cfg_err(format!("zero-sized dimension in {cfg:?}"));
    }
    if !cfg.hidden_size.is_multiple_of(cfg.num_attention_heads) {
        return cfg_err(format!(
            "hidden_size {} not divisible by {} heads",
            cfg.hidden_size, cfg.num_attention_heads
        ));
    }
    // Like HF's stride-`patch` convolution, a remainder (384 = 27 * 14 + 6) is cut off.
    if cfg.image_size < cfg.patch_size {
        return cfg_err(format!(
            "image_size {} is smaller than patch_size {}",
            cfg.image_size, cfg.patch_size
        ));
    }
    Ok(())
}

/// Every tensor of the vision tower, with its shape, named as in the HF checkpoint.
pub fn expected_weights(cfg: &VisionConfig) -> Vec<(String, Vec<usize>)> {
    expected_tensors(|vb| SiglipVision::build(cfg, vb, &Device::Cpu, DType::F32))
}

/// Names the strict check answers for: the vision tower, minus the pooling head RDT does not use.
/// A full SigLIP checkpoint's `text_model.*`, `logit_scale` and `logit_bias` are outside it.
fn in_scope(name: &str) -> bool {
    name.starts_with("vision_model.") && !name.starts_with("vision_model.head.")
}

fn linear(vb: VarBuilder, d_in: usize, d_out: usize) -> candle_core::Result<Linear> {
    Ok(Linear::new(
        vb.get((d_out, d_in), "weight")?,
        Some(vb.get(d_out, "bias")?),
    ))
}

fn layer_norm(vb: VarBuilder, d: usize, eps: f64) -> candle_core::Result<LayerNorm> {
    Ok(LayerNorm::new(
        vb.get(d, "weight")?,
        vb.get(d, "bias")?,
        eps,
    ))
}

/// `SiglipAttention`: multi-head self-attention, scores scaled by `1/sqrt(head_dim)`.
struct Attention {
    q_proj: Linear,
    k_proj: Linear,
    v_proj: Linear,
    out_proj: Linear,
    num_heads: usize,
    scale: f64,
}

impl Attention {
    fn new(cfg: &VisionConfig, vb: VarBuilder) -> candle_core::Result<Self> {
        let h = cfg.hidden_size;
        Ok(Self {
            q_proj: linear(vb.pp("q_proj"), h, h)?,
            k_proj: linear(vb.pp("k_proj"), h, h)?,
            v_proj: linear(vb.pp("v_proj"), h, h)?,
            out_proj: linear(vb.pp("out_proj"), h, h)?,
            num_heads: cfg.num_attention_heads,
            scale: ((h / cfg.num_attention_heads) as f64).powf(-0.5),
        })
    }

    /// `(B, L, H) -> (B, L, H)`.
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let (b, l, h) = x.dims3()?;
        let heads = |proj: &Linear| -> candle_core::Result<Tensor> {
            proj.forward(x)?
                .reshape((b, l, self.num_heads, h / self.num_heads))?
                .transpose(1, 2)?
                .contiguous()
        };
        let (q, k, v) = (
            heads(&self.q_proj)?,
            heads(&self.k_proj)?,
            heads(&self.v_proj)?,
        );
        let scores = (q.matmul(&k.t()?)? * self.scale)?;
        let probs = candle_nn::ops::softmax_last_dim(&scores)?;
        let att = probs.matmul(&v)?.transpose(1, 2)?.reshape((b, l, h))?;
        self.out_proj.forward(&att)
    }
}

/// `SiglipEncoderLayer`: pre-LN attention and MLP, each with a residual.
struct EncoderLayer {
    self_attn: Attention,
    layer_norm1: LayerNorm,
    layer_norm2: LayerNorm,
    fc1: Linear,
    fc2: Linear,
    act: Activation,
}

impl EncoderLayer {
    fn new(cfg: &VisionConfig, vb: VarBuilder) -> candle_core::Result<Self> {
        let (h, m, eps) = (cfg.hidden_size, cfg.intermediate_size, cfg.layer_norm_eps);
        Ok(Self {
            self_attn: Attention::new(cfg, vb.pp("self_attn"))?,
            layer_norm1: layer_norm(vb.pp("layer_norm1"), h, eps)?,
            layer_norm2: layer_norm(vb.pp("layer_norm2"), h, eps)?,
            fc1: linear(vb.pp("mlp.fc1"), h, m)?,
            fc2: linear(vb.pp("mlp.fc2"), m, h)?,
            act: cfg.hidden_act,
        })
    }

    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let x = (x + self.self_attn.forward(&self.layer_norm1.forward(x)?)?)?;
        let y = self.layer_norm2.forward(&x)?;
        let y = self
            .fc2
            .forward(&self.act.forward(&self.fc1.forward(&y)?)?)?;
        y + x
    }
}

/// `SiglipVisionTransformer` without its head: embeddings, encoder, `post_layernorm`.
struct VisionTransformer {
    patch_embedding: Conv2d,
    /// `(patches, hidden)`, one learned vector per patch position.
    position_embedding: Tensor,
    layers: Vec<EncoderLayer>,
    post_layernorm: LayerNorm,
}

impl VisionTransformer {
    fn new(cfg: &VisionConfig, vb: VarBuilder) -> candle_core::Result<Self> {
        let (h, c, p) = (cfg.hidden_size, cfg.num_channels, cfg.patch_size);
        let emb = vb.pp("embeddings");
        let conv = emb.pp("patch_embedding");
        let patch_embedding = Conv2d::new(
            conv.get((h, c, p, p), "weight")?,
            Some(conv.get(h, "bias")?),
            Conv2dConfig {
                stride: p,
                ..Default::default()
            },
        );
        let position_embedding = emb
            .pp("position_embedding")
            .get((cfg.num_patches(), h), "weight")?;
        let layers = (0..cfg.num_hidden_layers)
            .map(|i| EncoderLayer::new(cfg, vb.pp(format!("encoder.layers.{i}"))))
            .collect::<candle_core::Result<_>>()?;
        Ok(Self {
            patch_embedding,
            position_embedding,
            layers,
            post_layernorm: layer_norm(vb.pp("post_layernorm"), h, cfg.layer_norm_eps)?,
        })
    }

    /// `(N, C, S, S) -> (N, patches, hidden)`.
    fn forward(&self, pixel_values: &Tensor) -> candle_core::Result<Tensor> {
        // (N, hidden, S/p, S/p) -> (N, patches, hidden), patches in row-major order.
        let patches = self
            .patch_embedding
            .forward(pixel_values)?
            .flatten_from(2)?
            .transpose(1, 2)?;
        let mut x = patches.broadcast_add(&self.position_embedding)?;
        for layer in &self.layers {
            x = layer.forward(&x)?;
        }
        self.post_layernorm.forward(&x)
    }
}

/// The loaded vision tower.
pub struct SiglipVision {
    model: VisionTransformer,
    config: VisionConfig,
    device: Device,
    dtype: DType,
}

impl SiglipVision {
    /// Loads the tower from safetensors whose names start with `prefix` (empty for an HF
    /// checkpoint; `siglip.weights.` in the golden file), strictly.
    pub fn load(
        config: &VisionConfig,
        weights: WeightFiles,
        prefix: &str,
        device: &Device,
        dtype: DType,
    ) -> Result<Self, EncoderError> {
        validate(config)?;
        check_device(device, dtype)?;
        load_strict(
            "siglip vision tower",
            weights.dict(prefix, in_scope),
            dtype,
            device,
            |vb| Self::build(config, vb, device, dtype),
        )
    }

    /// Loads `config.json` (HF format) and the safetensors weight files.
    pub fn from_files<P: AsRef<Path>>(
        config_json: &Path,
        weights: &[P],
        device: &Device,
        dtype: DType,
    ) -> Result<Self, EncoderError> {
        let json = super::error::read_text(config_json)?;
        let config = parse_vision_config(&json)?;
        Self::load(&config, WeightFiles::open(weights)?, "", device, dtype)
    }

    /// A tower with seeded random weights (benchmarks, cache tests).
    pub fn random(
        config: &VisionConfig,
        seed: u64,
        device: &Device,
        dtype: DType,
    ) -> Result<Self, EncoderError> {
        validate(config)?;
        check_device(device, dtype)?;
        load_random(seed, dtype, device, |vb| {
            Self::build(config, vb, device, dtype)
        })
    }

    fn build(
        config: &VisionConfig,
        vb: VarBuilder,
        device: &Device,
        dtype: DType,
    ) -> Result<Self, EncoderError> {
        let model = VisionTransformer::new(config, vb.pp("vision_model"))
            .ctx("loading siglip vision tower")?;
        Ok(Self {
            model,
            config: config.clone(),
            device: device.clone(),
            dtype,
        })
    }

    /// The tower's config.
    pub fn config(&self) -> &VisionConfig {
        &self.config
    }

    /// Tokens per image (729 for so400m-patch14-384).
    pub fn num_tokens(&self) -> usize {
        self.config.num_patches()
    }

    /// Width of each token (1152 for so400m).
    pub fn hidden_size(&self) -> usize {
        self.config.hidden_size
    }

    /// The input side length the tower was trained on.
    pub fn image_size(&self) -> usize {
        self.config.image_size
    }

    /// The device the weights live on.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// RDT's preprocessing for this tower's input size.
    pub fn preprocessor(&self) -> ImagePreprocessor {
        ImagePreprocessor::rdt(self.config.image_size)
    }

    /// `(N, C, S, S)` pixel values (any float dtype, any device) -> `(N, tokens, hidden)` in the
    /// tower's dtype.
    pub fn forward(&self, pixel_values: &Tensor) -> Result<Tensor, EncoderError> {
        let (s, c) = (self.config.image_size, self.config.num_channels);
        match pixel_values.dims() {
            [n, ch, hh, ww] if *n > 0 && *ch == c && *hh == s && *ww == s => {}
            dims => {
                return Err(EncoderError::BadInput {
                    what: "siglip vision tower",
                    reason: format!("pixel_values of shape {dims:?}, want (N>0, {c}, {s}, {s})"),
                })
            }
        }
        let x = pixel_values
            .to_device(&self.device)
            .and_then(|x| x.to_dtype(self.dtype))
            .ctx("siglip input")?;
        self.model.forward(&x).ctx("siglip forward")
    }

    /// Encodes preprocessed images as one batch.
    pub fn encode(&self, images: &[PixelValues]) -> Result<Tensor, EncoderError> {
        if images.is_empty() {
            return Err(EncoderError::BadInput {
                what: "siglip vision tower",
                reason: "no images".into(),
            });
        }
        let tensors = images
            .iter()
            .map(|p| p.to_tensor(&self.device))
            .collect::<candle_core::Result<Vec<_>>>();
        let batch = tensors
            .and_then(|t| Tensor::stack(&t, 0))
            .ctx("stacking images")?;
        self.forward(&batch)
    }
}

/// candle's CPU conv2d (the patch embedding) has no bf16/f16 kernel; fail at load time, not on
/// the first request.
fn check_device(device: &Device, dtype: DType) -> Result<(), EncoderError> {
    if device.is_cpu() && dtype != DType::F32 {
        return Err(EncoderError::Config {
            what: "siglip",
            reason: format!("{dtype:?} needs a GPU device; on the CPU the tower runs in f32"),
        });
    }
    Ok(())
}
