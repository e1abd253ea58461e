//! The differentiable `RDTRunner` forward: adaptors, embedders, position tables, blocks and final
//! layer built only from candle ops that have a backward pass.
//!
//! The inference path ([`crate::rdt`]) runs fused CPU kernels that autograd cannot see through
//! (candle-training.md, trap 1), so training has its own forward. It computes the same function:
//! the golden file `rdt_tiny_train_loss.safetensors` checks the loss and every gradient against
//! the official PyTorch code. Only the norm formula is shared with inference
//! ([`RmsNorm::forward_generic`], which is plain candle ops).
//!
//! Parameters are [`Var`]s in a [`VarMap`] under the official state-dict names
//! (`model.blocks.0.attn.qkv.weight`, `state_adaptor.0.weight`, ...), so [`VarMap::save`] writes a
//! file the strict inference loader reads unchanged.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor, Var, D};
use candle_nn::VarMap;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal, Uniform};

use super::TrainError;
use crate::rdt::config::{AdaptorKind, NormKind, RunnerConfig};
use crate::rdt::embedding::{
    cond_pos_embed_init, timestep_sinusoid, x_pos_embed_init, FREQ_EMBED_DIM,
};
use crate::rdt::model::CondKind;
use crate::rdt::norm::RmsNorm;
use crate::weights::{Init, StateDict, VarStore};

type Result<T> = std::result::Result<T, TrainError>;

/// Added to the attention scores of masked (padding) language tokens: exp() of it is exactly 0
/// in f32, as with the official boolean SDPA mask, without the NaN risks of -inf in a backward.
const MASKED_SCORE: f64 = -1e9;

/// How a parameter starts when training from a random init (the official `initialize_weights`:
/// xavier-uniform linears with zero biases, normal(0.02) for the t/freq embedder MLPs, zeros for
/// the last projection, ones for the norms, sin-cos position tables).
#[derive(Debug, Clone)]
pub enum ParamInit {
    Xavier { fan_in: usize, fan_out: usize },
    Normal(f32),
    Zeros,
    Ones,
    Value(Tensor),
}

/// Where a network's tensors come from.
trait ParamSource {
    fn param(&mut self, name: &str, shape: &[usize], init: ParamInit) -> Result<Tensor>;
}

/// Trainable variables, created from a seed or read (strictly) from a state dict.
struct VarSource<'a> {
    device: Device,
    origin: VarOrigin<'a>,
    vars: Vec<(String, Var)>,
}

enum VarOrigin<'a> {
    Random(u64),
    Dict(&'a VarStore),
}

impl ParamSource for VarSource<'_> {
    fn param(&mut self, name: &str, shape: &[usize], init: ParamInit) -> Result<Tensor> {
        let t = match &self.origin {
            VarOrigin::Random(seed) => random_param(*seed, name, shape, &init, &self.device)?,
            // The strict store records the name and shape; `finish` reports every problem.
            VarOrigin::Dict(vs) => vs.root().get(name, shape, Init::Bias)?,
        };
        let var = Var::from_tensor(&t.to_dtype(DType::F32)?)?;
        let out = var.as_tensor().clone();
        self.vars.push((name.to_string(), var));
        Ok(out)
    }
}

/// Plain (non-variable) tensors by name, for evaluating EMA weights without building a graph.
struct PlainSource<'a>(&'a HashMap<String, Tensor>);

impl ParamSource for PlainSource<'_> {
    fn param(&mut self, name: &str, shape: &[usize], _init: ParamInit) -> Result<Tensor> {
        let t = self
            .0
            .get(name)
            .ok_or_else(|| TrainError::MissingParam(name.to_string()))?;
        if t.dims() != shape {
            return Err(TrainError::ParamShape {
                name: name.to_string(),
                expected: shape.to_vec(),
                got: t.dims().to_vec(),
            });
        }
        Ok(t.clone())
    }
}

/// FNV-1a of the name, so a parameter's random values do not depend on build order.
fn name_seed(seed: u64, name: &str) -> u64 {
    let mut h: u64 = 0xcbf29ce484222325;
    for b in name.bytes() {
        h ^= b as u64;
        h = h.wrapping_mul(0x100000001b3);
    }
    h ^ seed
}

