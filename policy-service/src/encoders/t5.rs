//! The T5 encoder (`T5EncoderModel.last_hidden_state`), written here rather than taken from
//! candle because candle's `T5EncoderModel::forward` takes no attention mask, and RDT's batched
//! language path needs one: padded positions must be hidden from every query, as HF does by adding
//! `finfo(f32).min` to the position bias of masked keys.
//!
//! Module names follow the HF state dict (`shared`, `encoder.block.{i}.layer.{0,1}.*`,
//! `encoder.final_layer_norm`), so `google/t5-v1_1-xxl` safetensors load strictly.

use super::error::{EncoderError, TensorContext};
use super::weights::{expected_tensors, load_random, load_strict, WeightFiles};
use candle_core::{DType, Device, Module, Tensor, D};
use candle_nn::{Activation, Embedding, Linear, VarBuilder};
use std::path::Path;

/// The fields of an HF `T5Config` the encoder uses.
#[derive(Clone, Debug, PartialEq, serde::Deserialize, serde::Serialize)]
pub struct T5Config {
    /// Vocabulary size (32128 for t5-v1_1).
    pub vocab_size: usize,
    /// Model width (4096 for t5-v1_1-xxl).
    pub d_model: usize,
    /// Width of one attention head.
    pub d_kv: usize,
    /// Hidden width of the feed-forward layer.
    pub d_ff: usize,
    /// Number of encoder blocks.
    pub num_layers: usize,
    /// Attention heads per block.
    pub num_heads: usize,
    /// Relative position buckets (both directions together).
    #[serde(default = "default_buckets")]
    pub relative_attention_num_buckets: usize,
    /// Distance beyond which all positions share the last bucket.
    #[serde(default = "default_max_distance")]
    pub relative_attention_max_distance: usize,
    /// RMS norm epsilon.
    #[serde(default = "default_eps")]
    pub layer_norm_epsilon: f64,
    /// `relu` (original T5), `gated-gelu` (v1.1) and the like.
    #[serde(default = "default_ff")]
    pub feed_forward_proj: String,
    /// Padding token id (0).
    #[serde(default)]
    pub pad_token_id: u32,
}

fn default_buckets() -> usize {
    32
}
fn default_max_distance() -> usize {
    128
}
fn default_eps() -> f64 {
    1e-6
}
fn default_ff() -> String {
    "relu".into()
}

impl T5Config {
    /// Parses an HF `config.json`.
    pub fn from_json(json: &str) -> Result<Self, EncoderError> {
        let cfg: T5Config = serde_json::from_str(json).map_err(|e| EncoderError::Config {
            what: "t5",
            reason: format!("not a T5 config: {e}"),
        })?;
        cfg.feed_forward()?;
        let cfg_err = |reason: String| Err(EncoderError::Config { what: "t5", reason });
        if cfg.d_model == 0
            || cfg.d_kv == 0
            || cfg.num_heads == 0
            || cfg.vocab_size == 0
            || cfg.d_ff == 0
        {
            return cfg_err(format!("zero-sized dimension in {cfg:?}"));
        }
        if cfg.relative_attention_num_buckets < 4 || cfg.relative_attention_max_distance == 0 {
            return cfg_err(
                "relative attention needs >= 4 buckets and a positive max distance".into(),
            );
        }
        Ok(cfg)
    }

    /// The config of `google/t5-v1_1-xxl`, the encoder RDT was trained with.
    pub fn t5_v1_1_xxl() -> Self {
        Self {
            vocab_size: 32128,
            d_model: 4096,
            d_kv: 64,
            d_ff: 10240,
            num_layers: 24,
            num_heads: 64,
            relative_attention_num_buckets: 32,
            relative_attention_max_distance: 128,
            layer_norm_epsilon: 1e-6,
            feed_forward_proj: "gated-gelu".into(),
            pad_token_id: 0,
        }
    }

    /// `(gated, activation)` as HF derives them from `feed_forward_proj`; `gated-gelu` means the
    /// tanh approximation (`gelu_new`), plain `gelu` the exact one.
    fn feed_forward(&self) -> Result<(bool, Activation), EncoderError> {
        let (gated, act) = match self.feed_forward_proj.split_once('-') {
            Some(("gated", act)) => (true, act),
            None => (false, self.feed_forward_proj.as_str()),
            // Anything else with a dash is rejected by HF too.
            Some(_) => (false, ""),
        };
        let act = match (gated, act) {
            (true, "gelu") | (_, "gelu_new") => Activation::NewGelu,
            (false, "gelu") => Activation::Gelu,
            (_, "relu") => Activation::Relu,
            (_, "silu") => Activation::Silu,
            _ => {
                return Err(EncoderError::Config {
                    what: "t5",
                    reason: format!("unsupported feed_forward_proj {:?}", self.feed_forward_proj),
                })
            }
        };
        Ok((gated, act))
    }

