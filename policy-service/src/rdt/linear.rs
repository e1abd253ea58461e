//! `nn.Linear` with a choice of matrix-multiply backend.
//!
//! Almost all of RDT's arithmetic is in linear layers, so the GEMM decides the speed on a CPU.
//! candle's own backend (the pure-Rust `gemm` crate, AVX-512 kernels enabled) is always there;
//! OpenBLAS (`cblas_sgemm`, cargo feature `openblas`) is an alternative for f32 on the CPU.

use candle_core::{DType, Device, Tensor};

use super::error::{RdtError, Result};
use super::weights::{Init, VarPath};

/// Matrix-multiply backend for the linear layers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Gemm {
    /// candle's matmul (the `gemm` crate).
    #[default]
    Candle,
    /// OpenBLAS `cblas_sgemm`, for f32 tensors on the CPU (other dtypes fall back to candle).
    OpenBlas,
}

impl Gemm {
    /// Parses `candle` or `openblas`.
    pub fn parse(s: &str) -> Option<Gemm> {
        match s {
            "candle" => Some(Gemm::Candle),
            "openblas" => Some(Gemm::OpenBlas),
            _ => None,
        }
    }

    /// The name used on the command line and in benchmark rows.
    pub fn name(&self) -> &'static str {
        match self {
            Gemm::Candle => "candle",
            Gemm::OpenBlas => "openblas",
        }
    }

    /// Whether this backend is compiled into the binary.
    pub fn is_built(&self) -> bool {
        match self {
            Gemm::Candle => true,
            Gemm::OpenBlas => cfg!(feature = "openblas"),
        }
    }

    /// Errors if the backend is not compiled in.
    pub fn ensure_built(&self) -> Result<()> {
        if self.is_built() {
            Ok(())
        } else {
            Err(RdtError::BackendNotBuilt(self.name()))
        }
    }

    /// Every backend compiled into this binary.
    pub fn built() -> Vec<Gemm> {
        [Gemm::Candle, Gemm::OpenBlas]
            .into_iter()
            .filter(Gemm::is_built)
            .collect()
    }
}

/// y = x W^T + b, with W stored as (out, in) like torch.
#[derive(Debug, Clone)]
pub struct Linear {
    weight: Tensor,
    bias: Option<Tensor>,
    gemm: Gemm,
}

impl Linear {
    /// Loads `weight` (out, in) and `bias` (out) under `vp`.
    pub fn new(vp: &VarPath, in_dim: usize, out_dim: usize, bias: bool, gemm: Gemm) -> Result<Linear> {
        let weight = vp.get("weight", &[out_dim, in_dim], Init::FanIn(in_dim))?;
        let bias = if bias {
            Some(vp.get("bias", &[out_dim], Init::Bias)?)
        } else {
            None
        };
        Ok(Linear { weight, bias, gemm })
    }

    /// Builds from tensors already at hand.
    pub fn from_tensors(weight: Tensor, bias: Option<Tensor>, gemm: Gemm) -> Linear {
        Linear { weight, bias, gemm }
    }

    /// The (out, in) weight.
    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

    /// The bias, if any.
    pub fn bias(&self) -> Option<&Tensor> {
        self.bias.as_ref()
    }

    /// Output features.
    pub fn out_dim(&self) -> usize {
        self.weight.dims()[0]
    }

    /// Applies the layer to the last dimension of `x`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.apply(x, self.bias.as_ref())
    }

    /// x W^T without the bias (the per-frame image K/V cache stores this part).
    pub fn forward_no_bias(&self, x: &Tensor) -> Result<Tensor> {
        self.apply(x, None)
    }

    fn apply(&self, x: &Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
        let dims = x.dims();
        let in_dim = *dims.last().ok_or_else(|| candle_core::Error::Msg("linear on a scalar".into()))?;
        let rows = x.elem_count() / in_dim.max(1);
        let x2 = x.contiguous()?.reshape((rows, in_dim))?;
        let y = if self.gemm == Gemm::OpenBlas
            && x.dtype() == DType::F32
            && self.weight.dtype() == DType::F32
            && matches!(x.device(), Device::Cpu)
        {
            blas::linear(&x2, &self.weight, bias)?
        } else {
            let y = x2.matmul(&self.weight.t()?)?;
            match bias {
                Some(b) => y.broadcast_add(b)?,
                None => y,
            }
        };
        let mut out_dims = dims.to_vec();
        *out_dims.last_mut().expect("dims is non-empty") = self.out_dim();
        Ok(y.reshape(out_dims)?)
    }
}

#[cfg(feature = "openblas")]
mod blas {
    use candle_core::{CpuStorage, CustomOp3, Layout, Shape, Tensor};

