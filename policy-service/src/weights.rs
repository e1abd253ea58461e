//! Weight files and the one strict path that turns them into model tensors, for RDT and for its
//! encoders alike.
//!
//! Official RDT checkpoints are torch zip pickles (`pytorch_model.bin`, bf16); fine-tunes, HF
//! encoder checkpoints (possibly sharded) and our own tools write safetensors. All open as a
//! [`StateDict`]. Modules take their tensors from a [`VarStore`], either through a [`VarPath`]
//! (RDT's modules, which pass an [`Init`] for random weights) or through a candle
//! [`VarBuilder`] ([`VarStore::var_builder`], for modules written against candle-nn, like the
//! encoders). The store records every name and shape asked for, so after a model is built one
//! call ([`VarStore::finish`]) reports *all* missing, unexpected and mis-shaped tensors at once;
//! no model keeps a hand-written list of its tensors. The same construction code, pointed at a
//! random backing, creates seeded random weights in the official layout (`init-weights`), and
//! pointed at a shapes-only backing, lists the tensors a checkpoint must hold.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::fmt::Write as _;
use std::path::Path;
use std::sync::{Mutex, MutexGuard};

use candle_core::{DType, Device, Shape, Tensor};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::VarBuilder;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

/// A weight file that cannot be read, or that does not fit the model.
#[derive(Debug, thiserror::Error)]
pub enum WeightsError {
    #[error("{path}: cannot read weights: {source}")]
    Read {
        path: String,
        #[source]
        source: candle_core::Error,
    },
    #[error("{path}: cannot open: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: not a safetensors file or a torch zip pickle")]
    UnknownFormat { path: String },
    #[error("{path}: the pickle holds no tensors (expected a state dict)")]
    NoTensors { path: String },
    /// The file's tensors do not match what the model expects. Lists every problem.
    #[error("weights {} do not fit the model:{}", .0.origin, describe_mismatch(&.0.missing, &.0.unexpected, &.0.mis_shaped))]
    Mismatch(Box<Mismatch>),
    #[error("tensor `{name}`: {source}")]
    Tensor {
        name: String,
        #[source]
        source: candle_core::Error,
    },
    #[error("{path}: cannot write weights: {source}")]
    Write {
        path: String,
        #[source]
        source: candle_core::Error,
    },
}

/// Every way a weight file failed to fit (see [`WeightsError::Mismatch`]).
#[derive(Debug, Clone)]
pub struct Mismatch {
    pub origin: String,
    pub missing: Vec<String>,
    pub unexpected: Vec<String>,
    /// (name, expected shape, shape in the file)
    pub mis_shaped: Vec<(String, Vec<usize>, Vec<usize>)>,
}

/// Every problem of a [`Mismatch`], one tensor per line under a heading per kind (the one wording
/// of a weight mismatch, also used by the encoders' error).
pub fn describe_mismatch(
    missing: &[String],
    unexpected: &[String],
    mis_shaped: &[(String, Vec<usize>, Vec<usize>)],
) -> String {
    let mut report = String::new();
    let mut section = |title: &str, items: Vec<String>| {
        if !items.is_empty() {
            let _ = write!(report, "\n  {title} ({}):", items.len());
            for i in items {
                let _ = write!(report, "\n    {i}");
            }
        }
    };
    section("missing", missing.to_vec());
    section("unexpected", unexpected.to_vec());
    section(
        "mis-shaped (expected vs file)",
        mis_shaped
            .iter()
            .map(|(n, e, f)| format!("{n}: {e:?} vs {f:?}"))
            .collect(),
    );
    report
}

type Result<T> = std::result::Result<T, WeightsError>;

enum Source {
    Safetensors(candle_core::safetensors::MmapedSafetensors),
    Pth(candle_core::pickle::PthTensors),
    Memory(HashMap<String, Tensor>),
}

/// Named tensors from a file or from memory, optionally restricted to one name prefix.
pub struct StateDict {
    origin: String,
    source: Source,
    /// Only names starting with this are visible, with it stripped.
    prefix: String,
    /// Visible name -> (shape, stored dtype).
    index: BTreeMap<String, (Vec<usize>, DType)>,
}

