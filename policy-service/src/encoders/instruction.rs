//! Instruction text -> language tokens `(1, L, 4096)`: either T5 run here, or a table of
//! embeddings precomputed offline (what RDT's deployment does, since T5-XXL needs ~27 GB).

use super::cache::{CacheStats, LruCache};
use super::error::{EncoderError, TensorContext};
use super::t5::T5Encoder;
use super::tokenizer::T5Tokenizer;
use super::torch_pt::read_pt_embedding;
use candle_core::{DType, Device, Tensor};
use std::collections::HashMap;
use std::path::Path;

/// Instruction embeddings looked up by text. Keys are compared after trimming whitespace.
pub struct PrecomputedEmbeddings {
    map: HashMap<String, Tensor>,
    dim: Option<usize>,
    device: Device,
    dtype: DType,
}

impl PrecomputedEmbeddings {
    /// An empty table whose embeddings are kept on `device` in `dtype`.
    pub fn new(device: &Device, dtype: DType) -> Self {
        Self {
            map: HashMap::new(),
            dim: None,
            device: device.clone(),
            dtype,
        }
    }

    /// Adds one embedding of shape `(L, D)` or `(1, L, D)`; all entries must share `D`.
    pub fn insert(&mut self, text: &str, embedding: &Tensor) -> Result<(), EncoderError> {
        let bad = |reason: String| EncoderError::BadInput {
            what: "precomputed embeddings",
            reason,
        };
        let (l, d) = match embedding.dims() {
            &[l, d] | &[1, l, d] => (l, d),
            dims => {
                return Err(bad(format!(
                    "embedding for {text:?} has shape {dims:?}, want (L, D) or (1, L, D)"
                )))
            }
        };
        if l == 0 || d == 0 {
            return Err(bad(format!("embedding for {text:?} is empty ({l}x{d})")));
        }
        if let Some(known) = self.dim.filter(|&known| known != d) {
            return Err(bad(format!(
                "embedding for {text:?} has width {d}, the table has {known}"
            )));
        }
        let t = embedding
            .reshape((1, l, d))
            .and_then(|t| t.to_device(&self.device))
            .and_then(|t| t.to_dtype(self.dtype))
            .ctx("storing embedding")?;
        let finite = t
            .to_dtype(DType::F32)
            .and_then(|f| f.flatten_all())
            .and_then(|f| f.to_vec1::<f32>())
            .ctx("checking embedding")?
            .iter()
            .all(|v| v.is_finite());
        if !finite {
            return Err(bad(format!("embedding for {text:?} holds NaN or infinity")));
        }
        self.dim = Some(d);
        self.map.insert(text.trim().to_string(), t);
        Ok(())
    }

    /// Loads one `.pt` file written by `torch.save` (RDT's `encode_lang.py` dict, or a bare
    /// tensor). The key is the dict's `instruction`, else the file stem. Returns the key.
    pub fn load_pt(&mut self, path: &Path) -> Result<String, EncoderError> {
        let pt = read_pt_embedding(path)?;
        let key = match pt.instruction {
            Some(text) => text,
            None => path
                .file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_default(),
        };
        self.insert(&key, &pt.embeddings)?;
        Ok(key)
    }

    /// Loads a safetensors file in which every tensor's name is its instruction text.
    /// Returns how many were added.
    pub fn load_safetensors(&mut self, path: &Path) -> Result<usize, EncoderError> {
        let tensors =
            candle_core::safetensors::load(path, &Device::Cpu).map_err(|e| EncoderError::File {
                path: path.to_path_buf(),
                reason: format!("not a safetensors file: {e}"),
            })?;
        let n = tensors.len();
        for (text, t) in tensors {
            self.insert(&text, &t)?;
        }
        Ok(n)
    }

    /// Loads a file by extension: `.safetensors`, or `.pt`/`.pth`/`.bin` as `torch.save` output.
    pub fn load_file(&mut self, path: &Path) -> Result<usize, EncoderError> {
        match path.extension().and_then(|e| e.to_str()) {
            Some("safetensors") => self.load_safetensors(path),
            Some("pt" | "pth" | "bin") => self.load_pt(path).map(|_| 1),
            _ => Err(EncoderError::File {
                path: path.to_path_buf(),
                reason: "unknown embedding file type (want .safetensors or .pt)".into(),
            }),
        }
    }