fn random_param(
    seed: u64,
    name: &str,
    shape: &[usize],
    init: &ParamInit,
    device: &Device,
) -> Result<Tensor> {
    let n: usize = shape.iter().product();
    let mut rng = ChaCha8Rng::seed_from_u64(name_seed(seed, name));
    let data: Vec<f32> = match init {
        ParamInit::Value(t) => return Ok(t.to_dtype(DType::F32)?.to_device(device)?),
        ParamInit::Zeros => vec![0.0; n],
        ParamInit::Ones => vec![1.0; n],
        ParamInit::Normal(std) => {
            let d = Normal::new(0.0f32, *std).map_err(|e| TrainError::Init(e.to_string()))?;
            (0..n).map(|_| d.sample(&mut rng)).collect()
        }
        ParamInit::Xavier { fan_in, fan_out } => {
            let a = (6.0 / (fan_in + fan_out) as f64).sqrt() as f32;
            let d = Uniform::new_inclusive(-a, a).map_err(|e| TrainError::Init(e.to_string()))?;
            (0..n).map(|_| d.sample(&mut rng)).collect()
        }
    };
    Ok(Tensor::from_vec(data, shape, device)?)
}

/// `nn.Linear` as `x W^T + b` over the last dimension.
#[derive(Debug, Clone)]
struct Lin {
    w: Tensor,
    b: Tensor,
}