impl StateDict {
    /// Opens a safetensors file or a torch zip pickle (`pytorch_model.bin`), told apart by their
    /// first bytes. Tensors are read when asked for, not here.
    pub fn open(path: &Path) -> Result<StateDict> {
        let origin = path.display().to_string();
        let mut magic = [0u8; 4];
        {
            use std::io::Read;
            let mut f = std::fs::File::open(path).map_err(|source| WeightsError::Io {
                path: origin.clone(),
                source,
            })?;
            f.read_exact(&mut magic)
                .map_err(|source| WeightsError::Io {
                    path: origin.clone(),
                    source,
                })?;
        }
        if &magic == b"PK\x03\x04" {
            let pth = candle_core::pickle::PthTensors::new(path, None).map_err(|source| {
                WeightsError::Read {
                    path: origin.clone(),
                    source,
                }
            })?;
            let index: BTreeMap<_, _> = pth
                .tensor_infos()
                .iter()
                .map(|(n, ti)| (n.clone(), (ti.layout.dims().to_vec(), ti.dtype)))
                .collect();
            if index.is_empty() {
                return Err(WeightsError::NoTensors { path: origin });
            }
            return Ok(StateDict {
                origin,
                source: Source::Pth(pth),
                prefix: String::new(),
                index,
            });
        }
        // The header length is a little-endian u64 followed by JSON; anything else is not ours.
        let header_len = u64::from_le_bytes([magic[0], magic[1], magic[2], magic[3], 0, 0, 0, 0]);
        if header_len == 0 {
            return Err(WeightsError::UnknownFormat { path: origin });
        }
        match Self::open_safetensors(&[path]) {
            Err(WeightsError::Read { .. }) => Err(WeightsError::UnknownFormat { path: origin }),
            opened => opened,
        }
    }

    /// Opens one or more safetensors files as one dict (e.g. sharded
    /// `model-0000x-of-0000n.safetensors`), memory-mapped.
    pub fn open_safetensors<P: AsRef<Path>>(paths: &[P]) -> Result<StateDict> {
        let origin = paths
            .iter()
            .map(|p| p.as_ref().display().to_string())
            .collect::<Vec<_>>()
            .join(", ");
        // SAFETY: the files are mapped read-only; like every mmap-based loader we rely on them
        // not being truncated or rewritten while the model is being loaded.
        let st = unsafe { candle_core::safetensors::MmapedSafetensors::multi(paths) }.map_err(
            |source| WeightsError::Read {
                path: origin.clone(),
                source,
            },
        )?;
        let mut index = BTreeMap::new();
        for (name, view) in st.tensors() {
            let dtype = DType::try_from(view.dtype()).map_err(|source| WeightsError::Tensor {
                name: name.clone(),
                source,
            })?;
            index.insert(name, (view.shape().to_vec(), dtype));
        }
        Ok(StateDict {
            origin,
            source: Source::Safetensors(st),
            prefix: String::new(),
            index,
        })
    }

    /// Wraps tensors already in memory.
    pub fn from_tensors(origin: impl Into<String>, tensors: HashMap<String, Tensor>) -> StateDict {
        let index = tensors
            .iter()
            .map(|(n, t)| (n.clone(), (t.dims().to_vec(), t.dtype())))
            .collect();
        StateDict {
            origin: origin.into(),
            source: Source::Memory(tensors),
            prefix: String::new(),
            index,
        }
    }

    /// Restricts the view to names starting with `prefix` and strips it (e.g. `weights.` in the
    /// golden files, whose other tensors are inputs and traces).
    pub fn with_prefix(mut self, prefix: &str) -> StateDict {
        self.index = std::mem::take(&mut self.index)
            .into_iter()
            .filter_map(|(n, v)| n.strip_prefix(prefix).map(|s| (s.to_string(), v)))
            .collect();
        self.prefix = format!("{}{prefix}", self.prefix);
        self
    }

    /// Hides the names for which `keep` is false: the parts of a checkpoint that belong to other
    /// models (a full SigLIP's text tower) or to heads the model does not have, so that strict
    /// loading neither uses them nor calls them unexpected.
    pub fn retain(mut self, keep: impl Fn(&str) -> bool) -> StateDict {
        self.index.retain(|name, _| keep(name));
        self
    }

    /// Whether a tensor of this (visible) name is present.
    pub fn contains(&self, name: &str) -> bool {
        self.index.contains_key(name)
    }

    /// Where the tensors come from (for messages).
    pub fn origin(&self) -> &str {
        &self.origin
    }

