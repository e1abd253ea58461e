//! The SigLIP vision tower RDT conditions on: `SiglipVisionModel.last_hidden_state`, i.e. the
//! patch tokens after `post_layernorm`, without the pooling head.
//!
//! The network is candle's `siglip::VisionModel` (`use_head = false`), which follows HF's
//! modules one to one (conv patch embedding, learned positions, pre-LN blocks with tanh GELU,
//! post-layernorm); the golden file checks it against HF `transformers` 4.41. What this module
//! adds is the config handling, strict weight loading and input validation.

use super::error::{EncoderError, TensorContext};
use super::image::{ImagePreprocessor, PixelValues};
use super::weights::{check_strict, random_tensors, WeightFiles};
use candle_core::{DType, Device, Module, Tensor};
use candle_nn::VarBuilder;
use candle_transformers::models::siglip::{VisionConfig, VisionModel};
use std::path::Path;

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
    let mut cfg: VisionConfig = serde_json::from_value(vision.clone())
        .map_err(|e| cfg_err(format!("not a SigLIP vision config: {e}")))?;
    // candle's serde default for `patch_size` is HF's 16 only by coincidence; be explicit.
    if vision.get("patch_size").is_none() {
        cfg.patch_size = 16;
    }
    validate(&cfg)?;
    Ok(cfg)
}

/// The vision config of `google/siglip-so400m-patch14-384`, the tower RDT uses.
pub fn so400m_patch14_384() -> VisionConfig {
    let mut cfg = VisionConfig::paligemma_3b_224();
    cfg.image_size = 384;
    cfg
}

fn validate(cfg: &VisionConfig) -> Result<(), EncoderError> {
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
    let (h, m, p, c) = (
        cfg.hidden_size,
        cfg.intermediate_size,
        cfg.patch_size,
        cfg.num_channels,
    );
    let n = cfg.num_patches();
    let mut w = vec![
        (
            "vision_model.embeddings.patch_embedding.weight".to_string(),
            vec![h, c, p, p],
        ),
        (
            "vision_model.embeddings.patch_embedding.bias".to_string(),
            vec![h],
        ),
        (
            "vision_model.embeddings.position_embedding.weight".to_string(),
            vec![n, h],
        ),
    ];
    for i in 0..cfg.num_hidden_layers {
        let l = format!("vision_model.encoder.layers.{i}");
        for proj in ["q_proj", "k_proj", "v_proj", "out_proj"] {
            w.push((format!("{l}.self_attn.{proj}.weight"), vec![h, h]));
            w.push((format!("{l}.self_attn.{proj}.bias"), vec![h]));
        }
        for norm in ["layer_norm1", "layer_norm2"] {
            w.push((format!("{l}.{norm}.weight"), vec![h]));
            w.push((format!("{l}.{norm}.bias"), vec![h]));
        }
        w.push((format!("{l}.mlp.fc1.weight"), vec![m, h]));
        w.push((format!("{l}.mlp.fc1.bias"), vec![m]));
        w.push((format!("{l}.mlp.fc2.weight"), vec![h, m]));
        w.push((format!("{l}.mlp.fc2.bias"), vec![h]));
    }
    w.push(("vision_model.post_layernorm.weight".to_string(), vec![h]));
    w.push(("vision_model.post_layernorm.bias".to_string(), vec![h]));
    w
}

/// Names the strict check answers for: the vision tower, minus the pooling head RDT does not use.
/// A full SigLIP checkpoint's `text_model.*`, `logit_scale` and `logit_bias` are outside it.
fn in_scope(name: &str) -> bool {
    name.starts_with("vision_model.") && !name.starts_with("vision_model.head.")
}

/// The loaded vision tower.
pub struct SiglipVision {
    model: VisionModel,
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
        check_strict(
            "siglip vision tower",
            &weights.shapes(prefix),
            &expected_weights(config),
            in_scope,
        )?;
        Self::build(
            config,
            weights.var_builder(prefix, dtype, device),
            device,
            dtype,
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
        let tensors = random_tensors(&expected_weights(config), seed, device)?;
        Self::build(
            config,
            VarBuilder::from_tensors(tensors, dtype, device),
            device,
            dtype,
        )
    }

    fn build(
        config: &VisionConfig,
        vb: VarBuilder,
        device: &Device,
        dtype: DType,
    ) -> Result<Self, EncoderError> {
        // candle's CPU conv2d (the patch embedding) has no bf16/f16 kernel; fail here, not on
        // the first request.
        if device.is_cpu() && dtype != DType::F32 {
            return Err(EncoderError::Config {
                what: "siglip",
                reason: format!("{dtype:?} needs a GPU device; on the CPU the tower runs in f32"),
            });
        }
        let model = VisionModel::new(config, false, vb.pp("vision_model"))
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