impl Lin {
    fn new(
        src: &mut dyn ParamSource,
        name: &str,
        in_dim: usize,
        out_dim: usize,
        weight_init: Option<ParamInit>,
    ) -> Result<Lin> {
        let init = weight_init.unwrap_or(ParamInit::Xavier {
            fan_in: in_dim,
            fan_out: out_dim,
        });
        Ok(Lin {
            w: src.param(&format!("{name}.weight"), &[out_dim, in_dim], init)?,
            b: src.param(&format!("{name}.bias"), &[out_dim], ParamInit::Zeros)?,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut dims = x.dims().to_vec();
        let in_dim = dims.pop().unwrap_or(1);
        let rows = x.elem_count() / in_dim.max(1);
        let y = x
            .reshape((rows, in_dim))?
            .matmul(&self.w.t()?)?
            .broadcast_add(&self.b)?;
        dims.push(self.w.dim(0)?);
        Ok(y.reshape(dims)?)
    }
}

/// `Linear` or `mlp{n}x_gelu` (tanh GELU between the layers).
#[derive(Debug, Clone)]
struct Mlp(Vec<Lin>);

impl Mlp {
    fn adaptor(
        src: &mut dyn ParamSource,
        name: &str,
        kind: AdaptorKind,
        in_dim: usize,
        out_dim: usize,
    ) -> Result<Mlp> {
        match kind {
            AdaptorKind::Linear => Ok(Mlp(vec![Lin::new(src, name, in_dim, out_dim, None)?])),
            AdaptorKind::MlpGelu(n) => (0..n)
                .map(|i| {
                    let d_in = if i == 0 { in_dim } else { out_dim };
                    Lin::new(src, &format!("{name}.{}", 2 * i), d_in, out_dim, None)
                })
                .collect::<Result<_>>()
                .map(Mlp),
        }
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut y = x.clone();
        for (i, l) in self.0.iter().enumerate() {
            if i > 0 {
                y = y.gelu()?;
            }
            y = l.forward(&y)?;
        }
        Ok(y)
    }
}

/// `TimestepEmbedder`: `[cos, sin]` sinusoid (256) -> Linear -> SiLU -> Linear.
#[derive(Debug, Clone)]
struct Embedder {
    fc1: Lin,
    fc2: Lin,
}

impl Embedder {
    fn new(src: &mut dyn ParamSource, name: &str, h: usize) -> Result<Embedder> {
        Ok(Embedder {
            fc1: Lin::new(
                src,
                &format!("{name}.mlp.0"),
                FREQ_EMBED_DIM,
                h,
                Some(ParamInit::Normal(0.02)),
            )?,
            fc2: Lin::new(
                src,
                &format!("{name}.mlp.2"),
                h,
                h,
                Some(ParamInit::Normal(0.02)),
            )?,
        })
    }

    fn forward(&self, values: &[f32], device: &Device) -> Result<Tensor> {
        let emb = timestep_sinusoid(values, device)?;
        self.fc2.forward(&self.fc1.forward(&emb)?.silu()?)
    }
}

fn norm(src: &mut dyn ParamSource, name: &str, dim: usize, kind: NormKind) -> Result<RmsNorm> {
    let w = src.param(&format!("{name}.weight"), &[dim], ParamInit::Ones)?;
    Ok(RmsNorm::from_weight(w, kind))
}

/// Scaled dot-product attention over (B, heads, N, hd) x (B, heads, L, hd), with an optional
/// additive key bias (B, 1, 1, L).
fn attend(q: &Tensor, k: &Tensor, v: &Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
    let hd = q.dim(D::Minus1)?;
    let scores = (q.matmul(&k.t()?)? * (1.0 / (hd as f64).sqrt()))?;
    let scores = match bias {
        Some(b) => scores.broadcast_add(b)?,
        None => scores,
    };
    let p = candle_nn::ops::softmax(&scores, D::Minus1)?;
    Ok(p.matmul(v)?)
}

/// (B, N, heads * hd) <- (B, heads, N, hd).
fn merge_heads(x: &Tensor) -> Result<Tensor> {
    let (b, h, n, hd) = x.dims4()?;
    Ok(x.transpose(1, 2)?.contiguous()?.reshape((b, n, h * hd))?)
}

/// Part `i` of `parts` equal splits along dim 2 of (B, N, parts, heads, hd), as (B, heads, N, hd).
fn head_part(x: &Tensor, i: usize) -> Result<Tensor> {
    Ok(x.narrow(2, i, 1)?
        .squeeze(2)?
        .transpose(1, 2)?
        .contiguous()?)
}

#[derive(Debug, Clone)]
struct Block {
    norm1: RmsNorm,
    qkv: Lin,
    attn_q_norm: RmsNorm,
    attn_k_norm: RmsNorm,
    attn_proj: Lin,
    norm2: RmsNorm,
    cq: Lin,
    ckv: Lin,
    cross_q_norm: RmsNorm,
    cross_k_norm: RmsNorm,
    cross_proj: Lin,
    norm3: RmsNorm,
    fc1: Lin,
    fc2: Lin,
    heads: usize,
}

impl Block {
    fn new(
        src: &mut dyn ParamSource,
        p: &str,
        h: usize,
        heads: usize,
        kind: NormKind,
    ) -> Result<Block> {
        let hd = h / heads;
        Ok(Block {
            norm1: norm(src, &format!("{p}.norm1"), h, kind)?,
            qkv: Lin::new(src, &format!("{p}.attn.qkv"), h, 3 * h, None)?,
            attn_q_norm: norm(src, &format!("{p}.attn.q_norm"), hd, kind)?,
            attn_k_norm: norm(src, &format!("{p}.attn.k_norm"), hd, kind)?,
            attn_proj: Lin::new(src, &format!("{p}.attn.proj"), h, h, None)?,
            norm2: norm(src, &format!("{p}.norm2"), h, kind)?,
            cq: Lin::new(src, &format!("{p}.cross_attn.q"), h, h, None)?,
            ckv: Lin::new(src, &format!("{p}.cross_attn.kv"), h, 2 * h, None)?,
            cross_q_norm: norm(src, &format!("{p}.cross_attn.q_norm"), hd, kind)?,
            cross_k_norm: norm(src, &format!("{p}.cross_attn.k_norm"), hd, kind)?,
            cross_proj: Lin::new(src, &format!("{p}.cross_attn.proj"), h, h, None)?,
            norm3: norm(src, &format!("{p}.norm3"), h, kind)?,
            fc1: Lin::new(src, &format!("{p}.ffn.fc1"), h, h, None)?,
            fc2: Lin::new(src, &format!("{p}.ffn.fc2"), h, h, None)?,
            heads,
        })
    }

    /// timm `Attention`: qkv split `[q | k | v]`, heads-major, per-head q/k norms, no mask.
    fn self_attn(&self, x: &Tensor) -> Result<Tensor> {
        let (b, n, h) = x.dims3()?;
        let hd = h / self.heads;
        let qkv = self.qkv.forward(x)?.reshape((b, n, 3, self.heads, hd))?;
        let q = self.attn_q_norm.forward_generic(&head_part(&qkv, 0)?)?;
        let k = self.attn_k_norm.forward_generic(&head_part(&qkv, 1)?)?;
        let v = head_part(&qkv, 2)?;
        self.attn_proj
            .forward(&merge_heads(&attend(&q, &k, &v, None)?)?)
    }

    /// `CrossAttention`: kv split `[k | v]`, per-head q/k norms, optional key bias.
    fn cross_attn(&self, x: &Tensor, c: &Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
        let (b, n, h) = x.dims3()?;
        let l = c.dim(1)?;
        let hd = h / self.heads;
        let q = self
            .cq
            .forward(x)?
            .reshape((b, n, self.heads, hd))?
            .transpose(1, 2)?
            .contiguous()?;
        let q = self.cross_q_norm.forward_generic(&q)?;
        let kv = self.ckv.forward(c)?.reshape((b, l, 2, self.heads, hd))?;
        let k = self.cross_k_norm.forward_generic(&head_part(&kv, 0)?)?;
        let v = head_part(&kv, 1)?;
        self.cross_proj
            .forward(&merge_heads(&attend(&q, &k, &v, bias)?)?)
    }

    fn forward(&self, x: &Tensor, c: &Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
        let x = (x + self.self_attn(&self.norm1.forward_generic(x)?)?)?;
        let x = (&x + self.cross_attn(&self.norm2.forward_generic(&x)?, c, bias)?)?;
        let f = self
            .fc2
            .forward(&self.fc1.forward(&self.norm3.forward_generic(&x)?)?.gelu()?)?;
        Ok((x + f)?)
    }
}

/// The whole runner's network, over tensors from one [`ParamSource`].
#[derive(Debug, Clone)]
struct Net {
    cfg: RunnerConfig,
    lang_adaptor: Mlp,
    img_adaptor: Mlp,
    state_adaptor: Mlp,
    t_embedder: Embedder,
    freq_embedder: Embedder,
    x_pos_embed: Tensor,
    lang_cond_pos_embed: Tensor,
    img_cond_pos_embed: Tensor,
    blocks: Vec<Block>,
    norm_final: RmsNorm,
    final_fc1: Lin,
    final_fc2: Lin,
}

impl Net {
    /// Asks `src` for every parameter in the official state-dict order and names.
    fn build(cfg: &RunnerConfig, src: &mut dyn ParamSource) -> Result<Net> {
        cfg.model.validate("train model")?;
        let m = &cfg.model;
        if m.output_dim != cfg.state_token_dim {
            return Err(TrainError::Config(
                "action_dim must equal state_token_dim (noisy actions go through the state adaptor)"
                    .into(),
            ));
        }
        let h = m.hidden_size;
        let kind = m.norm;
        let t_embedder = Embedder::new(src, "model.t_embedder", h)?;
        let freq_embedder = Embedder::new(src, "model.freq_embedder", h)?;
        let x_pos_embed = src.param(
            "model.x_pos_embed",
            &[1, m.horizon + 3, h],
            ParamInit::Value(x_pos_embed_init(m)?),
        )?;
        let lang_cond_pos_embed = src.param(
            "model.lang_cond_pos_embed",
            &[1, m.max_lang_cond_len, h],
            ParamInit::Value(cond_pos_embed_init(
                h,
                m.max_lang_cond_len,
                m.lang_pos_embed_config.as_deref(),
            )?),
        )?;
        let img_cond_pos_embed = src.param(
            "model.img_cond_pos_embed",
            &[1, m.img_cond_len, h],
            ParamInit::Value(cond_pos_embed_init(
                h,
                m.img_cond_len,
                m.img_pos_embed_config.as_deref(),
            )?),
        )?;
        let blocks = (0..m.depth)
            .map(|i| Block::new(src, &format!("model.blocks.{i}"), h, m.num_heads, kind))
            .collect::<Result<Vec<_>>>()?;
        let norm_final = norm(src, "model.final_layer.norm_final", h, kind)?;
        let final_fc1 = Lin::new(src, "model.final_layer.ffn_final.fc1", h, h, None)?;
        let final_fc2 = Lin::new(
            src,
            "model.final_layer.ffn_final.fc2",
            h,
            m.output_dim,
            Some(ParamInit::Zeros),
        )?;
        let lang_adaptor =
            Mlp::adaptor(src, "lang_adaptor", cfg.lang_adaptor, cfg.lang_token_dim, h)?;
        let img_adaptor = Mlp::adaptor(src, "img_adaptor", cfg.img_adaptor, cfg.img_token_dim, h)?;
        let state_adaptor = Mlp::adaptor(
            src,
            "state_adaptor",
            cfg.state_adaptor,
            2 * cfg.state_token_dim,
            h,
        )?;
        Ok(Net {
            cfg: cfg.clone(),
            lang_adaptor,
            img_adaptor,
            state_adaptor,
            t_embedder,
            freq_embedder,
            x_pos_embed,
            lang_cond_pos_embed,
            img_cond_pos_embed,
            blocks,
            norm_final,
            final_fc1,
            final_fc2,
        })
    }

    /// `RDT.forward` on the adapted inputs: `x` (B, horizon+1, H), per-item timesteps and
    /// control frequencies, adapted conditions and the language key bias.
    fn rdt_forward(
        &self,
        x: &Tensor,
        freq: &[f32],
        t: &[f32],
        lang_c: &Tensor,
        img_c: &Tensor,
        lang_bias: &Tensor,
    ) -> Result<Tensor> {
        let m = &self.cfg.model;
        let (b, _, h) = x.dims3()?;
        let dev = x.device();
        let t_tok = self.t_embedder.forward(t, dev)?.reshape((b, 1, h))?;
        let f_tok = self.freq_embedder.forward(freq, dev)?.reshape((b, 1, h))?;
        let mut x = Tensor::cat(&[&t_tok, &f_tok, x], 1)?.broadcast_add(&self.x_pos_embed)?;
        let l = lang_c.dim(1)?;
        let lang_c = lang_c.broadcast_add(&self.lang_cond_pos_embed.narrow(1, 0, l)?)?;
        let img_c = img_c.broadcast_add(&self.img_cond_pos_embed)?;
        for (i, blk) in self.blocks.iter().enumerate() {
            x = match CondKind::of_block(i) {
                CondKind::Language => blk.forward(&x, &lang_c, Some(lang_bias))?,
                CondKind::Image => blk.forward(&x, &img_c, None)?,
            };
        }
        let y = self.final_fc2.forward(
            &self
                .final_fc1
                .forward(&self.norm_final.forward_generic(&x)?)?
                .gelu()?,
        )?;
        Ok(y.narrow(1, 3, m.horizon)?)
    }
}

/// One training batch (B items) after the frozen encoders, on the model's device.
#[derive(Debug, Clone)]
pub struct LossBatch {
    /// (B, L, lang_token_dim), right-padded.
    pub lang_tokens: Tensor,
    /// (B, L), 1 = valid token.
    pub lang_mask: Tensor,
    /// (B, img_cond_len, img_token_dim).
    pub img_tokens: Tensor,
    /// (B, 1, state_token_dim).
    pub state_tokens: Tensor,
    /// (B, 1, state_token_dim), 0/1.
    pub action_mask: Tensor,
    /// (B, horizon, action_dim): the x0 target.
    pub action_gt: Tensor,
    /// Control frequency in Hz, per item.
    pub ctrl_freqs: Vec<f32>,
}

/// The random draws of `compute_loss`: noise like `action_gt`, one timestep per item.
#[derive(Debug, Clone)]
pub struct LossNoise {
    pub noise: Tensor,
    pub timesteps: Vec<usize>,
}

/// The loss and the intermediates the golden file traces.
#[derive(Debug)]
pub struct LossOutput {
    /// Scalar MSE.
    pub loss: Tensor,
    pub noisy_action: Tensor,
    /// The state adaptor's output, the RDT `x` argument (B, horizon+1, H).
    pub model_input: Tensor,
    /// The x0 prediction (B, horizon, action_dim).
    pub pred: Tensor,
}

impl Net {
    /// The official `RDTRunner.compute_loss` with its two random draws given.
    fn compute_loss(
        &self,
        schedule: &crate::rdt::scheduler::NoiseSchedule,
        batch: &LossBatch,
        draw: &LossNoise,
    ) -> Result<LossOutput> {
        let m = &self.cfg.model;
        let b = check_batch(batch, &self.cfg)?;
        if draw.noise.dims() != batch.action_gt.dims() || draw.timesteps.len() != b {
            return Err(TrainError::Batch(format!(
                "noise {:?} / {} timesteps for action_gt {:?}",
                draw.noise.dims(),
                draw.timesteps.len(),
                batch.action_gt.dims()
            )));
        }
        let noisy_action = schedule.add_noise(&batch.action_gt, &draw.noise, &draw.timesteps)?;
        let traj = Tensor::cat(&[&batch.state_tokens, &noisy_action], 1)?;
        let mask = batch
            .action_mask
            .broadcast_as((b, m.horizon + 1, self.cfg.state_token_dim))?;
        let traj = Tensor::cat(&[&traj, &mask], 2)?;
        let lang_c = self.lang_adaptor.forward(&batch.lang_tokens)?;
        let img_c = self.img_adaptor.forward(&batch.img_tokens)?;
        let model_input = self.state_adaptor.forward(&traj)?;
        let lang_bias = lang_bias(&batch.lang_mask)?;
        let t: Vec<f32> = draw.timesteps.iter().map(|&t| t as f32).collect();
        let pred = self.rdt_forward(
            &model_input,
            &batch.ctrl_freqs,
            &t,
            &lang_c,
            &img_c,
            &lang_bias,
        )?;
        let loss = (&pred - &batch.action_gt)?.sqr()?.mean_all()?;
        Ok(LossOutput {
            loss,
            noisy_action,
            model_input,
            pred,
        })
    }
}

/// The language key bias of a (B, L) mask: 1 -> 0, 0 -> MASKED_SCORE, as (B, 1, 1, L).
fn lang_bias(mask: &Tensor) -> Result<Tensor> {
    let (b, l) = mask.dims2()?;
    let valid = mask.to_dtype(DType::F32)?.ne(0f32)?.to_dtype(DType::F32)?;
    Ok(((valid - 1.0)? * (-MASKED_SCORE))?.reshape((b, 1, 1, l))?)
}

/// The runner's forward on plain (not trainable) weights, differentiable in its noisy actions:
/// the vector-Jacobian product of real-time chunking's guidance (`crate::rdt::guidance`), which
/// the fused inference layers cannot give. Only the input is tracked, so a backward pass costs
/// the activations' gradients and none of the weights'.
pub struct GradNet {
    net: Net,
}

/// What [`GradNet::x0_vjp`] conditions on, adapted once per chunk.
pub struct GradConditions {
    lang_c: Tensor,
    img_c: Tensor,
    lang_bias: Tensor,
    /// (B, 1, state_token_dim) each.
    state_tokens: Tensor,
    action_mask: Tensor,
    ctrl_freqs: Vec<f32>,
}

impl GradNet {
    /// The network of `cfg` on the weights of `path` (what the service serves), in f32.
    pub fn from_file(cfg: &RunnerConfig, path: &Path, device: &Device) -> Result<GradNet> {
        let weights = TrainModel::from_file(cfg, path, device)?.snapshot()?;
        Ok(GradNet {
            net: Net::build(cfg, &mut PlainSource(&weights))?,
        })
    }

    /// Adapts a batch's conditions: language tokens (B, L, lang_token_dim) with their (B, L)
    /// mask, image tokens (B, img_cond_len, img_token_dim), state and action mask
    /// (B, 1, state_token_dim), control rates.
    pub fn conditions(
        &self,
        lang_tokens: &Tensor,
        lang_mask: &Tensor,
        img_tokens: &Tensor,
        state: &Tensor,
        action_mask: &Tensor,
        ctrl_freqs: Vec<f32>,
    ) -> Result<GradConditions> {
        let f32 = |t: &Tensor| t.to_dtype(DType::F32);
        Ok(GradConditions {
            lang_c: self.net.lang_adaptor.forward(&f32(lang_tokens)?)?,
            img_c: self.net.img_adaptor.forward(&f32(img_tokens)?)?,
            lang_bias: lang_bias(lang_mask)?,
            state_tokens: f32(state)?,
            action_mask: f32(action_mask)?,
            ctrl_freqs,
        })
    }

    /// The x0 prediction at noisy actions `x_t` (B, horizon, action_dim) and training timestep
    /// `t`, and `J^T v` with `J = d x0 / d x_t` and `v = v_of(x0)` (computed from the detached
    /// prediction): one forward and one backward pass.
    pub fn x0_vjp(
        &self,
        c: &GradConditions,
        x_t: &Tensor,
        t: f32,
        v_of: impl Fn(&Tensor) -> candle_core::Result<Tensor>,
    ) -> Result<(Tensor, Tensor)> {
        let m = &self.net.cfg.model;
        let x = Var::from_tensor(&x_t.to_dtype(DType::F32)?.detach())?;
        let b = x.dim(0)?;
        let traj = Tensor::cat(&[&c.state_tokens, x.as_tensor()], 1)?;
        let mask = c
            .action_mask
            .broadcast_as((b, m.horizon + 1, self.net.cfg.state_token_dim))?;
        let traj = Tensor::cat(&[&traj, &mask], 2)?;
        let input = self.net.state_adaptor.forward(&traj)?;
        let t = vec![t; b];
        let pred =
            self.net
                .rdt_forward(&input, &c.ctrl_freqs, &t, &c.lang_c, &c.img_c, &c.lang_bias)?;
        let x0 = pred.detach();
        let v = v_of(&x0)?.detach();
        let grads = (pred * v)?.sum_all()?.backward()?;
        let g = grads
            .get(x.as_tensor())
            .cloned()
            .ok_or_else(|| TrainError::NoGradient("noisy actions".into()))?;
        Ok((x0, g))
    }
}

/// Checks the batch's shapes against the config; returns B.
fn check_batch(batch: &LossBatch, cfg: &RunnerConfig) -> Result<usize> {
    let m = &cfg.model;
    let bad =
        |what: &str, got: &[usize]| TrainError::Batch(format!("{what}: unexpected shape {got:?}"));
    let (b, l, dl) = batch
        .lang_tokens
        .dims3()
        .map_err(|_| bad("lang_tokens", batch.lang_tokens.dims()))?;
    if b == 0 || l == 0 || l > m.max_lang_cond_len || dl != cfg.lang_token_dim {
        return Err(bad("lang_tokens", batch.lang_tokens.dims()));
    }
    let expect: [(&str, &Tensor, Vec<usize>); 5] = [
        ("lang_mask", &batch.lang_mask, vec![b, l]),
        (
            "img_tokens",
            &batch.img_tokens,
            vec![b, m.img_cond_len, cfg.img_token_dim],
        ),
        (
            "state_tokens",
            &batch.state_tokens,
            vec![b, 1, cfg.state_token_dim],
        ),
        (
            "action_mask",
            &batch.action_mask,
            vec![b, 1, cfg.state_token_dim],
        ),
        (
            "action_gt",
            &batch.action_gt,
            vec![b, m.horizon, m.output_dim],
        ),
    ];
    for (what, t, shape) in expect {
        if t.dims() != shape.as_slice() {
            return Err(bad(what, t.dims()));
        }
    }
    if batch.ctrl_freqs.len() != b {
        return Err(TrainError::Batch(format!(
            "{} control frequencies for batch {b}",
            batch.ctrl_freqs.len()
        )));
    }
    // A fully masked language row would make attention NaN (as in the official code).
    let mask = batch.lang_mask.to_dtype(DType::F32)?.to_vec2::<f32>()?;
    if let Some(item) = mask.iter().position(|r| r.iter().all(|&v| v == 0.0)) {
        return Err(TrainError::Batch(format!(
            "language mask of item {item} masks every token"
        )));
    }
    Ok(b)
}

/// The runner's trainable parameters and their differentiable forward.
pub struct TrainModel {
    net: Net,
    varmap: VarMap,
    vars: Vec<(String, Var)>,
    schedule: crate::rdt::scheduler::NoiseSchedule,
    device: Device,
}

impl std::fmt::Debug for TrainModel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TrainModel")
            .field("cfg", &self.net.cfg)
            .field("params", &self.vars.len())
            .finish_non_exhaustive()
    }
}