    /// Visible names with their shapes and stored dtypes.
    pub fn index(&self) -> &BTreeMap<String, (Vec<usize>, DType)> {
        &self.index
    }

    /// Reads one tensor (by visible name) onto the CPU in its stored dtype.
    pub fn tensor(&self, name: &str) -> Result<Tensor> {
        let full = format!("{}{name}", self.prefix);
        let err = |source| WeightsError::Tensor {
            name: full.clone(),
            source,
        };
        if !self.index.contains_key(name) {
            return Err(err(candle_core::Error::Msg("no such tensor".into())));
        }
        match &self.source {
            Source::Safetensors(st) => st.load(&full, &Device::Cpu).map_err(err),
            Source::Pth(p) => p
                .get(&full)
                .map_err(err)?
                .ok_or_else(|| err(candle_core::Error::Msg("no such tensor".into()))),
            Source::Memory(m) => m
                .get(&full)
                .cloned()
                .ok_or_else(|| err(candle_core::Error::Msg("no such tensor".into()))),
        }
    }
}

/// How a tensor is initialised when weights are random.
#[derive(Debug, Clone)]
pub enum Init {
    /// N(0, 1) / sqrt(fan_in): keeps every layer's output O(1), so random models are sensitive
    /// to their inputs (the golden files use the same scheme).
    FanIn(usize),
    /// 0.02 * N(0, 1).
    Bias,
    /// 1 + 0.1 * N(0, 1), for norm weights.
    NormWeight,
    /// A fixed value (the sin-cos position embeddings).
    Value(Tensor),
}

impl Init {
    /// The init of a tensor asked for through a [`VarBuilder`], whose hints are candle's and know
    /// no fan-in: matrices, conv kernels and embedding tables get `FanIn` of all but their first
    /// dimension, vectors named `*.weight` (norm gains) `NormWeight`, other vectors `Bias`.
    pub fn from_shape(name: &str, shape: &[usize]) -> Init {
        match shape {
            [_, rest @ ..] if !rest.is_empty() => {
                Init::FanIn(rest.iter().product::<usize>().max(1))
            }
            _ if name.ends_with(".weight") => Init::NormWeight,
            _ => Init::Bias,
        }
    }
}

struct DictBacking {
    dict: StateDict,
    used: BTreeSet<String>,
    missing: Vec<String>,
    mis_shaped: Vec<(String, Vec<usize>, Vec<usize>)>,
}

struct RandomBacking {
    seed: u64,
    /// Keep what was produced, for writing it out (otherwise the model holds the only copy).
    record: bool,
    produced: Vec<(String, Tensor)>,
}

enum Backing {
    Dict(DictBacking),
    Random(RandomBacking),
    /// Placeholders only, each kept with its name: what the model asks for.
    Shapes(Vec<(String, Tensor)>),
}

/// Where module constructors get their tensors from, with bookkeeping for strictness.
///
/// Behind a mutex rather than a `RefCell` because candle's [`VarBuilder`] backends must be `Sync`.
pub struct VarStore {
    backing: Mutex<Backing>,
    dtype: DType,
    device: Device,
}

impl VarStore {
    fn new(backing: Backing, dtype: DType, device: &Device) -> VarStore {
        VarStore {
            backing: Mutex::new(backing),
            dtype,
            device: device.clone(),
        }
    }

    /// Tensors come from `dict`, converted to `dtype` on `device`.
    pub fn from_dict(dict: StateDict, dtype: DType, device: &Device) -> VarStore {
        Self::new(
            Backing::Dict(DictBacking {
                dict,
                used: BTreeSet::new(),
                missing: Vec::new(),
                mis_shaped: Vec::new(),
            }),
            dtype,
            device,
        )
    }

    /// Tensors are drawn from a generator seeded per tensor name, so the values of a tensor do not
    /// depend on the order modules are built in.
    pub fn random(seed: u64, dtype: DType, device: &Device) -> VarStore {
        Self::random_inner(seed, dtype, device, false)
    }

    /// [`VarStore::random`], also keeping every tensor so [`VarStore::finish`] returns them.
    pub fn random_recorded(seed: u64, dtype: DType, device: &Device) -> VarStore {
        Self::random_inner(seed, dtype, device, true)
    }

