//! Self-attention (timm `Attention` with per-head QK-norm) and RDT's `CrossAttention`.
//!
//! The cross-attention keys and values depend only on the condition (language or image tokens),
//! which is the same at every denoising step, so they are computed once per chunk into a
//! [`CondKv`] and reused by all steps.

use std::sync::Arc;

use candle_core::{DType, Tensor};

use super::config::RdtConfig;
use super::error::{InputError, Result};
use super::linear::Linear;
use super::norm::RmsNorm;
use crate::kernels::cpu::{self, Heads, PackedKv, Segment};
use crate::kernels::{Act, Gemm};
use crate::weights::VarPath;

/// softmax(q k^T * scale + bias) v over (B, heads, N, hd) tensors, with candle ops. Half-precision
/// inputs are computed in f32 and cast back, as torch's SDPA accumulates in float.
fn attend_generic(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    bias: Option<&Tensor>,
    scale: f64,
) -> Result<Tensor> {
    let dtype = q.dtype();
    let up = |t: &Tensor| -> Result<Tensor> {
        Ok(if matches!(dtype, DType::BF16 | DType::F16) {
            t.to_dtype(DType::F32)?
        } else {
            t.clone()
        })
    };
    let (q, k, v) = (up(q)?, up(k)?, up(v)?);
    let att = (q.matmul(&k.t()?)? * scale)?;
    let att = match bias {
        Some(b) => {
            let (bsz, l) = b.dims2()?;
            att.broadcast_add(&b.reshape((bsz, 1, 1, l))?.to_dtype(att.dtype())?)?
        }
        None => att,
    };
    let att = candle_nn::ops::softmax_last_dim(&att)?;
    Ok(att.matmul(&v)?.to_dtype(dtype)?)
}

/// Columns `[col, col + heads*hd)` of (B, T, W) as (B, heads, T, hd), contiguous.
fn heads_generic(x: &Tensor, col: usize, heads: usize, hd: usize) -> Result<Tensor> {
    let (b, t, _) = x.dims3()?;
    Ok(x.narrow(2, col, heads * hd)?
        .reshape((b, t, heads, hd))?
        .transpose(1, 2)?
        .contiguous()?)
}

/// (B, heads, N, hd) -> (B, N, heads*hd).
fn merge_heads(x: &Tensor) -> Result<Tensor> {
    let (b, h, n, d) = x.dims4()?;
    Ok(x.transpose(1, 2)?.reshape((b, n, h * d))?)
}

/// Per-head norm of columns `[col, col + width)` of (B, T, W), other columns unchanged.
fn head_norm_generic(
    x: &Tensor,
    col: usize,
    width: usize,
    hd: usize,
    norm: &RmsNorm,
) -> Result<Tensor> {
    let (b, t, w) = x.dims3()?;
    let part = x.narrow(2, col, width)?.reshape((b, t, width / hd, hd))?;
    let normed = norm.forward_generic(&part)?.reshape((b, t, width))?;
    let mut pieces = Vec::new();
    if col > 0 {
        pieces.push(x.narrow(2, 0, col)?);
    }
    pieces.push(normed);
    if col + width < w {
        pieces.push(x.narrow(2, col + width, w - col - width)?);
    }
    Ok(Tensor::cat(&pieces, 2)?)
}

fn scale(hd: usize) -> f64 {
    (hd as f64).powf(-0.5)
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

    /// Unmasked attention over the tokens of `x` (B, N, H), plus `residual` if given.
    pub fn forward(&self, x: &Tensor, residual: Option<&Tensor>) -> Result<Tensor> {
        let (b, n, c) = x.dims3()?;
        let (heads, hd) = (self.heads, c / self.heads);
        // qkv(x) is [q | k | v], each head-major: reshape(B, N, 3, heads, hd).
        let qkv = self.qkv.forward(x)?;
        let ts = [&qkv, self.q_norm.weight(), self.k_norm.weight()];
        let fast = cpu::with_f32(&ts, |s| {
            let segs = [
                Segment {
                    start: 0,
                    end: c,
                    chunk: hd,
                    weight: s[1],
                },
                Segment {
                    start: c,
                    end: 2 * c,
                    chunk: hd,
                    weight: s[2],
                },
            ];
            let normed = cpu::norm_segments(s[0], 3 * c, &segs, self.q_norm.kernel_form(), None);
            let at = |col| Heads {
                data: &normed,
                row_stride: 3 * c,
                col,
            };
            cpu::attention(
                at(0),
                at(c),
                at(2 * c),
                b,
                n,
                n,
                heads,
                hd,
                None,
                scale(hd) as f32,
            )
        });
        let y = match fast {
            Some(y) => Tensor::from_vec(y, (b, n, c), x.device())?,
            None => {
                let q = self
                    .q_norm
                    .forward_generic(&heads_generic(&qkv, 0, heads, hd)?)?;
                let k = self
                    .k_norm
                    .forward_generic(&heads_generic(&qkv, c, heads, hd)?)?;
                let v = heads_generic(&qkv, 2 * c, heads, hd)?;
                merge_heads(&attend_generic(&q, &k, &v, None, scale(hd))?)?
            }
        };
        self.proj.forward_fused(&y, Act::Identity, residual)
    }
}

