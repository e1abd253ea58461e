//! `nn.Linear` with a choice of matrix-multiply backend ([`Gemm`]).
//!
//! f32 on the CPU runs the fused kernels of [`crate::kernels`] (weights packed once at load time
//! for [`Gemm::Packed`]); other dtypes and devices go through candle's matmul.

use std::sync::Arc;

use candle_core::{DType, Device, Tensor};

use super::error::{InputError, RdtError, Result};
use crate::kernels::cpu;
use crate::kernels::packed::{self, PackedWeights};
use crate::kernels::{Act, Gemm, WeightRef};
use crate::weights::{Init, VarPath};

#[derive(Debug, Clone)]
enum Weight {
    /// (out, in), as in the checkpoint.
    Plain(Tensor),
    /// f32 on the CPU, packed for the AVX-512 kernel.
    Packed(Arc<PackedWeights>),
}

/// y = x W^T + b, with W stored as (out, in) like torch.
#[derive(Debug, Clone)]
pub struct Linear {
    weight: Weight,
    bias: Option<Tensor>,
    gemm: Gemm,
    in_dim: usize,
    out_dim: usize,
}

impl Linear {
    /// Loads `weight` (out, in) and `bias` (out) under `vp`.
    pub fn new(
        vp: &VarPath,
        in_dim: usize,
        out_dim: usize,
        bias: bool,
        gemm: Gemm,
    ) -> Result<Linear> {
        let weight = vp.get("weight", &[out_dim, in_dim], Init::FanIn(in_dim))?;
        let bias = if bias {
            Some(vp.get("bias", &[out_dim], Init::Bias)?)
        } else {
            None
        };
        Linear::from_tensors(weight, bias, gemm)
    }

    /// Builds from tensors at hand: weight (out, in), bias (out).
    pub fn from_tensors(weight: Tensor, bias: Option<Tensor>, gemm: Gemm) -> Result<Linear> {
        let (out_dim, in_dim) = weight.dims2()?;
        let pack = gemm == Gemm::Packed
            && weight.dtype() == DType::F32
            && matches!(weight.device(), Device::Cpu)
            && packed::available();
        let weight = if pack {
            let w = weight.contiguous()?;
            let packed = cpu::with_f32(&[&w], |s| PackedWeights::pack(s[0], out_dim, in_dim))
                .ok_or_else(|| {
                    candle_core::Error::Msg("packing a weight that is not f32 on the CPU".into())
                })?;
            Weight::Packed(Arc::new(packed))
        } else {
            Weight::Plain(weight)
        };
        Ok(Linear {
            weight,
            bias,
            gemm,
            in_dim,
            out_dim,
        })
    }

    /// The (out, in) weight (unpacked into a new tensor when it is held packed).
    pub fn weight(&self) -> Result<Tensor> {
        match &self.weight {
            Weight::Plain(t) => Ok(t.clone()),
            Weight::Packed(p) => Ok(Tensor::from_vec(
                p.unpack(),
                (self.out_dim, self.in_dim),
                &Device::Cpu,
            )?),
        }
    }

    /// The weight dtype.
    pub fn dtype(&self) -> DType {
        match &self.weight {
            Weight::Plain(t) => t.dtype(),
            Weight::Packed(_) => DType::F32,
        }
    }

    /// The bias, if any.
    pub fn bias(&self) -> Option<&Tensor> {
        self.bias.as_ref()
    }

    /// Output features.
    pub fn out_dim(&self) -> usize {
        self.out_dim
    }

    /// Input features.
    pub fn in_dim(&self) -> usize {
        self.in_dim
    }