    fn random_inner(seed: u64, dtype: DType, device: &Device, record: bool) -> VarStore {
        Self::new(
            Backing::Random(RandomBacking {
                seed,
                record,
                produced: Vec::new(),
            }),
            dtype,
            device,
        )
    }

    /// Hands out placeholders (no memory per tensor) and records them: building a model against
    /// it, then [`VarStore::finish`], lists every tensor a checkpoint of that model must hold.
    /// The placeholders must not be computed with.
    pub fn shapes_only(dtype: DType, device: &Device) -> VarStore {
        Self::new(Backing::Shapes(Vec::new()), dtype, device)
    }

    /// The root path (no prefix).
    pub fn root(&self) -> VarPath<'_> {
        VarPath {
            store: self,
            prefix: String::new(),
        }
    }

    /// A candle [`VarBuilder`] over this store, for modules written against candle-nn. Its
    /// requests are checked and recorded like those through [`VarStore::root`]; random tensors
    /// get [`Init::from_shape`].
    pub fn var_builder(&self) -> VarBuilder<'_> {
        VarBuilder::from_backend(Box::new(Backend(self)), self.dtype, self.device.clone())
    }

    /// The dtype modules are built in.
    pub fn dtype(&self) -> DType {
        self.dtype
    }

    /// The device modules are built on.
    pub fn device(&self) -> &Device {
        &self.device
    }

    fn backing(&self) -> MutexGuard<'_, Backing> {
        // A panic while building leaves nothing half-written that matters here.
        self.backing.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// A tensor of `shape` that takes no memory. Never computed with: `finish` fails whenever
    /// one was handed out for file weights.
    fn placeholder(&self, name: &str, shape: &[usize]) -> Result<Tensor> {
        Tensor::zeros((), self.dtype, &self.device)
            .and_then(|z| z.broadcast_as(shape))
            .map_err(|source| WeightsError::Tensor {
                name: name.to_string(),
                source,
            })
    }

    fn get(&self, name: String, shape: &[usize], init: Init) -> Result<Tensor> {
        let mut backing = self.backing();
        match &mut *backing {
            Backing::Dict(d) => match d.dict.index.get(&name) {
                None => {
                    d.missing.push(name.clone());
                    self.placeholder(&name, shape)
                }
                Some((found, _)) if found.as_slice() != shape => {
                    d.mis_shaped
                        .push((name.clone(), shape.to_vec(), found.clone()));
                    d.used.insert(name.clone());
                    self.placeholder(&name, shape)
                }
                Some(_) => {
                    d.used.insert(name.clone());
                    let t = d.dict.tensor(&name)?;
                    t.to_dtype(self.dtype)
                        .and_then(|t| t.to_device(&self.device))
                        .map_err(|source| WeightsError::Tensor { name, source })
                }
            },
            Backing::Random(r) => {
                let t = random_tensor(r.seed, &name, shape, &init)
                    .and_then(|t| t.to_dtype(self.dtype))
                    .and_then(|t| t.to_device(&self.device))
                    .map_err(|source| WeightsError::Tensor {
                        name: name.clone(),
                        source,
                    })?;
                if r.record {
                    r.produced.push((name, t.clone()));
                }
                Ok(t)
            }
            Backing::Shapes(asked) => {
                let t = self.placeholder(&name, shape)?;
                asked.push((name, t.clone()));
                Ok(t)
            }
        }
    }

    /// Ends construction. For file weights: fails with one error listing every missing,
    /// unexpected and mis-shaped tensor. For recorded random weights: returns them in the order
    /// built; for [`VarStore::shapes_only`], the placeholders (empty otherwise).
    pub fn finish(self) -> Result<Vec<(String, Tensor)>> {
        let backing = self.backing.into_inner().unwrap_or_else(|p| p.into_inner());
        match backing {
            Backing::Random(r) => Ok(r.produced),
            Backing::Shapes(asked) => Ok(asked),
            Backing::Dict(d) => {
                let unexpected: Vec<String> = d
                    .dict
                    .index
                    .keys()
                    .filter(|n| !d.used.contains(*n))
                    .cloned()
                    .collect();
                if d.missing.is_empty() && unexpected.is_empty() && d.mis_shaped.is_empty() {
                    return Ok(Vec::new());
                }
                Err(WeightsError::Mismatch(Box::new(Mismatch {
                    origin: d.dict.origin.clone(),
                    missing: d.missing,
                    unexpected,
                    mis_shaped: d.mis_shaped,
                })))
            }
        }
    }
}

