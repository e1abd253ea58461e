//! Reading instruction embeddings saved with `torch.save` (zip archive holding `data.pkl` and
//! one raw little-endian file per storage), without Python.
//!
//! Two layouts occur in RDT: `scripts/encode_lang.py` saves
//! `{"name", "instruction", "embeddings": (1, L, 4096) bf16}`, and `encode_lang_batch.py` saves a
//! bare `(L, 4096)` tensor, which may be a view into a larger storage (non-zero offset). The pickle
//! is parsed by candle's pickle machine; the object tree is interpreted here so that malformed
//! files become errors rather than index panics.

use super::error::EncoderError;
use candle_core::pickle::{Object, Stack};
use candle_core::{DType, Device, Tensor};
use std::io::{BufReader, Read};
use std::path::Path;

/// What a `.pt` instruction file holds.
pub struct PtEmbedding {
    /// The `instruction` entry of the dict layout, if any.
    pub instruction: Option<String>,
    /// The embedding tensor as stored (dtype and shape of the file).
    pub embeddings: Tensor,
}

/// Reads a `.pt` file with one embedding tensor (dict with `embeddings`, or a bare tensor).
pub fn read_pt_embedding(path: &Path) -> Result<PtEmbedding, EncoderError> {
    let err = |reason: String| EncoderError::File {
        path: path.to_path_buf(),
        reason,
    };
    let file = std::fs::File::open(path).map_err(|e| err(e.to_string()))?;
    let mut zip = zip::ZipArchive::new(BufReader::new(file))
        .map_err(|e| err(format!("not a torch.save zip archive: {e}")))?;
    let pkl_name = zip
        .file_names()
        .filter_map(Result::ok)
        .find(|n| n.ends_with("data.pkl"))
        .map(|n| n.into_owned())
        .ok_or_else(|| {
            err("no data.pkl in the archive (legacy non-zip torch files are not supported)".into())
        })?;
    let root = pkl_name.trim_end_matches("data.pkl").to_string();
    let object = {
        let entry = zip
            .by_name(&pkl_name)
            .map_err(|e| err(format!("{pkl_name}: {e}")))?;
        let mut stack = Stack::empty();
        stack
            .read_loop(&mut BufReader::new(entry))
            .map_err(|e| err(format!("bad pickle: {e}")))?;
        stack
            .finalize()
            .map_err(|e| err(format!("bad pickle: {e}")))?
    };
    let (instruction, tensor_obj) = match object {
        Object::Dict(items) => {
            let mut instruction = None;
            let mut tensor = None;
            for (k, v) in items {
                match (k, v) {
                    (Object::Unicode(k), Object::Unicode(v)) if k == "instruction" => {
                        instruction = Some(v)
                    }
                    (Object::Unicode(k), v) if k == "embeddings" => tensor = Some(v),
                    _ => {}
                }
            }
            (
                instruction,
                tensor.ok_or_else(|| err("the dict has no \"embeddings\" entry".into()))?,
            )
        }
        other => (None, other),
    };
    let info =
        TensorRef::parse(tensor_obj).map_err(|reason| err(format!("embeddings: {reason}")))?;
    let data_name = format!("{root}data/{}", info.storage_key);
    let mut entry = zip
        .by_name(&data_name)
        .map_err(|e| err(format!("{data_name}: {e}")))?;
    let elem = info.dtype.size_in_bytes();
    let numel = info.shape.iter().try_fold(1usize, |n, &d| n.checked_mul(d));
    let end = numel
        .and_then(|n| n.checked_add(info.offset))
        .and_then(|n| n.checked_mul(elem));
    let numel = match (numel, end) {
        (Some(n), Some(e)) if n + info.offset <= info.storage_numel && e as u64 <= entry.size() => {
            n
        }
        _ => {
            return Err(err(format!(
                "tensor of shape {:?} at offset {} overruns its storage ({} bytes)",
                info.shape,
                info.offset,
                entry.size()
            )))
        }
    };
    let mut skip = vec![0u8; info.offset * elem];
    let mut bytes = vec![0u8; numel * elem];
    entry
        .read_exact(&mut skip)
        .and_then(|_| entry.read_exact(&mut bytes))
        .map_err(|e| {
            err(format!(
                "{data_name}: storage shorter than its header says: {e}"
            ))
        })?;
    let embeddings = Tensor::from_raw_buffer(&bytes, info.dtype, &info.shape, &Device::Cpu)
        .map_err(|e| err(format!("embeddings: {e}")))?;
    Ok(PtEmbedding {
        instruction,
        embeddings,
    })
}

