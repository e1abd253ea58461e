//! `RDT`, the diffusion transformer (`models/rdt/model.py`).
//!
//! Tokens are `[timestep, ctrl_freq, state, a_0 .. a_{horizon-1}]` plus `x_pos_embed`. Block i
//! cross-attends to the language condition when i is even (with its padding mask) and to the
//! image condition when i is odd (Alternating Condition Injection). The condition side is split
//! off into [`PreparedConditions`] so the sampler computes it once per chunk.

use candle_core::{DType, Tensor};

use super::attention::CondKv;
use super::block::{FinalLayer, RdtBlock};
use super::config::RdtConfig;
use super::embedding::{cond_pos_embed_init, x_pos_embed_init, TimestepEmbedder};
use super::error::{check_dims, InputError, Result};
use super::trace::{record, Trace};
use crate::kernels::GemmPlan;
use crate::weights::{Init, VarPath};

/// What block `i` cross-attends to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CondKind {
    Language,
    Image,
}

impl CondKind {
    /// Even blocks: language; odd blocks: images.
    pub fn of_block(i: usize) -> CondKind {
        if i.is_multiple_of(2) {
            CondKind::Language
        } else {
            CondKind::Image
        }
    }
}

/// Condition K/V for every block, reused across denoising steps.
#[derive(Debug, Clone)]
pub struct PreparedConditions {
    per_block: Vec<CondKv>,
}

impl PreparedConditions {
    /// Interleaves language K/V (one per even block) and image K/V (one per odd block).
    pub fn interleave(lang: Vec<CondKv>, img: Vec<CondKv>) -> PreparedConditions {
        let mut lang = lang.into_iter();
        let mut img = img.into_iter();
        let mut per_block = Vec::new();
        for i in 0.. {
            let next = match CondKind::of_block(i) {
                CondKind::Language => lang.next(),
                CondKind::Image => img.next(),
            };
            match next {
                Some(kv) => per_block.push(kv),
                None => break,
            }
        }
        PreparedConditions { per_block }
    }

    /// Number of blocks covered.
    pub fn len(&self) -> usize {
        self.per_block.len()
    }

    /// Whether no block is covered.
    pub fn is_empty(&self) -> bool {
        self.per_block.is_empty()
    }

    /// Batch size of the prepared conditions.
    pub fn batch(&self) -> Option<usize> {
        self.per_block.first().map(CondKv::batch)
    }
}

/// The RDT transformer.
#[derive(Debug, Clone)]
pub struct Rdt {
    cfg: RdtConfig,
    t_embedder: TimestepEmbedder,
    freq_embedder: TimestepEmbedder,
    x_pos_embed: Tensor,
    lang_cond_pos_embed: Tensor,
    img_cond_pos_embed: Tensor,
    blocks: Vec<RdtBlock>,
    final_layer: FinalLayer,
}