    /// Loads every `.safetensors`/`.pt` file in a directory (not recursive).
    pub fn load_dir(&mut self, dir: &Path) -> Result<usize, EncoderError> {
        let rd = std::fs::read_dir(dir).map_err(|e| EncoderError::File {
            path: dir.to_path_buf(),
            reason: e.to_string(),
        })?;
        let mut paths: Vec<_> = rd.filter_map(|e| e.ok().map(|e| e.path())).collect();
        paths.sort();
        let mut n = 0;
        for p in paths {
            if matches!(
                p.extension().and_then(|e| e.to_str()),
                Some("safetensors" | "pt" | "pth")
            ) {
                n += self.load_file(&p)?;
            }
        }
        Ok(n)
    }

    /// The `(1, L, D)` embedding of `text`, if known.
    pub fn get(&self, text: &str) -> Option<&Tensor> {
        self.map.get(text.trim())
    }

    /// Number of instructions held.
    pub fn len(&self) -> usize {
        self.map.len()
    }

    /// Whether the table is empty.
    pub fn is_empty(&self) -> bool {
        self.map.is_empty()
    }

    /// The instruction texts held.
    pub fn texts(&self) -> impl Iterator<Item = &str> {
        self.map.keys().map(String::as_str)
    }

    /// Embedding width, once an entry is loaded.
    pub fn dim(&self) -> Option<usize> {
        self.dim
    }
}

/// Where language tokens come from.
pub enum InstructionEncoder {
    /// T5 run on the text (as `scripts/encode_lang.py` does: one sequence, no mask).
    T5 {
        /// The encoder.
        model: Box<T5Encoder>,
        /// Its tokenizer.
        tokenizer: T5Tokenizer,
    },
    /// Embeddings computed offline.
    Precomputed(PrecomputedEmbeddings),
}

impl InstructionEncoder {
    /// The `(1, L, D)` embedding of one instruction.
    pub fn encode(&self, text: &str) -> Result<Tensor, EncoderError> {
        match self {
            Self::T5 { model, tokenizer } => {
                let ids = tokenizer.encode(text)?;
                model.forward(&[ids], None)
            }
            Self::Precomputed(table) => {
                table
                    .get(text)
                    .cloned()
                    .ok_or_else(|| EncoderError::UnknownInstruction {
                        text: text.to_string(),
                        known: table.len(),
                    })
            }
        }
    }
}

/// An [`InstructionEncoder`] behind a cache keyed by the instruction text.
pub struct CachedInstructionEncoder {
    encoder: InstructionEncoder,
    cache: LruCache<String, Tensor>,
}

/// What one cached instruction holds: its text and its `(1, L, D)` embedding.
fn entry_bytes(text: &str, embedding: &Tensor) -> usize {
    text.len() + embedding.elem_count() * embedding.dtype().size_in_bytes()
}

impl CachedInstructionEncoder {
    /// Caches up to `capacity` instructions of at most `max_bytes` together (0 disables the
    /// cache). Both bound it: an embedding has one row per token, so a client that sends long
    /// unique instructions would fill a count-bounded cache with up to 1024 x 4096 floats each.
    pub fn new(encoder: InstructionEncoder, capacity: usize, max_bytes: usize) -> Self {
        Self {
            encoder,
            cache: LruCache::with_max_bytes(capacity, max_bytes, |text, e| entry_bytes(text, e)),
        }
    }

    /// The `(1, L, D)` embedding of `text`, computed at most once while it stays cached.
    pub fn encode(&self, text: &str) -> Result<Tensor, EncoderError> {
        let key = text.to_string();
        if let Some(t) = self.cache.get(&key) {
            return Ok(t);
        }
        let t = self.encoder.encode(text)?;
        self.cache.insert(key, t.clone());
        Ok(t)
    }

    /// The wrapped encoder.
    pub fn encoder(&self) -> &InstructionEncoder {
        &self.encoder
    }

    /// Hits and misses of the instruction cache.
    pub fn cache_stats(&self) -> CacheStats {
        self.cache.stats()
    }
}