impl TrainModel {
    /// A random start: the official init, seeded per parameter name.
    pub fn random(cfg: &RunnerConfig, seed: u64, device: &Device) -> Result<TrainModel> {
        let mut src = VarSource {
            device: device.clone(),
            origin: VarOrigin::Random(seed),
            vars: Vec::new(),
        };
        let net = Net::build(cfg, &mut src)?;
        Self::assemble(net, src.vars, cfg, device)
    }

    /// Starts from named tensors (the `RDTRunner` state-dict names), strictly: every missing,
    /// unexpected or mis-shaped tensor is reported at once, as when serving.
    pub fn from_state_dict(
        cfg: &RunnerConfig,
        dict: StateDict,
        device: &Device,
    ) -> Result<TrainModel> {
        let vs = VarStore::from_dict(dict, DType::F32, device);
        let mut src = VarSource {
            device: device.clone(),
            origin: VarOrigin::Dict(&vs),
            vars: Vec::new(),
        };
        let net = Net::build(cfg, &mut src)?;
        let vars = src.vars;
        vs.finish()?;
        Self::assemble(net, vars, cfg, device)
    }

    /// Starts from a weight file: safetensors (ours, fine-tunes) or an official
    /// `pytorch_model.bin` (bf16 values are widened to f32).
    pub fn from_file(cfg: &RunnerConfig, path: &Path, device: &Device) -> Result<TrainModel> {
        Self::from_state_dict(cfg, StateDict::open(path)?, device)
    }