/// The seam to candle-nn: a [`VarBuilder`] backend that asks the store.
struct Backend<'a>(&'a VarStore);

impl SimpleBackend for Backend<'_> {
    fn get(
        &self,
        shape: Shape,
        name: &str,
        _hints: candle_nn::Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        let init = Init::from_shape(name, shape.dims());
        self.0
            .get(name.to_string(), shape.dims(), init)
            .map_err(candle_core::Error::wrap)?
            .to_dtype(dtype)?
            .to_device(dev)
    }

    fn get_unchecked(
        &self,
        name: &str,
        _dtype: DType,
        _dev: &Device,
    ) -> candle_core::Result<Tensor> {
        // Strictness needs the shape a module expects; our modules always give it.
        candle_core::bail!("tensor `{name}` asked for without a shape")
    }

    fn contains_tensor(&self, name: &str) -> bool {
        match &*self.0.backing() {
            Backing::Dict(d) => d.dict.contains(name),
            Backing::Random(_) | Backing::Shapes(_) => false,
        }
    }
}

/// A name prefix inside a [`VarStore`], like a module path in a torch state dict.
#[derive(Clone)]
pub struct VarPath<'a> {
    store: &'a VarStore,
    prefix: String,
}

impl<'a> VarPath<'a> {
    /// The sub-path `prefix.name`.
    pub fn pp(&self, name: impl std::fmt::Display) -> VarPath<'a> {
        let prefix = if self.prefix.is_empty() {
            name.to_string()
        } else {
            format!("{}.{name}", self.prefix)
        };
        VarPath {
            store: self.store,
            prefix,
        }
    }

    /// The tensor `prefix.name` with the given shape.
    pub fn get(&self, name: &str, shape: &[usize], init: Init) -> Result<Tensor> {
        let full = if self.prefix.is_empty() {
            name.to_string()
        } else {
            format!("{}.{name}", self.prefix)
        };
        self.store.get(full, shape, init)
    }

    /// The dtype modules are built in.
    pub fn dtype(&self) -> DType {
        self.store.dtype
    }

    /// The device modules are built on.
    pub fn device(&self) -> &Device {
        &self.store.device
    }
}

/// FNV-1a, to derive a per-tensor seed from its name.
fn name_hash(name: &str) -> u64 {
    let mut h: u64 = 0xcbf29ce484222325;
    for b in name.bytes() {
        h ^= b as u64;
        h = h.wrapping_mul(0x100000001b3);
    }
    h
}

/// Elements drawn per generator; chunks are filled in parallel and each has its own seed, so the
/// values do not depend on the number of threads.
const CHUNK: usize = 1 << 20;

fn random_tensor(
    seed: u64,
    name: &str,
    shape: &[usize],
    init: &Init,
) -> candle_core::Result<Tensor> {
    let (scale, offset) = match init {
        Init::Value(t) => {
            if t.dims() != shape {
                candle_core::bail!("init value has shape {:?}, expected {shape:?}", t.dims());
            }
            return t.to_dtype(DType::F32);
        }
        Init::FanIn(fan_in) => (1.0 / (*fan_in as f32).sqrt(), 0.0),
        Init::Bias => (0.02, 0.0),
        Init::NormWeight => (0.1, 1.0),
    };
    let n: usize = shape.iter().product();
    let mut data = vec![0f32; n];
    let base = seed ^ name_hash(name);
    let fill = |ci: usize, chunk: &mut [f32]| {
        let mut rng = ChaCha8Rng::seed_from_u64(
            base.wrapping_add((ci as u64).wrapping_mul(0x9E3779B97F4A7C15)),
        );
        for v in chunk.iter_mut() {
            let z: f32 = StandardNormal.sample(&mut rng);
            *v = offset + scale * z;
        }
    };
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    if n <= CHUNK || threads == 1 {
        for (ci, chunk) in data.chunks_mut(CHUNK).enumerate() {
            fill(ci, chunk);
        }
    } else {
        let chunks: Vec<(usize, &mut [f32])> = data.chunks_mut(CHUNK).enumerate().collect();
        let per = chunks.len().div_ceil(threads);
        let mut groups: Vec<Vec<(usize, &mut [f32])>> = Vec::new();
        let mut it = chunks.into_iter().peekable();
        while it.peek().is_some() {
            groups.push(it.by_ref().take(per).collect());
        }
        std::thread::scope(|s| {
            for g in groups {
                s.spawn(move || {
                    for (ci, chunk) in g {
                        fill(ci, chunk);
                    }
                });
            }
        });
    }
    Tensor::from_vec(data, shape, &Device::Cpu)
}