    use crate::rdt::error::Result;

    mod ffi {
        pub const ROW_MAJOR: i32 = 101;
        pub const NO_TRANS: i32 = 111;
        pub const TRANS: i32 = 112;
        #[link(name = "openblas")]
        extern "C" {
            #[allow(clippy::too_many_arguments)]
            pub fn cblas_sgemm(
                order: i32,
                trans_a: i32,
                trans_b: i32,
                m: i32,
                n: i32,
                k: i32,
                alpha: f32,
                a: *const f32,
                lda: i32,
                b: *const f32,
                ldb: i32,
                beta: f32,
                c: *mut f32,
                ldc: i32,
            );
        }
    }

    /// x (m, k) times w (n, k) transposed, plus b (n): the bias is written first and sgemm
    /// accumulates onto it (beta = 1), so there is no separate pass over the output.
    struct Sgemm;

    fn slice<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> candle_core::Result<&'a [f32]> {
        let data = match s {
            CpuStorage::F32(v) => v.as_slice(),
            _ => candle_core::bail!("openblas linear: {what} must be f32"),
        };
        match l.contiguous_offsets() {
            Some((a, b)) => Ok(&data[a..b]),
            None => candle_core::bail!("openblas linear: {what} must be contiguous"),
        }
    }

    impl CustomOp3 for Sgemm {
        fn name(&self) -> &'static str {
            "openblas-sgemm-linear"
        }

        fn cpu_fwd(
            &self,
            s1: &CpuStorage,
            l1: &Layout,
            s2: &CpuStorage,
            l2: &Layout,
            s3: &CpuStorage,
            l3: &Layout,
        ) -> candle_core::Result<(CpuStorage, Shape)> {
            let (m, k) = l1.shape().dims2()?;
            let (n, k2) = l2.shape().dims2()?;
            if k != k2 || l3.shape().dims1()? != n {
                candle_core::bail!("openblas linear: shapes {:?} {:?} {:?}", l1.dims(), l2.dims(), l3.dims());
            }
            let too_big = |v: usize| i32::try_from(v).is_err();
            if too_big(m) || too_big(n) || too_big(k) {
                candle_core::bail!("openblas linear: dimensions exceed i32");
            }
            let x = slice(s1, l1, "input")?;
            let w = slice(s2, l2, "weight")?;
            let b = slice(s3, l3, "bias")?;
            let mut out = Vec::with_capacity(m * n);
            for _ in 0..m {
                out.extend_from_slice(b);
            }
            if m > 0 && n > 0 {
                // SAFETY: the slices hold exactly m*k, n*k and m*n f32 values in row-major order,
                // matching the leading dimensions passed; OpenBLAS reads a and b and writes only c.
                unsafe {
                    ffi::cblas_sgemm(
                        ffi::ROW_MAJOR,
                        ffi::NO_TRANS,
                        ffi::TRANS,
                        m as i32,
                        n as i32,
                        k as i32,
                        1.0,
                        x.as_ptr(),
                        k.max(1) as i32,
                        w.as_ptr(),
                        k.max(1) as i32,
                        1.0,
                        out.as_mut_ptr(),
                        n as i32,
                    );
                }
            }
            Ok((CpuStorage::F32(out), Shape::from((m, n))))
        }
    }

    pub fn linear(x: &Tensor, w: &Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
        let w = w.contiguous()?;
        let zeros;
        let b = match bias {
            Some(b) => b.contiguous()?,
            None => {
                zeros = Tensor::zeros(w.dims()[0], candle_core::DType::F32, w.device())?;
                zeros
            }
        };
        Ok(x.apply_op3_no_bwd(&w, &b, &Sgemm)?)
    }
}

#[cfg(not(feature = "openblas"))]
mod blas {
    use candle_core::Tensor;

    use crate::rdt::error::{RdtError, Result};

    pub fn linear(_: &Tensor, _: &Tensor, _: Option<&Tensor>) -> Result<Tensor> {
        Err(RdtError::BackendNotBuilt("openblas"))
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
            let l = Linear::from_tensors(w.clone(), Some(b.clone()), gemm);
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
            .forward(&x)
            .unwrap();
        for gemm in Gemm::built() {
            let y = Linear::from_tensors(w.clone(), Some(b.clone()), gemm).forward(&x).unwrap();
            let d = (y - &reference).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
            assert!(d < 1e-4, "{gemm:?}: {d}");
        }
        if !Gemm::OpenBlas.is_built() {
            assert!(matches!(Gemm::OpenBlas.ensure_built(), Err(RdtError::BackendNotBuilt(_))));
        }
    }
}