    fn assemble(
        net: Net,
        vars: Vec<(String, Var)>,
        cfg: &RunnerConfig,
        device: &Device,
    ) -> Result<TrainModel> {
        let varmap = VarMap::new();
        {
            let mut data = varmap.data().lock().map_err(|_| TrainError::Poisoned)?;
            for (n, v) in &vars {
                data.insert(n.clone(), v.clone());
            }
        }
        Ok(TrainModel {
            net,
            varmap,
            vars,
            schedule: crate::rdt::scheduler::NoiseSchedule::squaredcos_cap_v2(
                cfg.scheduler.num_train_timesteps,
            )?,
            device: device.clone(),
        })
    }

    /// The configuration.
    pub fn config(&self) -> &RunnerConfig {
        &self.net.cfg
    }

    /// The device the parameters live on.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// Every parameter with its official name, in state-dict order.
    pub fn vars(&self) -> &[(String, Var)] {
        &self.vars
    }

    /// The parameters as a candle [`VarMap`] (what [`VarMap::save`] writes).
    pub fn varmap(&self) -> &VarMap {
        &self.varmap
    }

    /// The DDPM training schedule (`squaredcos_cap_v2`).
    pub fn schedule(&self) -> &crate::rdt::scheduler::NoiseSchedule {
        &self.schedule
    }