    fn inner_dim(&self) -> usize {
        self.num_heads * self.d_kv
    }
}

/// Every encoder tensor with its shape, in HF names, as the encoder asks for them.
pub fn expected_weights(cfg: &T5Config) -> Vec<(String, Vec<usize>)> {
    expected_tensors(|vb| T5Encoder::build(cfg, vb, "shared", &Device::Cpu, DType::F32))
}

/// The strict check covers the encoder and its token embedding; a full encoder-decoder
/// checkpoint's `decoder.*` and `lm_head.*` are outside it.
fn in_scope(name: &str) -> bool {
    name == "shared.weight" || name.starts_with("encoder.")
}

/// HF's `T5LayerNorm`: RMS without mean-centring or bias, computed in f32.
struct RmsNorm {
    weight: Tensor,
    eps: f64,
}

impl RmsNorm {
    fn load(vb: VarBuilder, d: usize, eps: f64) -> candle_core::Result<Self> {
        Ok(Self {
            weight: vb.get(d, "weight")?,
            eps,
        })
    }

    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let dtype = x.dtype();
        let xf = x.to_dtype(DType::F32)?;
        let var = xf.sqr()?.mean_keepdim(D::Minus1)?;
        let y = xf
            .broadcast_div(&(var + self.eps)?.sqrt()?)?
            .to_dtype(dtype)?;
        y.broadcast_mul(&self.weight)
    }
}

fn linear(vb: VarBuilder, d_in: usize, d_out: usize) -> candle_core::Result<Linear> {
    Ok(Linear::new(vb.get((d_out, d_in), "weight")?, None))
}

struct Block {
    norm_attn: RmsNorm,
    q: Linear,
    k: Linear,
    v: Linear,
    o: Linear,
    norm_ff: RmsNorm,
    wi: Linear,
    wi_gate: Option<Linear>,
    wo: Linear,
}

/// The T5 encoder stack with its token embedding.
pub struct T5Encoder {
    config: T5Config,
    act: Activation,
    embed: Embedding,
    relative_bias: Embedding,
    blocks: Vec<Block>,
    final_norm: RmsNorm,
    device: Device,
    dtype: DType,
}

impl T5Encoder {
    /// Loads the encoder from safetensors whose names start with `prefix`, strictly.
    pub fn load(
        config: &T5Config,
        weights: WeightFiles,
        prefix: &str,
        device: &Device,
        dtype: DType,
    ) -> Result<Self, EncoderError> {
        const TIED: &str = "encoder.embed_tokens.weight";
        let dict = weights.dict(prefix, in_scope);
        // T5EncoderModel ties `encoder.embed_tokens` to `shared`; checkpoints carry one or both,
        // and the copy not used is not unexpected.
        let (dict, embed_name) = if dict.contains("shared.weight") || !dict.contains(TIED) {
            (dict.retain(|n| n != TIED), "shared")
        } else {
            (dict, "encoder.embed_tokens")
        };
        load_strict("t5 encoder", dict, dtype, device, |vb| {
            Self::build(config, vb, embed_name, device, dtype)
        })
    }

    /// Loads `config.json` (HF format) and the safetensors weight files.
    pub fn from_files<P: AsRef<Path>>(
        config_json: &Path,
        weights: &[P],
        device: &Device,
        dtype: DType,
    ) -> Result<Self, EncoderError> {
        let json = super::error::read_text(config_json)?;
        Self::load(
            &T5Config::from_json(&json)?,
            WeightFiles::open(weights)?,
            "",
            device,
            dtype,
        )
    }

    /// An encoder with seeded random weights (tests, benchmarks).
    pub fn random(
        config: &T5Config,
        seed: u64,
        device: &Device,
        dtype: DType,
    ) -> Result<Self, EncoderError> {
        load_random(seed, dtype, device, |vb| {
            Self::build(config, vb, "shared", device, dtype)
        })
    }

