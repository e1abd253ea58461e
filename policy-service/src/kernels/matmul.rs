//! Matrix-multiply backends and the plan of which one runs which layers.
//!
//! Almost all of RDT's arithmetic is in linear layers, so the GEMM decides the speed on a CPU.
//! The default packs f32 weights once at load time for the AVX-512 kernel in [`super::packed`];
//! the `gemm` crate that candle uses and OpenBLAS (cargo feature `openblas`) are the alternatives
//! the benchmark compares.

use super::packed::PackedWeights;

/// Matrix-multiply backend for the linear layers (f32 on the CPU; other dtypes and devices use
/// candle's matmul whatever is chosen).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Gemm {
    /// Weights packed at load time for our AVX-512 micro-kernel; the `gemm` crate on CPUs
    /// without AVX-512.
    #[default]
    Packed,
    /// The pure-Rust `gemm` crate that candle's CPU matmul uses, on the plain weights.
    Candle,
    /// OpenBLAS `cblas_sgemm` on the plain weights.
    OpenBlas,
}

impl Gemm {
    /// Parses `packed`, `candle` or `openblas`.
    pub fn parse(s: &str) -> Option<Gemm> {
        match s {
            "packed" => Some(Gemm::Packed),
            "candle" => Some(Gemm::Candle),
            "openblas" => Some(Gemm::OpenBlas),
            _ => None,
        }
    }

    /// The name used on the command line and in benchmark rows.
    pub fn name(&self) -> &'static str {
        match self {
            Gemm::Packed => "packed",
            Gemm::Candle => "candle",
            Gemm::OpenBlas => "openblas",
        }
    }

    /// Whether this backend is compiled into the binary.
    pub fn is_built(&self) -> bool {
        match self {
            Gemm::Packed | Gemm::Candle => true,
            Gemm::OpenBlas => cfg!(feature = "openblas"),
        }
    }

    /// Errors if the backend is not compiled in.
    pub fn ensure_built(&self) -> Result<(), BackendNotBuilt> {
        if self.is_built() {
            Ok(())
        } else {
            Err(BackendNotBuilt(self.name()))
        }
    }

    /// Every backend compiled into this binary.
    pub fn built() -> Vec<Gemm> {
        [Gemm::Packed, Gemm::Candle, Gemm::OpenBlas]
            .into_iter()
            .filter(Gemm::is_built)
            .collect()
    }
}

/// Which backend runs which layers. The layers of a denoising step see ~67 tokens per batch
/// item, where the packed kernel is fastest; the image adaptor and the image blocks' K/V
/// projections only ever see the 4374 image tokens, where the `gemm` crate and OpenBLAS block
/// large matrices better (`policy-service bench` measures both).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct GemmPlan {
    /// Layers run every denoising step.
    pub step: Gemm,
    /// Layers run once per chunk on the image tokens.
    pub bulk: Gemm,
}

impl Default for GemmPlan {
    fn default() -> Self {
        GemmPlan {
            step: Gemm::Packed,
            bulk: if Gemm::OpenBlas.is_built() {
                Gemm::OpenBlas
            } else {
                Gemm::Candle
            },
        }
    }
}

impl From<Gemm> for GemmPlan {
    fn from(g: Gemm) -> Self {
        GemmPlan { step: g, bulk: g }
    }
}

impl GemmPlan {
    /// `auto` (the default plan) or one backend for every layer.
    pub fn parse(s: &str) -> Option<GemmPlan> {
        match s {
            "auto" => Some(GemmPlan::default()),
            _ => Gemm::parse(s).map(GemmPlan::from),
        }
    }

    /// `packed+openblas` (step+bulk), or the one backend's name.
    pub fn name(&self) -> String {
        if self.step == self.bulk {
            self.step.name().to_string()
        } else {
            format!("{}+{}", self.step.name(), self.bulk.name())
        }
    }

    /// Errors if a backend of the plan is not compiled in.
    pub fn ensure_built(&self) -> Result<(), BackendNotBuilt> {
        self.step.ensure_built()?;
        self.bulk.ensure_built()
    }
}

/// The requested matrix-multiply backend was not compiled in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("GEMM backend `{0}` is not built into this binary (enable the cargo feature `{0}`)")]
pub struct BackendNotBuilt(pub &'static str);

/// Work below this many multiply-adds runs on one thread: the hand-off costs more.
pub(crate) const PAR_MIN_MACS: usize = 1 << 21;

fn gemm_parallelism(macs: usize) -> ::gemm::Parallelism {
    let threads = rayon::current_num_threads();
    if macs >= PAR_MIN_MACS && threads > 1 {
        ::gemm::Parallelism::Rayon(threads)
    } else {
        ::gemm::Parallelism::None
    }
}

/// c (m x n) = [c +] a (m x k) * w^T, with w stored (n x k) row-major like torch.
#[allow(clippy::too_many_arguments)]
pub(crate) fn sgemm_nt(
    backend: Gemm,
    m: usize,
    n: usize,
    k: usize,
    a: &[f32],
    w: &[f32],
    c: &mut [f32],
    accumulate: bool,
) {
    assert!(
        a.len() >= m * k && w.len() >= n * k && c.len() >= m * n,
        "sgemm_nt: slices shorter than their shapes"
    );
    if m == 0 || n == 0 {
        return;
    }
    if backend == Gemm::OpenBlas && super::blas::sgemm_nt(m, n, k, a, w, c, accumulate) {
        return;
    }
    // SAFETY: the assert above bounds every index the strides below can reach:
    // a[i*k + p], w[j*k + p], c[i*n + j] for i < m, j < n, p < k.
    unsafe {
        ::gemm::gemm(
            m,
            n,
            k,
            c.as_mut_ptr(),
            1,
            n as isize,
            accumulate,
            a.as_ptr(),
            1,
            k as isize,
            w.as_ptr(),
            k as isize,
            1,
            1.0,
            1.0,
            false,
            false,
            false,
            gemm_parallelism(m * n * k),
        );
    }
}

/// A linear layer's weight as the kernels see it.
pub(crate) enum WeightRef<'a> {
    /// (n x k) row-major.
    Plain(&'a [f32]),
    /// Packed for [`super::packed::gemm`].
    Packed(&'a PackedWeights),
}
