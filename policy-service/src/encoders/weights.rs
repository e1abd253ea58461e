//! The encoders' weight files and their strict loading, through the crate's one loader
//! ([`crate::weights`]): every tensor the model asks for must be in the file with the right shape,
//! and no stray tensor may sit in the model's namespace.

use super::error::EncoderError;
use crate::weights::{StateDict, VarStore, WeightsError};
use candle_core::{DType, Device};
use candle_nn::VarBuilder;
use std::path::{Path, PathBuf};

/// One or more safetensors files (e.g. sharded `model-0000x-of-0000n.safetensors`), memory-mapped.
pub struct WeightFiles {
    dict: StateDict,
    paths: Vec<PathBuf>,
}

impl WeightFiles {
    /// Memory-maps the files and reads their headers.
    pub fn open<P: AsRef<Path>>(paths: &[P]) -> Result<Self, EncoderError> {
        let paths: Vec<PathBuf> = paths.iter().map(|p| p.as_ref().to_path_buf()).collect();
        let first = paths.first().cloned().unwrap_or_default();
        if paths.is_empty() {
            return Err(EncoderError::File {
                path: first,
                reason: "no weight file given".into(),
            });
        }
        for p in &paths {
            if !p.is_file() {
                return Err(EncoderError::File {
                    path: p.clone(),
                    reason: "weight file not found".into(),
                });
            }
        }
        let dict = StateDict::open_safetensors(&paths).map_err(|e| EncoderError::File {
            path: first,
            reason: format!("not a safetensors file: {e}"),
        })?;
        Ok(Self { dict, paths })
    }

    /// The files, for error messages.
    pub fn paths(&self) -> &[PathBuf] {
        &self.paths
    }

    /// The tensors under `prefix` (e.g. `"siglip.weights."` or `""`), prefix removed, for which
    /// `in_scope` holds (the rest belongs to other models in the same file or to unused heads).
    pub(crate) fn dict(self, prefix: &str, in_scope: impl Fn(&str) -> bool) -> StateDict {
        self.dict.with_prefix(prefix).retain(in_scope)
    }
}

/// Builds a model from `dict` through a [`VarBuilder`], strictly: one error lists every missing,
/// unexpected and mis-shaped tensor of `model`.
pub(crate) fn load_strict<T>(
    model: &'static str,
    dict: StateDict,
    dtype: DType,
    device: &Device,
    build: impl FnOnce(VarBuilder) -> Result<T, EncoderError>,
) -> Result<T, EncoderError> {
    let vs = VarStore::from_dict(dict, dtype, device);
    let built = build(vs.var_builder());
    // A mismatch explains a failed build better than the build's own error.
    vs.finish().map_err(|e| mismatch(model, e))?;
    built
}

/// Builds a model with seeded random weights (per tensor name, as for RDT).
pub(crate) fn load_random<T>(
    seed: u64,
    dtype: DType,
    device: &Device,
    build: impl FnOnce(VarBuilder) -> Result<T, EncoderError>,
) -> Result<T, EncoderError> {
    let vs = VarStore::random(seed, dtype, device);
    build(vs.var_builder())
}

/// Every tensor `build` asks for, with its shape, in the order asked: what a checkpoint must hold.
/// A build that fails lists what it asked for up to the failure.
pub(crate) fn expected_tensors<T>(
    build: impl FnOnce(VarBuilder) -> Result<T, EncoderError>,
) -> Vec<(String, Vec<usize>)> {
    let vs = VarStore::shapes_only(DType::F32, &Device::Cpu);
    let _ = build(vs.var_builder());
    vs.finish()
        .unwrap_or_default()
        .into_iter()
        .map(|(name, t)| (name, t.dims().to_vec()))
        .collect()
}

fn mismatch(model: &'static str, e: WeightsError) -> EncoderError {
    match e {
        WeightsError::Mismatch(m) => EncoderError::Weights {
            model,
            missing: m.missing,
            unexpected: m.unexpected,
            mismatched: m.mis_shaped,
        },
        other => EncoderError::WeightFile(Box::new(other)),
    }
}