/// Writes tensors as a safetensors file (the layout `init-weights` produces).
pub fn save_safetensors(tensors: &[(String, Tensor)], path: &Path) -> Result<()> {
    let map: HashMap<String, Tensor> = tensors.iter().cloned().collect();
    candle_core::safetensors::save(&map, path).map_err(|source| WeightsError::Write {
        path: path.display().to_string(),
        source,
    })
}

/// The `__metadata__` key of a weights file that only runs correctly in one dtype (its value):
/// the designed encoders, whose layer norms rely on anchor channels of +-1e4 that a 16-bit
/// float rounds away.
pub const REQUIRED_DTYPE_KEY: &str = "rdt.required_dtype";

/// [`save_safetensors`] with a [`REQUIRED_DTYPE_KEY`] entry in the file's header.
pub fn save_safetensors_requiring(
    tensors: &[(String, Tensor)],
    path: &Path,
    dtype: DType,
) -> Result<()> {
    let metadata = HashMap::from([(REQUIRED_DTYPE_KEY.to_string(), dtype.as_str().to_string())]);
    safetensors::serialize_to_file(tensors.iter().map(|(n, t)| (n, t)), Some(metadata), path)
        .map_err(|e| WeightsError::Write {
            path: path.display().to_string(),
            source: e.into(),
        })
}