#[derive(Debug, Clone)]
enum KvRepr {
    /// (B, L, 2H): `k_norm`-ed keys in columns [0, H), values in [H, 2H) (the `kv` layout).
    Tensor(Tensor),
    /// The same, packed per batch item and head for the CPU kernels.
    Packed(Arc<PackedKv>),
}

/// Keys, values and key mask of one condition sequence, ready for every denoising step.
#[derive(Debug, Clone)]
pub struct CondKv {
    repr: KvRepr,
    batch: usize,
    len: usize,
    /// (B, L) f32 additive key bias: 0 for valid keys, -inf for padding.
    bias: Option<Tensor>,
}

impl CondKv {
    /// Number of condition tokens.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Whether there are no condition tokens.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Batch size.
    pub fn batch(&self) -> usize {
        self.batch
    }

    /// The (B, L) additive key bias, if the condition is masked.
    pub fn bias(&self) -> Option<&Tensor> {
        self.bias.as_ref()
    }
}

/// Additive attention bias (B, L) from a (B, L) mask (non-zero = attend).
pub fn mask_bias(mask: &Tensor) -> Result<Tensor> {
    let (b, l) = mask.dims2()?;
    let m = mask.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
    let bias: Vec<f32> = m
        .iter()
        .map(|&v| if v != 0.0 { 0.0 } else { f32::NEG_INFINITY })
        .collect();
    Ok(Tensor::from_vec(bias, (b, l), mask.device())?)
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
    /// Loads `q`, `kv`, `q_norm`, `k_norm`, `proj` under `vp`; `kv_gemm` runs `kv`.
    pub fn new(vp: &VarPath, cfg: &RdtConfig, gemm: Gemm, kv_gemm: Gemm) -> Result<CrossAttention> {
        let h = cfg.hidden_size;
        let hd = cfg.head_dim();
        Ok(CrossAttention {
            q: Linear::new(&vp.pp("q"), h, h, true, gemm)?,
            kv: Linear::new(&vp.pp("kv"), h, 2 * h, true, kv_gemm)?,
            q_norm: RmsNorm::new(&vp.pp("q_norm"), hd, cfg.norm)?,
            k_norm: RmsNorm::new(&vp.pp("k_norm"), hd, cfg.norm)?,
            proj: Linear::new(&vp.pp("proj"), h, h, true, gemm)?,
            heads: cfg.num_heads,
        })
    }

    /// The query rows `q` (width `c`) RMS-normed per head of `hd` with the norm's `weight`, as
    /// both fused cross-attention paths take it.
    fn normed_q(&self, q: &[f32], weight: &[f32], c: usize, hd: usize) -> Vec<f32> {
        let seg = [Segment {
            start: 0,
            end: c,
            chunk: hd,
            weight,
        }];
        cpu::norm_segments(q, c, &seg, self.q_norm.kernel_form(), None)
    }

    /// The `kv` projection (H -> 2H, output `[k | v]`), for callers that cache parts of it.
    pub fn kv_linear(&self) -> &Linear {
        &self.kv
    }

    /// K/V of condition tokens `c` (B, L, H) with an optional (B, L) mask.
    pub fn cond_kv(&self, c: &Tensor, mask: Option<&Tensor>) -> Result<CondKv> {
        let bias = mask.map(mask_bias).transpose()?;
        let (b, l, h) = c.dims3()?;
        let (heads, hd) = (self.heads, h / self.heads);
        if cpu::attention_available() {
            // Project into a reused buffer and pack from it: no (B, L, 2H) tensor is allocated.
            let packed = self
                .kv
                .forward_scratch(c, |projected| {
                    cpu::with_f32(&[self.k_norm.weight()], |w| {
                        PackedKv::pack_normed(
                            projected,
                            None,
                            b,
                            l,
                            heads,
                            hd,
                            w[0],
                            self.k_norm.kernel_form(),
                        )
                    })
                })?
                .flatten();
            if let Some(p) = packed {
                return Ok(CondKv {
                    repr: KvRepr::Packed(Arc::new(p)),
                    batch: b,
                    len: l,
                    bias,
                });
            }
        }
        let projected = self.kv.forward(c)?;
        self.cond_kv_from_projected(&projected, None, bias)
    }

    /// Finishes K/V from a projected `kv(c)` (B, L, 2H), adding `add` (L, 2H) to every batch item
    /// first if given (the per-slot positional part of cached frames), then `k_norm` per head.
    pub fn cond_kv_from_projected(
        &self,
        projected: &Tensor,
        add: Option<&Tensor>,
        bias: Option<Tensor>,
    ) -> Result<CondKv> {
        let (b, l, c2) = projected.dims3()?;
        let h = c2 / 2;
        let (heads, hd) = (self.heads, h / self.heads);
        if let Some(a) = add {
            if a.dims() != [l, c2] {
                return Err(candle_core::Error::ShapeMismatchBinaryOp {
                    lhs: projected.shape().clone(),
                    rhs: a.shape().clone(),
                    op: "cond_kv add",
                }
                .into());
            }
        }
        let projected = projected.contiguous()?;
        let add_c = add.map(Tensor::contiguous).transpose()?;
        let mut ts = vec![&projected, self.k_norm.weight()];
        ts.extend(add_c.as_ref());
        let fast = cpu::attention_available()
            .then(|| {
                cpu::with_f32(&ts, |s| {
                    let add = add_c.as_ref().map(|_| s[2]);
                    PackedKv::pack_normed(
                        s[0],
                        add,
                        b,
                        l,
                        heads,
                        hd,
                        s[1],
                        self.k_norm.kernel_form(),
                    )
                })
            })
            .flatten();
        let repr = match fast {
            Some(p) => KvRepr::Packed(Arc::new(p)),
            None => {
                let p = match &add_c {
                    Some(a) => projected.broadcast_add(a)?,
                    None => projected,
                };
                KvRepr::Tensor(head_norm_generic(&p, 0, h, hd, &self.k_norm)?)
            }
        };
        Ok(CondKv {
            repr,
            batch: b,
            len: l,
            bias,
        })
    }

    /// K/V from projected parts: for every batch item, (rows, 2H) blocks that concatenate to its
    /// L tokens (the cached projections of each frame slot), plus `add` (L, 2H). On the CPU the
    /// rows are read where they are; elsewhere they are concatenated first.
    pub fn cond_kv_from_parts(
        &self,
        parts: &[Vec<Tensor>],
        add: Option<&Tensor>,
    ) -> Result<CondKv> {
        let b = parts.len();
        let mut sizes = Vec::new();
        let mut c2 = None;
        for item in parts {
            let mut rows = Vec::with_capacity(item.len());
            for t in item {
                let (r, w) = t.dims2()?;
                if *c2.get_or_insert(w) != w {
                    return Err(candle_core::Error::Msg(
                        "cond_kv parts of different widths".into(),
                    )
                    .into());
                }
                rows.push(r);
            }
            sizes.push(rows);
        }
        let l: usize = sizes.first().map_or(0, |r| r.iter().sum());
        if sizes.iter().any(|r| r.iter().sum::<usize>() != l) {
            return Err(candle_core::Error::Msg(
                "cond_kv parts cover different token counts".into(),
            )
            .into());
        }
        let c2 = c2.unwrap_or(0);
        let h = c2 / 2;
        let (heads, hd) = (self.heads, h / self.heads);
        if let Some(a) = add {
            if a.dims() != [l, c2] {
                return Err(candle_core::Error::Msg(format!(
                    "cond_kv add {:?}, expected ({l}, {c2})",
                    a.dims()
                ))
                .into());
            }
        }
        if cpu::attention_available() && b > 0 && l > 0 {
            let flat: Vec<Tensor> = parts
                .iter()
                .flatten()
                .map(Tensor::contiguous)
                .collect::<candle_core::Result<_>>()?;
            let add_c = add.map(Tensor::contiguous).transpose()?;
            let mut ts: Vec<&Tensor> = vec![self.k_norm.weight()];
            ts.extend(add_c.as_ref());
            ts.extend(flat.iter());
            let item_base: Vec<usize> = parts
                .iter()
                .scan(0, |acc, item| {
                    let s = *acc;
                    *acc += item.len();
                    Some(s)
                })
                .collect();
            let starts: Vec<Vec<usize>> = sizes
                .iter()
                .map(|r| {
                    r.iter()
                        .scan(0, |acc, &n| {
                            let s = *acc;
                            *acc += n;
                            Some(s)
                        })
                        .collect()
                })
                .collect();
            let packed = cpu::with_f32(&ts, |s| {
                let off = 1 + add_c.is_some() as usize;
                let add = add_c.as_ref().map(|_| s[1]);
                let rows = |bi: usize, t: usize| {
                    // The part holding token t: the last one starting at or before it.
                    let pi = starts[bi].partition_point(|&st| st <= t) - 1;
                    let r = t - starts[bi][pi];
                    let data = s[off + item_base[bi] + pi];
                    &data[r * c2..(r + 1) * c2]
                };
                PackedKv::pack_normed_rows(
                    rows,
                    add,
                    b,
                    l,
                    heads,
                    hd,
                    s[0],
                    self.k_norm.kernel_form(),
                )
            });
            if let Some(p) = packed {
                return Ok(CondKv {
                    repr: KvRepr::Packed(Arc::new(p)),
                    batch: b,
                    len: l,
                    bias: None,
                });
            }
        }
        let rows: Vec<Tensor> = parts
            .iter()
            .map(|item| Tensor::cat(item, 0))
            .collect::<candle_core::Result<_>>()?;
        self.cond_kv_from_projected(&Tensor::stack(&rows, 0)?, add, None)
    }

    /// Attends from `x` (B, N, H) to the prepared condition, plus `residual` if given.
    pub fn forward(&self, x: &Tensor, cond: &CondKv, residual: Option<&Tensor>) -> Result<Tensor> {
        let (b, n, c) = x.dims3()?;
        let (heads, hd) = (self.heads, c / self.heads);
        if b != cond.batch {
            return Err(candle_core::Error::ShapeMismatchBinaryOp {
                lhs: x.shape().clone(),
                rhs: (cond.batch, cond.len, c).into(),
                op: "cross-attention batch",
            }
            .into());
        }
        let q = self.q.forward(x)?;
        let y = match &cond.repr {
            KvRepr::Packed(kv) => {
                let mut ts = vec![&q, self.q_norm.weight()];
                ts.extend(cond.bias.as_ref());
                let y = cpu::with_f32(&ts, |s| {
                    let qn = self.normed_q(s[0], s[1], c, hd);
                    let bias = cond.bias.as_ref().map(|_| s[2]);
                    cpu::attention_packed(
                        Heads {
                            data: &qn,
                            row_stride: c,
                            col: 0,
                        },
                        kv,
                        n,
                        bias,
                        scale(hd) as f32,
                    )
                })
                .ok_or(InputError::DType {
                    what: "cross-attention input (packed f32 keys)",
                    dtype: x.dtype(),
                })?;
                Tensor::from_vec(y, (b, n, c), x.device())?
            }
            KvRepr::Tensor(kv) => {
                // f32 on a CPU without the packed kernels: the fused kernels over the (B, L, 2H)
                // keys and values where they are.
                let mut ts = vec![&q, self.q_norm.weight(), kv];
                ts.extend(cond.bias.as_ref());
                let fast = cpu::with_f32(&ts, |s| {
                    let qn = self.normed_q(s[0], s[1], c, hd);
                    let kv_at = |col| Heads {
                        data: s[2],
                        row_stride: 2 * c,
                        col,
                    };
                    cpu::attention(
                        Heads {
                            data: &qn,
                            row_stride: c,
                            col: 0,
                        },
                        kv_at(0),
                        kv_at(c),
                        b,
                        n,
                        cond.len,
                        heads,
                        hd,
                        cond.bias.as_ref().map(|_| s[3]),
                        scale(hd) as f32,
                    )
                });
                match fast {
                    Some(y) => Tensor::from_vec(y, (b, n, c), x.device())?,
                    None => {
                        let q = self
                            .q_norm
                            .forward_generic(&heads_generic(&q, 0, heads, hd)?)?;
                        let k = heads_generic(kv, 0, heads, hd)?;
                        let v = heads_generic(kv, c, heads, hd)?;
                        merge_heads(&attend_generic(&q, &k, &v, cond.bias.as_ref(), scale(hd))?)?
                    }
                }
            }
        };
        self.proj.forward_fused(&y, Act::Identity, residual)
    }
}
