//! The RDT block (pre-norm self-attention, cross-attention, FFN; plain residuals, no adaLN) and
//! the final layer.

use candle_core::Tensor;

use super::attention::{CondKv, CrossAttention, SelfAttention};
use super::config::RdtConfig;
use super::error::Result;
use super::linear::Linear;
use super::norm::RmsNorm;
use crate::kernels::{Act, Gemm};
use crate::weights::VarPath;

/// timm `Mlp`: fc1 -> GELU(tanh) -> fc2. RDT uses hidden = in (ratio 1, not 4).
#[derive(Debug, Clone)]
pub struct Mlp {
    fc1: Linear,
    fc2: Linear,
}

impl Mlp {
    /// Loads `fc1` (in -> hidden) and `fc2` (hidden -> out) under `vp`.
    pub fn new(vp: &VarPath, dims: (usize, usize, usize), gemm: Gemm) -> Result<Mlp> {
        let (i, h, o) = dims;
        Ok(Mlp {
            fc1: Linear::new(&vp.pp("fc1"), i, h, true, gemm)?,
            fc2: Linear::new(&vp.pp("fc2"), h, o, true, gemm)?,
        })
    }

    /// fc2(gelu_tanh(fc1(x))), plus `residual` if given.
    pub fn forward(&self, x: &Tensor, residual: Option<&Tensor>) -> Result<Tensor> {
        let h = self.fc1.forward_fused(x, Act::Gelu, None)?;
        self.fc2.forward_fused(&h, Act::Identity, residual)
    }
}

/// `RDTBlock`.
#[derive(Debug, Clone)]
pub struct RdtBlock {
    norm1: RmsNorm,
    attn: SelfAttention,
    norm2: RmsNorm,
    cross_attn: CrossAttention,
    norm3: RmsNorm,
    ffn: Mlp,
}

impl RdtBlock {
    /// Loads block `vp` (`blocks.{i}`).
    /// `kv_gemm` runs the cross-attention K/V projection, `gemm` everything else.
    pub fn new(vp: &VarPath, cfg: &RdtConfig, gemm: Gemm, kv_gemm: Gemm) -> Result<RdtBlock> {
        let h = cfg.hidden_size;
        Ok(RdtBlock {
            norm1: RmsNorm::new(&vp.pp("norm1"), h, cfg.norm)?,
            attn: SelfAttention::new(&vp.pp("attn"), cfg, gemm)?,
            norm2: RmsNorm::new(&vp.pp("norm2"), h, cfg.norm)?,
            cross_attn: CrossAttention::new(&vp.pp("cross_attn"), cfg, gemm, kv_gemm)?,
            norm3: RmsNorm::new(&vp.pp("norm3"), h, cfg.norm)?,
            ffn: Mlp::new(&vp.pp("ffn"), (h, h, h), gemm)?,
        })
    }

    /// The block's cross-attention (to prepare its condition K/V).
    pub fn cross_attn(&self) -> &CrossAttention {
        &self.cross_attn
    }

    /// x + attn(norm1 x), then + cross_attn(norm2 x, c), then + ffn(norm3 x).
    pub fn forward(&self, x: &Tensor, cond: &CondKv) -> Result<Tensor> {
        let x = self.attn.forward(&self.norm1.forward(x)?, Some(x))?;
        let x = self
            .cross_attn
            .forward(&self.norm2.forward(&x)?, cond, Some(&x))?;
        self.ffn.forward(&self.norm3.forward(&x)?, Some(&x))
    }
}

/// `FinalLayer`: RmsNorm, then Mlp(H -> H -> output_dim). No conditioning.
#[derive(Debug, Clone)]
pub struct FinalLayer {
    norm_final: RmsNorm,
    ffn_final: Mlp,
}

impl FinalLayer {
    /// Loads `final_layer` under `vp`.
    pub fn new(vp: &VarPath, cfg: &RdtConfig, gemm: Gemm) -> Result<FinalLayer> {
        let h = cfg.hidden_size;
        Ok(FinalLayer {
            norm_final: RmsNorm::new(&vp.pp("norm_final"), h, cfg.norm)?,
            ffn_final: Mlp::new(&vp.pp("ffn_final"), (h, h, cfg.output_dim), gemm)?,
        })
    }

    /// ffn_final(norm_final(x)).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.ffn_final.forward(&self.norm_final.forward(x)?, None)
    }
}