    fn build(
        config: &T5Config,
        vb: VarBuilder,
        embed_name: &str,
        device: &Device,
        dtype: DType,
    ) -> Result<Self, EncoderError> {
        let (gated, act) = config.feed_forward()?;
        let (d, inner, ff, eps) = (
            config.d_model,
            config.inner_dim(),
            config.d_ff,
            config.layer_norm_epsilon,
        );
        let load = || -> candle_core::Result<Self> {
            let embed = Embedding::new(vb.pp(embed_name).get((config.vocab_size, d), "weight")?, d);
            let enc = vb.pp("encoder");
            let rel = enc.pp("block.0.layer.0.SelfAttention.relative_attention_bias");
            let relative_bias = Embedding::new(
                rel.get(
                    (config.relative_attention_num_buckets, config.num_heads),
                    "weight",
                )?,
                config.num_heads,
            );
            let mut blocks = Vec::with_capacity(config.num_layers);
            for i in 0..config.num_layers {
                let l = enc.pp(format!("block.{i}.layer"));
                let att = l.pp("0.SelfAttention");
                let dense = l.pp("1.DenseReluDense");
                let (wi, wi_gate) = if gated {
                    (
                        linear(dense.pp("wi_0"), d, ff)?,
                        Some(linear(dense.pp("wi_1"), d, ff)?),
                    )
                } else {
                    (linear(dense.pp("wi"), d, ff)?, None)
                };
                blocks.push(Block {
                    norm_attn: RmsNorm::load(l.pp("0.layer_norm"), d, eps)?,
                    q: linear(att.pp("q"), d, inner)?,
                    k: linear(att.pp("k"), d, inner)?,
                    v: linear(att.pp("v"), d, inner)?,
                    o: linear(att.pp("o"), inner, d)?,
                    norm_ff: RmsNorm::load(l.pp("1.layer_norm"), d, eps)?,
                    wi,
                    wi_gate,
                    wo: linear(dense.pp("wo"), ff, d)?,
                });
            }
            let final_norm = RmsNorm::load(enc.pp("final_layer_norm"), d, eps)?;
            Ok(Self {
                config: config.clone(),
                act,
                embed,
                relative_bias,
                blocks,
                final_norm,
                device: device.clone(),
                dtype,
            })
        };
        load().ctx("loading t5 encoder")
    }

    /// The encoder's config.
    pub fn config(&self) -> &T5Config {
        &self.config
    }

    /// Output width (4096 for t5-v1_1-xxl).
    pub fn hidden_size(&self) -> usize {
        self.config.d_model
    }

    /// `(B, L)` token ids and an optional `(B, L)` 0/1 attention mask -> `(B, L, d_model)`.
    /// Masked positions are still computed (as in HF) but no position attends to them.
    pub fn forward(
        &self,
        input_ids: &[Vec<u32>],
        attention_mask: Option<&[Vec<u8>]>,
    ) -> Result<Tensor, EncoderError> {
        let bad = |reason: String| EncoderError::BadInput {
            what: "t5 encoder",
            reason,
        };
        let b = input_ids.len();
        let l = input_ids.first().map_or(0, Vec::len);
        if b == 0 || l == 0 {
            return Err(bad("empty batch or empty sequence".into()));
        }
        if input_ids.iter().any(|r| r.len() != l) {
            return Err(bad("rows of input_ids differ in length".into()));
        }
        if let Some(&id) = input_ids
            .iter()
            .flatten()
            .find(|&&id| id as usize >= self.config.vocab_size)
        {
            return Err(bad(format!(
                "token id {id} outside the vocabulary of {}",
                self.config.vocab_size
            )));
        }
        if let Some(mask) = attention_mask {
            if mask.len() != b || mask.iter().any(|r| r.len() != l) {
                return Err(bad(format!(
                    "attention_mask must be {b}x{l} like input_ids"
                )));
            }
            if mask.iter().any(|r| r.iter().all(|&m| m == 0)) {
                return Err(bad("a row of attention_mask masks every token".into()));
            }
        }
        let ids: Vec<u32> = input_ids.iter().flatten().copied().collect();
        let mask: Option<Vec<f32>> =
            attention_mask.map(|m| m.iter().flatten().map(|&v| f32::from(v != 0)).collect());
        self.forward_tensors(&ids, mask.as_deref(), b, l)
            .ctx("t5 forward")
    }