impl Rdt {
    /// Builds the transformer from the tensors under `vp` (the `RDT` state-dict names).
    pub fn new(vp: &VarPath, cfg: &RdtConfig, plan: impl Into<GemmPlan>) -> Result<Rdt> {
        let plan = plan.into();
        let gemm = plan.step;
        cfg.validate("model")?;
        let h = cfg.hidden_size;
        let x_pos = [1, cfg.horizon + 3, h];
        let lang_pos = [1, cfg.max_lang_cond_len, h];
        let img_pos = [1, cfg.img_cond_len, h];
        Ok(Rdt {
            cfg: cfg.clone(),
            t_embedder: TimestepEmbedder::new(&vp.pp("t_embedder"), h, gemm)?,
            freq_embedder: TimestepEmbedder::new(&vp.pp("freq_embedder"), h, gemm)?,
            x_pos_embed: vp.get("x_pos_embed", &x_pos, Init::Value(x_pos_embed_init(cfg)?))?,
            lang_cond_pos_embed: vp.get(
                "lang_cond_pos_embed",
                &lang_pos,
                Init::Value(cond_pos_embed_init(
                    h,
                    cfg.max_lang_cond_len,
                    cfg.lang_pos_embed_config.as_deref(),
                )?),
            )?,
            img_cond_pos_embed: vp.get(
                "img_cond_pos_embed",
                &img_pos,
                Init::Value(cond_pos_embed_init(
                    h,
                    cfg.img_cond_len,
                    cfg.img_pos_embed_config.as_deref(),
                )?),
            )?,
            blocks: (0..cfg.depth)
                .map(|i| {
                    // Image blocks' K/V only ever project the image tokens.
                    let kv_gemm = match CondKind::of_block(i) {
                        CondKind::Language => plan.step,
                        CondKind::Image => plan.bulk,
                    };
                    RdtBlock::new(&vp.pp(format!("blocks.{i}")), cfg, gemm, kv_gemm)
                })
                .collect::<Result<_>>()?,
            final_layer: FinalLayer::new(&vp.pp("final_layer"), cfg, gemm)?,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &RdtConfig {
        &self.cfg
    }

    /// The blocks, in order.
    pub fn blocks(&self) -> &[RdtBlock] {
        &self.blocks
    }

    /// The learned image position table (1, img_cond_len, H).
    pub fn img_pos_embed(&self) -> &Tensor {
        &self.img_cond_pos_embed
    }

    /// Language K/V for every even block from adapted language tokens (B, L, H), L <= max_lang_cond_len.
    pub fn lang_kv(&self, lang_c: &Tensor, mask: Option<&Tensor>) -> Result<Vec<CondKv>> {
        let (b, l, _) = self.check_cond(lang_c, "language condition")?;
        if l > self.cfg.max_lang_cond_len || l == 0 {
            return Err(InputError::TokenCount {
                what: "language condition (at most max_lang_cond_len)",
                expected: self.cfg.max_lang_cond_len,
                got: l,
            }
            .into());
        }
        if let Some(m) = mask {
            check_dims(m, "language mask", &[Some(b), Some(l)])?;
        }
        let c = lang_c.broadcast_add(&self.lang_cond_pos_embed.narrow(1, 0, l)?)?;
        self.blocks_of(CondKind::Language)
            .map(|blk| blk.cross_attn().cond_kv(&c, mask))
            .collect()
    }

    /// Image K/V for every odd block from adapted image tokens (B, img_cond_len, H).
    pub fn img_kv(&self, img_c: &Tensor) -> Result<Vec<CondKv>> {
        let (_, l, _) = self.check_cond(img_c, "image condition")?;
        if l != self.cfg.img_cond_len {
            return Err(InputError::TokenCount {
                what: "image condition",
                expected: self.cfg.img_cond_len,
                got: l,
            }
            .into());
        }
        let c = img_c.broadcast_add(&self.img_cond_pos_embed)?;
        self.blocks_of(CondKind::Image)
            .map(|blk| blk.cross_attn().cond_kv(&c, None))
            .collect()
    }

    /// The blocks that attend to `kind`, in order.
    pub fn blocks_of(&self, kind: CondKind) -> impl Iterator<Item = &RdtBlock> {
        self.blocks
            .iter()
            .enumerate()
            .filter(move |(i, _)| CondKind::of_block(*i) == kind)
            .map(|(_, b)| b)
    }

    fn check_cond(&self, c: &Tensor, what: &'static str) -> Result<(usize, usize, usize)> {
        let d = check_dims(c, what, &[None, None, Some(self.cfg.hidden_size)])?;
        Ok((d[0], d[1], d[2]))
    }

    /// Prepares both conditions (what the official forward does with `lang_c` and `img_c`).
    pub fn prepare(
        &self,
        lang_c: &Tensor,
        lang_mask: Option<&Tensor>,
        img_c: &Tensor,
    ) -> Result<PreparedConditions> {
        let lb = lang_c.dims().first().copied();
        let ib = img_c.dims().first().copied();
        if let (Some(lb), Some(ib)) = (lb, ib) {
            if lb != ib {
                return Err(InputError::BatchMismatch {
                    what: "image condition",
                    expected: lb,
                    got: ib,
                }
                .into());
            }
        }
        Ok(PreparedConditions::interleave(
            self.lang_kv(lang_c, lang_mask)?,
            self.img_kv(img_c)?,
        ))
    }

    /// One denoising forward with prepared conditions.
    ///
    /// `x`: (B, horizon + 1, H), the state token then the action tokens, already adapted.
    /// `freq`: (B,) control frequencies. `t`: (1,) or (B,) diffusion timesteps.
    /// Returns the action-token outputs (B, horizon, output_dim).
    pub fn forward_prepared(
        &self,
        x: &Tensor,
        freq: &Tensor,
        t: &Tensor,
        cond: &PreparedConditions,
        mut trace: Option<&mut Trace>,
    ) -> Result<Tensor> {
        let h = self.cfg.hidden_size;
        let d = check_dims(
            x,
            "x (state + action tokens)",
            &[None, Some(self.cfg.horizon + 1), Some(h)],
        )?;
        let b = d[0];
        check_dims(freq, "control frequencies", &[Some(b)])?;
        let tn = check_dims(t, "timesteps", &[None])?[0];
        if tn != 1 && tn != b {
            return Err(InputError::BatchMismatch {
                what: "timesteps (1 or B)",
                expected: b,
                got: tn,
            }
            .into());
        }
        if cond.len() != self.blocks.len() || cond.batch() != Some(b) {
            return Err(InputError::BatchMismatch {
                what: "prepared conditions",
                expected: b,
                got: cond.batch().unwrap_or(0),
            }
            .into());
        }
        let t_emb = self.t_embedder.forward(t)?;
        record(&mut trace, || "t_embedder".into(), &t_emb);
        let f_emb = self.freq_embedder.forward(freq)?;
        record(&mut trace, || "freq_embedder".into(), &f_emb);
        let t_tok = t_emb.unsqueeze(1)?.broadcast_as((b, 1, h))?;
        let f_tok = f_emb.unsqueeze(1)?;
        let x = x.to_dtype(self.x_pos_embed.dtype())?;
        let mut x = Tensor::cat(&[&t_tok, &f_tok, &x], 1)?.broadcast_add(&self.x_pos_embed)?;
        for (i, (blk, kv)) in self.blocks.iter().zip(&cond.per_block).enumerate() {
            x = blk.forward(&x, kv)?;
            record(&mut trace, || format!("block{i}"), &x);
        }
        let out = self.final_layer.forward(&x)?;
        record(&mut trace, || "final_layer".into(), &out);
        Ok(out.narrow(1, 2 + 1, self.cfg.horizon)?.contiguous()?)
    }

    /// The official `RDT.forward(x, freq, t, lang_c, img_c, lang_mask)`.
    #[allow(clippy::too_many_arguments)]
    pub fn forward(
        &self,
        x: &Tensor,
        freq: &Tensor,
        t: &Tensor,
        lang_c: &Tensor,
        img_c: &Tensor,
        lang_mask: Option<&Tensor>,
        trace: Option<&mut Trace>,
    ) -> Result<Tensor> {
        let cond = self.prepare(lang_c, lang_mask, img_c)?;
        self.forward_prepared(x, freq, t, &cond, trace)
    }

    /// The dtype of the weights.
    pub fn dtype(&self) -> DType {
        self.x_pos_embed.dtype()
    }
}