    /// Writes the parameters as safetensors under their official names.
    pub fn save(&self, path: &Path) -> Result<()> {
        self.varmap.save(path).map_err(|source| TrainError::Write {
            path: path.display().to_string(),
            source,
        })
    }

    /// Detached copies of the current values (not variables: no graph is built on them).
    pub fn snapshot(&self) -> Result<HashMap<String, Tensor>> {
        self.vars
            .iter()
            .map(|(n, v)| Ok((n.clone(), v.as_tensor().detach().copy()?)))
            .collect()
    }

    /// Overwrites every parameter with the tensor of the same name (a checkpoint's weights).
    pub fn set_values(&self, values: &HashMap<String, Tensor>) -> Result<()> {
        for (n, v) in &self.vars {
            let t = values
                .get(n)
                .ok_or_else(|| TrainError::MissingParam(n.clone()))?;
            if t.dims() != v.dims() {
                return Err(TrainError::ParamShape {
                    name: n.clone(),
                    expected: v.dims().to_vec(),
                    got: t.dims().to_vec(),
                });
            }
            v.set(&t.to_dtype(DType::F32)?.to_device(&self.device)?)?;
        }
        Ok(())
    }

    /// `compute_loss` on the trainable parameters: call `backward()` on the loss.
    pub fn compute_loss(&self, batch: &LossBatch, draw: &LossNoise) -> Result<LossOutput> {
        self.net.compute_loss(&self.schedule, batch, draw)
    }

    /// `compute_loss` on other weights of this model's shape (e.g. the EMA), without a graph.
    pub fn eval_loss(
        &self,
        weights: &HashMap<String, Tensor>,
        batch: &LossBatch,
        draw: &LossNoise,
    ) -> Result<f32> {
        let net = Net::build(&self.net.cfg, &mut PlainSource(weights))?;
        let out = net.compute_loss(&self.schedule, batch, draw)?;
        Ok(out.loss.to_scalar::<f32>()?)
    }
}