    /// Applies the layer to the last dimension of `x`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.forward_fused(x, Act::Identity, None)
    }

    /// x W^T without the bias (the per-frame image K/V cache stores this part).
    pub fn forward_no_bias(&self, x: &Tensor) -> Result<Tensor> {
        self.apply(x, None, Act::Identity, None)
    }

    /// `x W^T + b` into a per-thread buffer handed to `f`, for outputs consumed at once (the
    /// image K/V, packed right after). `None` where the CPU f32 path does not apply.
    pub(crate) fn forward_scratch<R>(
        &self,
        x: &Tensor,
        f: impl FnOnce(&[f32]) -> R,
    ) -> Result<Option<R>> {
        let (n, k) = (self.out_dim, self.in_dim);
        if x.dims().last() != Some(&k) {
            return Err(RdtError::from(candle_core::Error::ShapeMismatchBinaryOp {
                lhs: x.shape().clone(),
                rhs: (n, k).into(),
                op: "linear",
            }));
        }
        let rows = x.elem_count() / k.max(1);
        let x = x.contiguous()?;
        let plain = match &self.weight {
            Weight::Plain(w) => Some(w.contiguous()?),
            Weight::Packed(_) => None,
        };
        let mut ts: Vec<&Tensor> = vec![&x];
        ts.extend(plain.as_ref());
        ts.extend(self.bias.as_ref());
        Ok(cpu::with_f32(&ts, |s| {
            let mut it = s[1..].iter();
            let w = match &self.weight {
                Weight::Plain(_) => WeightRef::Plain(it.next().expect("weight slice")),
                Weight::Packed(p) => WeightRef::Packed(p),
            };
            let b = self.bias.as_ref().and_then(|_| it.next().copied());
            cpu::linear_scratch(self.gemm, w, s[0], rows, k, n, b, f)
        }))
    }

    /// `act(x W^T + b) + residual`, fused into one pass around the GEMM on the CPU.
    pub fn forward_fused(&self, x: &Tensor, act: Act, residual: Option<&Tensor>) -> Result<Tensor> {
        self.apply(x, self.bias.as_ref(), act, residual)
    }

    fn apply(
        &self,
        x: &Tensor,
        bias: Option<&Tensor>,
        act: Act,
        residual: Option<&Tensor>,
    ) -> Result<Tensor> {
        let dims = x.dims();
        let (n, k) = (self.out_dim, self.in_dim);
        let mismatch = |lhs: &Tensor, op| {
            RdtError::from(candle_core::Error::ShapeMismatchBinaryOp {
                lhs: lhs.shape().clone(),
                rhs: (n, k).into(),
                op,
            })
        };
        if dims.last() != Some(&k) {
            return Err(mismatch(x, "linear"));
        }
        let rows = x.elem_count() / k.max(1);
        let mut out_dims = dims.to_vec();
        *out_dims.last_mut().expect("dims is non-empty") = n;
        if let Some(r) = residual {
            if r.dims() != out_dims.as_slice() {
                return Err(mismatch(r, "linear residual"));
            }
        }
        let x = x.contiguous()?;
        let residual = residual.map(Tensor::contiguous).transpose()?;
        let plain = match &self.weight {
            Weight::Plain(w) => Some(w.contiguous()?),
            Weight::Packed(_) => None,
        };
        let mut ts: Vec<&Tensor> = vec![&x];
        ts.extend(plain.as_ref());
        ts.extend(bias);
        ts.extend(residual.as_ref());
        let fast = cpu::with_f32(&ts, |s| {
            let mut it = s[1..].iter();
            let w = match &self.weight {
                Weight::Plain(_) => WeightRef::Plain(it.next().expect("weight slice")),
                Weight::Packed(p) => WeightRef::Packed(p),
            };
            let b = bias.and_then(|_| it.next().copied());
            let r = residual.as_ref().and_then(|_| it.next().copied());
            cpu::linear(self.gemm, w, s[0], rows, k, n, b, r, act)
        });
        if let Some(y) = fast {
            return Ok(Tensor::from_vec(y, out_dims, x.device())?);
        }
        let w = match plain {
            Some(w) => w,
            None => {
                return Err(RdtError::Input(InputError::DType {
                    what: "linear input (packed f32 weights)",
                    dtype: x.dtype(),
                }))
            }
        };
        let y = x.reshape((rows, k))?.matmul(&w.t()?)?;
        let y = match bias {
            Some(b) => y.broadcast_add(b)?,
            None => y,
        };
        let y = match act {
            Act::Identity => y,
            // In f32 for half types, as torch's vectorised GELU computes.
            Act::Gelu if matches!(y.dtype(), DType::BF16 | DType::F16) => {
                y.to_dtype(DType::F32)?.gelu()?.to_dtype(y.dtype())?
            }
            Act::Gelu => y.gelu()?,
        };
        let y = y.reshape(out_dims)?;
        Ok(match residual {
            Some(r) => (y + r)?,
            None => y,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn linear_matches_a_hand_computation() {
        let dev = Device::Cpu;
        let w = Tensor::new(&[[1f32, 2., 3.], [4., 5., 6.]], &dev).unwrap();
        let b = Tensor::new(&[0.5f32, -1.], &dev).unwrap();
        let x = Tensor::new(&[[[1f32, 0., -1.], [2., 1., 0.]]], &dev).unwrap();
        for gemm in Gemm::built() {
            let l = Linear::from_tensors(w.clone(), Some(b.clone()), gemm).unwrap();
            let y = l.forward(&x).unwrap().to_vec3::<f32>().unwrap();
            assert_eq!(y, vec![vec![vec![-1.5, -3.], vec![4.5, 12.]]], "{gemm:?}");
            let y = l.forward_no_bias(&x).unwrap().to_vec3::<f32>().unwrap();
            assert_eq!(y, vec![vec![vec![-2., -2.], vec![4., 13.]]], "{gemm:?}");
        }
    }

    #[test]
    fn backends_agree_on_odd_shapes() {
        let dev = Device::Cpu;
        let x = Tensor::randn(0f32, 1., (3, 67, 129), &dev).unwrap();
        let w = Tensor::randn(0f32, 1., (33, 129), &dev).unwrap();
        let b = Tensor::randn(0f32, 1., 33, &dev).unwrap();
        let reference = Linear::from_tensors(w.clone(), Some(b.clone()), Gemm::Candle)
            .unwrap()
            .forward(&x)
            .unwrap();
        for gemm in Gemm::built() {
            let y = Linear::from_tensors(w.clone(), Some(b.clone()), gemm)
                .unwrap()
                .forward(&x)
                .unwrap();
            let d = (y - &reference)
                .unwrap()
                .abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            assert!(d < 1e-4, "{gemm:?}: {d}");
        }
        if !Gemm::OpenBlas.is_built() {
            assert!(matches!(
                Gemm::OpenBlas.ensure_built(),
                Err(crate::kernels::BackendNotBuilt("openblas"))
            ));
        }
    }
}
