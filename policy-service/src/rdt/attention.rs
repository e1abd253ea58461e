//! Self-attention (timm `Attention` with per-head QK-norm) and RDT's `CrossAttention`.
//!
//! The cross-attention keys and values depend only on the condition (language or image tokens),
//! which is the same at every denoising step, so they are computed once per chunk into a
//! [`CondKv`] and reused by all steps.

use candle_core::{DType, Tensor};

use super::config::RdtConfig;
use super::error::Result;
use super::linear::{Gemm, Linear};
use super::norm::RmsNorm;
use super::weights::VarPath;

/// softmax(q k^T * scale + bias) v over (B, heads, N, hd) tensors.
fn attend(q: &Tensor, k: &Tensor, v: &Tensor, bias: Option<&Tensor>, scale: f64) -> Result<Tensor> {
    let q = (q * scale)?;
    let att = q.matmul(&k.t()?)?;
    let att = match bias {
        Some(b) => att.broadcast_add(b)?,
        None => att,
    };
    let att = candle_nn::ops::softmax_last_dim(&att)?;
    Ok(att.matmul(v)?)
}

/// (B, N, heads*hd) -> (B, heads, N, hd), contiguous.
fn split_heads(x: &Tensor, heads: usize) -> Result<Tensor> {
    let (b, n, c) = x.dims3()?;
    Ok(x.reshape((b, n, heads, c / heads))?.transpose(1, 2)?.contiguous()?)
}

/// (B, heads, N, hd) -> (B, N, heads*hd).
fn merge_heads(x: &Tensor) -> Result<Tensor> {
    let (b, h, n, d) = x.dims4()?;
    Ok(x.transpose(1, 2)?.reshape((b, n, h * d))?)
}

/// timm 1.0.3 `Attention(dim, heads, qkv_bias=True, qk_norm=True, norm_layer=RmsNorm)`.
#[derive(Debug, Clone)]
pub struct SelfAttention {
    qkv: Linear,
    q_norm: RmsNorm,
    k_norm: RmsNorm,
    proj: Linear,
    heads: usize,
}

impl SelfAttention {
    /// Loads `qkv`, `q_norm`, `k_norm`, `proj` under `vp`.
    pub fn new(vp: &VarPath, cfg: &RdtConfig, gemm: Gemm) -> Result<SelfAttention> {
        let h = cfg.hidden_size;
        let hd = cfg.head_dim();
        Ok(SelfAttention {
            qkv: Linear::new(&vp.pp("qkv"), h, 3 * h, true, gemm)?,
            q_norm: RmsNorm::new(&vp.pp("q_norm"), hd, cfg.norm)?,
            k_norm: RmsNorm::new(&vp.pp("k_norm"), hd, cfg.norm)?,
            proj: Linear::new(&vp.pp("proj"), h, h, true, gemm)?,
            heads: cfg.num_heads,
        })
    }

    /// Unmasked attention over the tokens of `x` (B, N, H).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (b, n, c) = x.dims3()?;
        let hd = c / self.heads;
        // qkv(x).reshape(B, N, 3, heads, hd).permute(2, 0, 3, 1, 4)
        let qkv = self
            .qkv
            .forward(x)?
            .reshape((b, n, 3, self.heads, hd))?
            .permute((2, 0, 3, 1, 4))?;
        let q = self.q_norm.forward(&qkv.get(0)?.contiguous()?)?;
        let k = self.k_norm.forward(&qkv.get(1)?.contiguous()?)?;
        let v = qkv.get(2)?.contiguous()?;
        let y = attend(&q, &k, &v, None, (hd as f64).powf(-0.5))?;
        self.proj.forward(&merge_heads(&y)?)
    }
}

/// Keys, values and key mask of one condition sequence, ready for every denoising step.
#[derive(Debug, Clone)]
pub struct CondKv {
    /// (B, heads, L, hd), after `k_norm`.
    pub k: Tensor,
    /// (B, heads, L, hd).
    pub v: Tensor,
    /// (B, 1, 1, L): 0 for valid keys, -inf for padding; `None` attends to all keys.
    pub bias: Option<Tensor>,
}