/// The parts of `torch._utils._rebuild_tensor_v2(storage, offset, size, stride, ...)` we need.
struct TensorRef {
    storage_key: String,
    storage_numel: usize,
    dtype: DType,
    offset: usize,
    shape: Vec<usize>,
}

impl TensorRef {
    fn parse(obj: Object) -> Result<Self, String> {
        let Object::Reduce { callable, args } = obj else {
            return Err("not a tensor".into());
        };
        let mut args = match (*callable, *args) {
            (
                Object::Class {
                    module_name,
                    class_name,
                },
                Object::Tuple(args),
            ) if module_name == "torch._utils" && class_name == "_rebuild_tensor_v2" => args,
            // nn.Parameter wraps the tensor: _rebuild_parameter(tensor, requires_grad, hooks).
            (
                Object::Class {
                    module_name,
                    class_name,
                },
                Object::Tuple(mut args),
            ) if module_name == "torch._utils"
                && class_name == "_rebuild_parameter"
                && !args.is_empty() =>
            {
                return Self::parse(args.swap_remove(0));
            }
            (callable, _) => return Err(format!("unsupported tensor constructor {callable:?}")),
        };
        if args.len() < 4 {
            return Err(format!("_rebuild_tensor_v2 with {} arguments", args.len()));
        }
        let stride = dims(args.remove(3))?;
        let shape = dims(args.remove(2))?;
        let offset = int(args.remove(1))?;
        let Object::PersistentLoad(storage) = args.remove(0) else {
            return Err("tensor storage is not a persistent reference".into());
        };
        let Object::Tuple(mut storage) = *storage else {
            return Err("malformed storage reference".into());
        };
        if storage.len() < 5 {
            return Err("storage reference with fewer than 5 fields".into());
        }
        let storage_numel = int(storage.remove(4))?;
        let storage_key = match storage.remove(2) {
            Object::Unicode(k) => k,
            other => return Err(format!("storage key {other:?}")),
        };
        let dtype = match storage.remove(1) {
            Object::Class { class_name, .. } => match class_name.as_str() {
                "BFloat16Storage" => DType::BF16,
                "HalfStorage" => DType::F16,
                "FloatStorage" => DType::F32,
                "DoubleStorage" => DType::F64,
                other => return Err(format!("unsupported storage type {other}")),
            },
            other => return Err(format!("storage type {other:?}")),
        };
        // Only row-major contiguous views can be read as one run of bytes.
        let mut want = 1;
        for (&d, &s) in shape.iter().zip(&stride).rev() {
            if d > 1 && s != want {
                return Err(format!(
                    "non-contiguous tensor (shape {shape:?}, stride {stride:?})"
                ));
            }
            want *= d;
        }
        if stride.len() != shape.len() {
            return Err(format!(
                "shape {shape:?} and stride {stride:?} differ in rank"
            ));
        }
        Ok(Self {
            storage_key,
            storage_numel,
            dtype,
            offset,
            shape,
        })
    }
}

fn int(o: Object) -> Result<usize, String> {
    match o {
        Object::Int(v) if v >= 0 => Ok(v as usize),
        Object::Long(v) if v >= 0 => Ok(v as usize),
        other => Err(format!("expected a non-negative integer, found {other:?}")),
    }
}

fn dims(o: Object) -> Result<Vec<usize>, String> {
    match o {
        Object::Tuple(v) => v.into_iter().map(int).collect(),
        other => Err(format!("expected a tuple of sizes, found {other:?}")),
    }
}
