//! Strict loading of encoder weights from safetensors: every tensor the model needs must be in
//! the file with the right shape, and no stray tensor may sit in the model's namespace.

use super::error::EncoderError;
use candle_core::safetensors::MmapedSafetensors;
use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

/// One or more safetensors files (e.g. sharded `model-0000x-of-0000n.safetensors`), memory-mapped.
pub struct WeightFiles {
    files: MmapedSafetensors,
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
        // SAFETY: the mapping is read-only; like every mmap-based loader we rely on the file not
        // being truncated while the model is loaded (tensors are copied out by `VarBuilder`).
        let files =
            unsafe { MmapedSafetensors::multi(&paths) }.map_err(|e| EncoderError::File {
                path: first,
                reason: format!("not a safetensors file: {e}"),
            })?;
        Ok(Self { files, paths })
    }

    /// The files, for error messages.
    pub fn paths(&self) -> &[PathBuf] {
        &self.paths
    }

    /// Names and shapes of the tensors under `prefix`, with the prefix removed.
    pub(crate) fn shapes(&self, prefix: &str) -> BTreeMap<String, Vec<usize>> {
        self.files
            .tensors()
            .into_iter()
            .filter_map(|(name, view)| {
                name.strip_prefix(prefix)
                    .map(|n| (n.to_string(), view.shape().to_vec()))
            })
            .collect()
    }

    /// A `VarBuilder` over the tensors under `prefix` (e.g. `"siglip.weights"` or `""`).
    pub(crate) fn var_builder(
        self,
        prefix: &str,
        dtype: DType,
        device: &Device,
    ) -> VarBuilder<'static> {
        let vb = VarBuilder::from_backend(Box::new(self.files), dtype, device.clone());
        let prefix = prefix.trim_end_matches('.');
        if prefix.is_empty() {
            vb
        } else {
            vb.pp(prefix)
        }
    }
}

/// Checks `available` (names relative to the model root) against the model's `expected` tensors.
/// Names for which `in_scope` is false (other models in the same file, unused heads) are ignored.
pub(crate) fn check_strict(
    model: &'static str,
    available: &BTreeMap<String, Vec<usize>>,
    expected: &[(String, Vec<usize>)],
    in_scope: impl Fn(&str) -> bool,
) -> Result<(), EncoderError> {
    let want: HashMap<&str, &Vec<usize>> = expected.iter().map(|(n, s)| (n.as_str(), s)).collect();
    let mut missing = Vec::new();
    let mut mismatched = Vec::new();
    for (name, shape) in expected {
        match available.get(name) {
            None => missing.push(name.clone()),
            Some(found) if found != shape => {
                mismatched.push((name.clone(), shape.clone(), found.clone()))
            }
            Some(_) => {}
        }
    }
    let unexpected: Vec<String> = available
        .keys()
        .filter(|n| in_scope(n) && !want.contains_key(n.as_str()))
        .cloned()
        .collect();
    if missing.is_empty() && unexpected.is_empty() && mismatched.is_empty() {
        Ok(())
    } else {
        Err(EncoderError::Weights {
            model,
            missing,
            unexpected,
            mismatched,
        })
    }
}

/// Random weights with the given names and shapes, for tests and benchmarks of real-sized towers
/// without their checkpoints: matrices `N(0,1)/sqrt(fan_in)`, vectors named `*.weight` (norm
/// gains) `1 + 0.02 N(0,1)`, other vectors `0.02 N(0,1)`.
pub(crate) fn random_tensors(
    expected: &[(String, Vec<usize>)],
    seed: u64,
    device: &Device,
) -> Result<HashMap<String, Tensor>, EncoderError> {
    use rand::SeedableRng;
    use rand_distr::{Distribution, StandardNormal};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut out = HashMap::with_capacity(expected.len());
    for (name, shape) in expected {
        let n: usize = shape.iter().product();
        let (scale, offset) = if shape.len() >= 2 {
            let fan_in: usize = shape[1..].iter().product();
            (1.0 / (fan_in.max(1) as f32).sqrt(), 0.0)
        } else if name.ends_with(".weight") {
            (0.02, 1.0)
        } else {
            (0.02, 0.0)
        };
        let data: Vec<f32> = (0..n)
            .map(|_| {
                offset
                    + scale
                        * <StandardNormal as Distribution<f32>>::sample(&StandardNormal, &mut rng)
            })
            .collect();
        let t = Tensor::from_vec(data, shape.as_slice(), device).map_err(|source| {
            EncoderError::Tensor {
                context: "random weights",
                source,
            }
        })?;
        out.insert(name.clone(), t);
    }
    Ok(out)
}
