//! Errors of the RDT model core.
//!
//! Every failure names what was wrong and where, so a bad request or a bad checkpoint can be
//! answered with a precise message instead of a panic.

use super::config::ConfigError;
use crate::weights::WeightsError;

/// Something about the caller's inputs that the model cannot run with.
#[derive(Debug, thiserror::Error)]
pub enum InputError {
    /// A tensor has the wrong rank or dimensions.
    #[error("{what}: expected shape {expected}, got {got:?}")]
    Shape {
        what: &'static str,
        expected: String,
        got: Vec<usize>,
    },
    /// Two inputs disagree on the batch size.
    #[error(
        "{what}: batch size {got} does not match the batch size {expected} of the language tokens"
    )]
    BatchMismatch {
        what: &'static str,
        expected: usize,
        got: usize,
    },
    /// A token count differs from what the model was built for (e.g. image tokens != img_cond_len).
    #[error("{what}: expected {expected} tokens, got {got}")]
    TokenCount {
        what: &'static str,
        expected: usize,
        got: usize,
    },
    /// NaN or infinity in an input.
    #[error("{what} contains a non-finite value (NaN or infinity)")]
    NonFinite { what: &'static str },
    /// Every language token of a batch item is masked: attention would produce NaN.
    #[error("language mask of batch item {item} masks every token")]
    AllMasked { item: usize },
    /// The input dtype cannot be used (masks must be numeric, tokens floating point).
    #[error("{what}: unsupported dtype {dtype:?}")]
    DType {
        what: &'static str,
        dtype: candle_core::DType,
    },
    /// The batch is empty.
    #[error("empty batch")]
    EmptyBatch,
}

/// Any error of the RDT model core.
#[derive(Debug, thiserror::Error)]
pub enum RdtError {
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error(transparent)]
    Weights(#[from] WeightsError),
    #[error("invalid input: {0}")]
    Input(#[from] InputError),
    #[error("scheduler: {0}")]
    Scheduler(#[from] super::scheduler::SchedulerError),
    #[error(transparent)]
    BackendNotBuilt(#[from] crate::kernels::BackendNotBuilt),
    #[error("tensor op: {0}")]
    Candle(#[from] candle_core::Error),
}

/// Result alias of the model core.
pub type Result<T, E = RdtError> = std::result::Result<T, E>;

/// Checks that `t` has rank `expected.len()` and the given sizes (`None` = any), returning the dims.
pub(crate) fn check_dims(
    t: &candle_core::Tensor,
    what: &'static str,
    expected: &[Option<usize>],
) -> Result<Vec<usize>> {
    let dims = t.dims();
    let fits = dims.len() == expected.len()
        && dims
            .iter()
            .zip(expected)
            .all(|(d, e)| e.is_none_or(|e| e == *d));
    if fits {
        return Ok(dims.to_vec());
    }
    let expected = format!(
        "({})",
        expected
            .iter()
            .map(|e| e.map_or("_".to_string(), |e| e.to_string()))
            .collect::<Vec<_>>()
            .join(", ")
    );
    Err(InputError::Shape {
        what,
        expected,
        got: dims.to_vec(),
    }
    .into())
}

/// Checks that `t` is floating point and holds no NaN or infinity.
pub(crate) fn check_finite(t: &candle_core::Tensor, what: &'static str) -> Result<()> {
    use candle_core::DType;
    if !matches!(
        t.dtype(),
        DType::F32 | DType::F64 | DType::BF16 | DType::F16
    ) {
        return Err(InputError::DType {
            what,
            dtype: t.dtype(),
        }
        .into());
    }
    let v = t.flatten_all()?.to_dtype(DType::F32)?.to_vec1::<f32>()?;
    if v.iter().all(|x| x.is_finite()) {
        Ok(())
    } else {
        Err(InputError::NonFinite { what }.into())
    }
}
