//! Fast fused CPU kernels for RDT inference, apart from the model code in [`crate::rdt`].
//!
//! candle's generic ops allocate a tensor per step and cross a thread barrier for every
//! element-wise op, which on a small machine costs more than the arithmetic of a 67-token
//! denoising step. These kernels run each hot operation in one pass over plain f32 slices.
//! They compute forward values only and are not differentiable: the training path will add a
//! differentiable forward (candle ops) beside them, and the model layers keep the candle path for
//! other dtypes and devices.
//!
//! - [`Gemm`], [`GemmPlan`]: the matrix-multiply backends and which one runs which layers.
//! - `cpu`: linear layers with bias, activation and residual fused around the GEMM; per-head
//!   RmsNorm; attention over strided heads with a vectorised softmax.
//! - `packed`: the AVX-512 GEMM against weights packed once at load time.
//! - `blas`: OpenBLAS (cargo feature `openblas`).
//!
//! Nothing here imports from `rdt`: the model passes what a kernel needs (the norm's form and
//! eps, the backend) as arguments.

mod blas;
pub(crate) mod cpu;
mod matmul;
pub(crate) mod packed;

pub use cpu::Act;
pub(crate) use matmul::WeightRef;
pub use matmul::{BackendNotBuilt, Gemm, GemmPlan};