    fn forward_tensors(
        &self,
        ids: &[u32],
        mask: Option<&[f32]>,
        b: usize,
        l: usize,
    ) -> candle_core::Result<Tensor> {
        let (h, dk) = (self.config.num_heads, self.config.d_kv);
        let ids = Tensor::from_slice(ids, (b, l), &self.device)?;
        let mut x = self.embed.forward(&ids)?;
        // (1, H, L, L) relative position bias shared by all blocks, plus the key mask.
        let buckets = Tensor::from_vec(self.buckets(l), (l, l), &self.device)?;
        let mut bias = self
            .relative_bias
            .forward(&buckets)?
            .permute((2, 0, 1))?
            .unsqueeze(0)?;
        if let Some(mask) = mask {
            let add: Vec<f32> = mask.iter().map(|&m| (1.0 - m) * f32::MIN).collect();
            let add = Tensor::from_vec(add, (b, 1, 1, l), &self.device)?.to_dtype(bias.dtype())?;
            bias = bias.broadcast_add(&add)?;
        }
        let bias = bias.to_dtype(DType::F32)?;
        for blk in &self.blocks {
            let y = blk.norm_attn.forward(&x)?;
            let heads = |lin: &Linear| -> candle_core::Result<Tensor> {
                lin.forward(&y)?
                    .reshape((b, l, h, dk))?
                    .transpose(1, 2)?
                    .contiguous()
            };
            let (q, k, v) = (heads(&blk.q)?, heads(&blk.k)?, heads(&blk.v)?);
            // T5 does not scale scores by 1/sqrt(d_kv); the init absorbs it.
            let scores = q
                .matmul(&k.t()?)?
                .to_dtype(DType::F32)?
                .broadcast_add(&bias)?;
            let probs = candle_nn::ops::softmax_last_dim(&scores)?.to_dtype(v.dtype())?;
            let att = probs.matmul(&v)?.transpose(1, 2)?.reshape((b, l, h * dk))?;
            x = (x + blk.o.forward(&att)?)?;
            let y = blk.norm_ff.forward(&x)?;
            let mut hid = self.act.forward(&blk.wi.forward(&y)?)?;
            if let Some(gate) = &blk.wi_gate {
                hid = (hid * gate.forward(&y)?)?;
            }
            x = (x + blk.wo.forward(&hid)?)?;
        }
        self.final_norm.forward(&x)
    }

    /// HF's bidirectional `_relative_position_bucket` for every (query, key) pair, in f32 as
    /// torch computes it so bucket edges round the same way.
    fn buckets(&self, l: usize) -> Vec<u32> {
        let half = (self.config.relative_attention_num_buckets / 2) as i64;
        let max_exact = half / 2;
        let log_span =
            ((self.config.relative_attention_max_distance as f64) / max_exact as f64).ln() as f32;
        let mut out = Vec::with_capacity(l * l);
        for q in 0..l as i64 {
            for k in 0..l as i64 {
                let rel = k - q;
                let base = if rel > 0 { half } else { 0 };
                let dist = rel.abs();
                let bucket = if dist < max_exact {
                    dist
                } else {
                    let large = ((dist as f32 / max_exact as f32).ln() / log_span
                        * (half - max_exact) as f32) as i64;
                    (max_exact + large).min(half - 1)
                };
                out.push((base + bucket) as u32);
            }
        }
        out
    }

    /// The dtype of the weights and outputs.
    pub fn dtype(&self) -> DType {
        self.dtype
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Buckets at the log-range edges (distance 16, 32, 64 land exactly on 2, 4, 6 in HF's f32
    /// formula) and the clamp at 128; values from `_relative_position_bucket` evaluated in f32.
    #[test]
    fn relative_buckets_match_hf_at_the_edges() {
        let mut cfg = T5Config::t5_v1_1_xxl();
        (
            cfg.vocab_size,
            cfg.d_model,
            cfg.d_kv,
            cfg.d_ff,
            cfg.num_layers,
            cfg.num_heads,
        ) = (8, 4, 2, 4, 1, 2);
        let enc = T5Encoder::random(&cfg, 0, &Device::Cpu, DType::F32).unwrap();
        let l = 140;
        let b = enc.buckets(l);
        let at = |q: usize, k: usize| b[q * l + k];
        for (d, want) in [
            (0, 0),
            (1, 1),
            (7, 7),
            (8, 8),
            (15, 9),
            (16, 10),
            (31, 11),
            (32, 12),
            (64, 14),
            (127, 15),
            (139, 15),
        ] {
            assert_eq!(at(d, 0), want, "key {d} before the query");
            if d > 0 {
                assert_eq!(at(0, d), want + 16, "key {d} after the query");
            }
        }
    }
}