/// The dtype a safetensors file says it must run in ([`REQUIRED_DTYPE_KEY`]), read from its
/// header alone; `None` for files that name none (every official one).
pub fn required_dtype(path: &Path) -> Result<Option<String>> {
    use std::io::Read;
    let unknown = || WeightsError::UnknownFormat {
        path: path.display().to_string(),
    };
    let io = |source| WeightsError::Io {
        path: path.display().to_string(),
        source,
    };
    let mut file = std::fs::File::open(path).map_err(io)?;
    let mut len = [0u8; 8];
    file.read_exact(&mut len).map_err(io)?;
    let len = u64::from_le_bytes(len);
    // safetensors caps its header at 100 MB.
    if len > 100_000_000 {
        return Err(unknown());
    }
    let mut header = vec![0u8; len as usize];
    file.read_exact(&mut header).map_err(io)?;
    let header: serde_json::Value = serde_json::from_slice(&header).map_err(|_| unknown())?;
    Ok(header["__metadata__"][REQUIRED_DTYPE_KEY]
        .as_str()
        .map(str::to_string))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A file that names its dtype says so in its header, and loads like any other.
    #[test]
    fn a_required_dtype_is_read_back_from_the_header() {
        let dir = std::env::temp_dir().join(format!("required-dtype-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let tensors = vec![(
            "w".to_string(),
            Tensor::new(&[1e4f32, 1.0], &Device::Cpu).unwrap(),
        )];
        let (marked, plain) = (dir.join("marked.st"), dir.join("plain.st"));
        save_safetensors_requiring(&tensors, &marked, DType::F32).unwrap();
        save_safetensors(&tensors, &plain).unwrap();
        assert_eq!(required_dtype(&marked).unwrap().as_deref(), Some("f32"));
        assert_eq!(required_dtype(&plain).unwrap(), None);
        let loaded = StateDict::open_safetensors(&[&marked]).unwrap();
        let w = loaded.tensor("w").unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(w, vec![1e4, 1.0]);
        std::fs::write(&plain, b"not a safetensors file").unwrap();
        assert!(matches!(
            required_dtype(&plain),
            Err(WeightsError::UnknownFormat { .. })
        ));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    fn dict(entries: &[(&str, &[usize])]) -> StateDict {
        let m = entries
            .iter()
            .map(|(n, s)| {
                (
                    n.to_string(),
                    Tensor::zeros(*s, DType::F32, &Device::Cpu).unwrap(),
                )
            })
            .collect();
        StateDict::from_tensors("test", m)
    }

    #[test]
    fn strict_loading_lists_every_problem() {
        let vs = VarStore::from_dict(
            dict(&[("a.w", &[2, 3]), ("a.b", &[4]), ("extra", &[1])]),
            DType::F32,
            &Device::Cpu,
        );
        let a = vs.root().pp("a");
        a.get("w", &[2, 3], Init::Bias).unwrap();
        a.get("b", &[3], Init::Bias).unwrap();
        a.get("c", &[3], Init::Bias).unwrap();
        match vs.finish() {
            Err(WeightsError::Mismatch(m)) => {
                assert_eq!(m.missing, vec!["a.c".to_string()]);
                assert_eq!(m.unexpected, vec!["extra".to_string()]);
                assert_eq!(m.mis_shaped, vec![("a.b".to_string(), vec![3], vec![4])]);
                let report = WeightsError::Mismatch(m).to_string();
                assert!(
                    report.contains("a.c") && report.contains("extra") && report.contains("a.b"),
                    "{report}"
                );
            }
            other => panic!("expected a mismatch, got {:?}", other.map(|v| v.len())),
        }
    }

    #[test]
    fn var_builder_requests_are_checked_like_var_paths() {
        let vs = VarStore::from_dict(
            dict(&[("m.w", &[2, 3]), ("m.b", &[4]), ("text.w", &[1])])
                .retain(|n| n.starts_with("m.")),
            DType::F32,
            &Device::Cpu,
        );
        let vb = vs.var_builder().pp("m");
        assert_eq!(vb.get((2, 3), "w").unwrap().dims(), &[2, 3]);
        assert_eq!(
            vb.get(3, "b").unwrap().dims(),
            &[3],
            "a placeholder of the asked shape"
        );
        vb.get(5, "c").unwrap();
        drop(vb);
        match vs.finish() {
            Err(WeightsError::Mismatch(m)) => {
                assert_eq!(m.missing, vec!["m.c".to_string()]);
                assert!(m.unexpected.is_empty(), "text.w is out of scope");
                assert_eq!(m.mis_shaped, vec![("m.b".to_string(), vec![3], vec![4])]);
            }
            other => panic!("expected a mismatch, got {:?}", other.map(|v| v.len())),
        }
    }

    #[test]
    fn shapes_only_lists_what_was_asked_for() {
        let vs = VarStore::shapes_only(DType::F32, &Device::Cpu);
        vs.root()
            .pp("a")
            .get("w", &[1 << 20, 1 << 10], Init::FanIn(1))
            .unwrap();
        vs.var_builder().get(7, "b").unwrap();
        let asked: Vec<_> = vs
            .finish()
            .unwrap()
            .into_iter()
            .map(|(n, t)| (n, t.dims().to_vec()))
            .collect();
        assert_eq!(
            asked,
            vec![
                ("a.w".to_string(), vec![1 << 20, 1 << 10]),
                ("b".to_string(), vec![7])
            ]
        );
    }

    #[test]
    fn exact_fit_passes_and_prefix_strips() {
        let vs = VarStore::from_dict(
            dict(&[("weights.x", &[2]), ("inputs.y", &[3])]).with_prefix("weights."),
            DType::F32,
            &Device::Cpu,
        );
        vs.root().get("x", &[2], Init::Bias).unwrap();
        assert!(vs.finish().unwrap().is_empty());
    }

    #[test]
    fn random_init_is_seeded_per_name() {
        let make = |seed, order: &[&str]| {
            let vs = VarStore::random_recorded(seed, DType::F32, &Device::Cpu);
            for n in order {
                vs.root().get(n, &[CHUNK + 7], Init::FanIn(4)).unwrap();
            }
            let mut v = vs.finish().unwrap();
            v.sort_by(|a, b| a.0.cmp(&b.0));
            v.into_iter()
                .map(|(_, t)| t.to_vec1::<f32>().unwrap())
                .collect::<Vec<_>>()
        };
        let a = make(1, &["p", "q"]);
        assert_eq!(a, make(1, &["q", "p"]));
        assert_ne!(a, make(2, &["p", "q"]));
        assert_ne!(a[0], a[1]);
        // N(0,1)/sqrt(4): the sample std should be close to 0.5.
        let v = &a[0];
        let mean = v.iter().sum::<f32>() / v.len() as f32;
        let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f32>() / v.len() as f32;
        assert!((var.sqrt() - 0.5).abs() < 0.01, "std {}", var.sqrt());
    }
}