impl CondKv {
    /// Number of condition tokens.
    pub fn len(&self) -> usize {
        self.k.dims()[2]
    }

    /// Whether there are no condition tokens.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Additive attention bias from a (B, L) mask (non-zero = attend).
pub fn mask_bias(mask: &Tensor, dtype: DType) -> Result<Tensor> {
    let (b, l) = mask.dims2()?;
    let m = mask.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
    let bias: Vec<f32> = m
        .iter()
        .map(|&v| if v != 0.0 { 0.0 } else { f32::NEG_INFINITY })
        .collect();
    Ok(Tensor::from_vec(bias, (b, 1, 1, l), mask.device())?.to_dtype(dtype)?)
}

/// RDT's `CrossAttention(dim, heads, qkv_bias=True, qk_norm=True, norm_layer=RmsNorm)`.
#[derive(Debug, Clone)]
pub struct CrossAttention {
    q: Linear,
    kv: Linear,
    q_norm: RmsNorm,
    k_norm: RmsNorm,
    proj: Linear,
    heads: usize,
}

impl CrossAttention {
    /// Loads `q`, `kv`, `q_norm`, `k_norm`, `proj` under `vp`.
    pub fn new(vp: &VarPath, cfg: &RdtConfig, gemm: Gemm) -> Result<CrossAttention> {
        let h = cfg.hidden_size;
        let hd = cfg.head_dim();
        Ok(CrossAttention {
            q: Linear::new(&vp.pp("q"), h, h, true, gemm)?,
            kv: Linear::new(&vp.pp("kv"), h, 2 * h, true, gemm)?,
            q_norm: RmsNorm::new(&vp.pp("q_norm"), hd, cfg.norm)?,
            k_norm: RmsNorm::new(&vp.pp("k_norm"), hd, cfg.norm)?,
            proj: Linear::new(&vp.pp("proj"), h, h, true, gemm)?,
            heads: cfg.num_heads,
        })
    }

    /// The `kv` projection (H -> 2H, output `[k | v]`), for callers that cache parts of it.
    pub fn kv_linear(&self) -> &Linear {
        &self.kv
    }

    /// K/V of condition tokens `c` (B, L, H) with an optional (B, L) mask.
    pub fn cond_kv(&self, c: &Tensor, mask: Option<&Tensor>) -> Result<CondKv> {
        let projected = self.kv.forward(c)?;
        let bias = mask.map(|m| mask_bias(m, c.dtype())).transpose()?;
        self.cond_kv_from_projected(&projected, bias)
    }

    /// Finishes K/V from an already projected `kv(c)` of shape (B, L, 2H): splits `[k | v]` into
    /// heads and applies `k_norm`.
    pub fn cond_kv_from_projected(&self, projected: &Tensor, bias: Option<Tensor>) -> Result<CondKv> {
        let (_, _, c2) = projected.dims3()?;
        let h = c2 / 2;
        let k = split_heads(&projected.narrow(2, 0, h)?, self.heads)?;
        let v = split_heads(&projected.narrow(2, h, h)?, self.heads)?;
        Ok(CondKv {
            k: self.k_norm.forward(&k)?,
            v,
            bias,
        })
    }

    /// Attends from `x` (B, N, H) to the prepared condition.
    pub fn forward(&self, x: &Tensor, cond: &CondKv) -> Result<Tensor> {
        let q = split_heads(&self.q.forward(x)?, self.heads)?;
        let q = self.q_norm.forward(&q)?;
        let hd = q.dims()[3];
        let y = attend(&q, &cond.k, &cond.v, cond.bias.as_ref(), (hd as f64).powf(-0.5))?;
        self.proj.forward(&merge_heads(&y)?)
    }
}
