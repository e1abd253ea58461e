//! RDT / ALOHA HDF5 (thu-ml/RoboticsDiffusionTransformer `data/hdf5_vla_dataset.py`): one file
//! per episode with `/observations/qpos` (T, 14) in state units, `/action` (T, 14) in command
//! units, and `/observations/images/{cam_high,cam_left_wrist,cam_right_wrist}` holding each
//! frame's JPEG bytes as a zero-padded uint8 row (T, longest), ALOHA's compressed layout, which
//! the official loader reads with `cv2.imdecode(np.frombuffer(row, np.uint8))`. Episodes are
//! grouped in one folder per instruction with `expanded_instruction_gpt-4-turbo.json` beside
//! them, as that loader expects; the simplified and expanded forms repeat the instruction (no
//! language model rewrites it here). A camera with no frame yet at a row is an empty row.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::sync::Arc;

use hdf5::types::VarLenUnicode;
use policy_service::serve::request::Embodiments;
use schemas::embodiment::Embodiment;

use super::{io, tree_bytes, FormatError};
use crate::dataset::{Episode, Frame, Row, SessionReport};

/// The instruction file beside the episodes.
pub const INSTRUCTION_FILE: &str = "expanded_instruction_gpt-4-turbo.json";
/// The embodiment the layout is (two 6-DoF arms with grippers, three cameras).
pub const EMBODIMENT: &str = "agilex_aloha";
/// The layout's camera datasets, by the embodiment's camera names.
const CAMERAS: [(&str, &str); 3] = [
    ("exterior", "cam_high"),
    ("left_wrist", "cam_left_wrist"),
    ("right_wrist", "cam_right_wrist"),
];

fn h5<'a>(file: &'a Path, field: &str) -> impl Fn(hdf5::Error) -> FormatError + 'a {
    let field = field.to_string();
    move |e| FormatError::field(file, field.clone(), e)
}

/// The layout's camera dataset for each of the embodiment's cameras, in its camera order.
fn camera_datasets(e: &Embodiment) -> Result<Vec<&'static str>, FormatError> {
    if e.dims() != 14 {
        return Err(FormatError::field(
            Path::new(&e.name),
            "joints",
            format!("{} joints: the ALOHA HDF5 layout holds 14", e.dims()),
        ));
    }
    e.cameras
        .iter()
        .map(|c| {
            CAMERAS
                .iter()
                .find(|(name, _)| name == c)
                .map(|(_, d)| *d)
                .ok_or_else(|| {
                    FormatError::field(
                        Path::new(&e.name),
                        "cameras",
                        format!(
                            "camera {c:?} has no place in cam_high/cam_left_wrist/cam_right_wrist"
                        ),
                    )
                })
        })
        .collect()
}

/// A folder name for an instruction: lower-case words joined by `_`.
fn task_folder(instruction: &str) -> String {
    let words: Vec<String> = instruction
        .split(|c: char| !c.is_ascii_alphanumeric())
        .filter(|w| !w.is_empty())
        .map(str::to_ascii_lowercase)
        .collect();
    if words.is_empty() {
        "task".into()
    } else {
        words.join("_")
    }
}

/// Writes one HDF5 file per episode under `out/<instruction>/`; returns the bytes written.
pub fn write(
    episodes: &[Episode],
    e: &Embodiment,
    fps: u32,
    out: &Path,
) -> Result<u64, FormatError> {
    let datasets = camera_datasets(e)?;
    // Instruction -> (folder, episodes so far); two instructions never share a folder.
    let mut folders: BTreeMap<String, (PathBuf, usize)> = BTreeMap::new();
    for ep in episodes {
        if !folders.contains_key(&ep.instruction) {
            let base = task_folder(&ep.instruction);
            let mut name = base.clone();
            let mut k = 1;
            while folders.values().any(|(f, _)| f.ends_with(&name)) {
                k += 1;
                name = format!("{base}_{k}");
            }
            folders.insert(ep.instruction.clone(), (out.join(name), 0));
        }
        let Some((folder, n)) = folders.get_mut(&ep.instruction) else {
            continue;
        };
        std::fs::create_dir_all(&*folder).map_err(io(folder))?;
        if *n == 0 {
            let text = serde_json::json!({
                "instruction": ep.instruction,
                "simplified_instruction": [ep.instruction],
                "expanded_instruction": [ep.instruction],
            });
            let path = folder.join(INSTRUCTION_FILE);
            std::fs::write(&path, text.to_string()).map_err(io(&path))?;
        }
        let path = folder.join(format!("episode_{n}.hdf5"));
        *n += 1;
        write_episode(&path, ep, e, fps, &datasets)?;
    }
    Ok(tree_bytes(out))
}

fn write_episode(
    path: &Path,
    ep: &Episode,
    e: &Embodiment,
    fps: u32,
    datasets: &[&str],
) -> Result<(), FormatError> {
    let t = ep.rows.len();
    let dims = e.dims();
    let f = hdf5::File::create(path).map_err(h5(path, "file"))?;
    let obs = f
        .create_group("observations")
        .map_err(h5(path, "observations"))?;
    let states: Vec<&Vec<f32>> = ep.rows.iter().map(|r| &r.state).collect();
    let actions: Vec<&Vec<f32>> = ep.rows.iter().map(|r| &r.action).collect();
    for (name, group, values) in [
        ("observations/qpos", &obs, states),
        ("action", &*f, actions),
    ] {
        let mut flat = Vec::with_capacity(t * dims);
        for (k, v) in values.iter().enumerate() {
            if v.len() != dims {
                return Err(FormatError::field(
                    &ep.source,
                    name,
                    format!(
                        "tick {}: {} values for {dims} joints",
                        ep.rows[k].index,
                        v.len()
                    ),
                ));
            }
            flat.extend_from_slice(v);
        }
        let leaf = name.rsplit('/').next().unwrap_or(name);
        group
            .new_dataset::<f32>()
            .shape((t, dims))
            .create(leaf)
            .and_then(|d| d.write_raw(&flat))
            .map_err(h5(path, name))?;
    }
    let images = obs
        .create_group("images")
        .map_err(h5(path, "observations/images"))?;
    for (c, name) in datasets.iter().enumerate() {
        let frames: Vec<&[u8]> = ep
            .rows
            .iter()
            .map(|r| {
                r.frames
                    .get(c)
                    .and_then(Option::as_ref)
                    .map_or(&[][..], |f| &f.jpeg[..])
            })
            .collect();
        let width = frames.iter().map(|f| f.len()).max().unwrap_or(0).max(1);
        let mut padded = vec![0u8; t * width];
        for (k, f) in frames.iter().enumerate() {
            padded[k * width..k * width + f.len()].copy_from_slice(f);
        }
        images
            .new_dataset::<u8>()
            .chunk((1, width))
            .shape((t, width))
            .create(*name)
            .and_then(|d| d.write_raw(&padded))
            .map_err(h5(path, &format!("observations/images/{name}")))?;
    }
    let text = |name: &str, v: &str| -> Result<(), FormatError> {
        let s = VarLenUnicode::from_str(v).map_err(|e| FormatError::field(path, name, e))?;
        f.new_attr::<VarLenUnicode>()
            .create(name)
            .and_then(|a| a.write_scalar(&s))
            .map_err(h5(path, name))
    };
    text("embodiment", &e.name)?;
    text("instruction", &ep.instruction)?;
    text("source", &ep.source.display().to_string())?;
    f.new_attr::<u32>()
        .create("control_hz")
        .and_then(|a| a.write_scalar(&fps))
        .map_err(h5(path, "control_hz"))?;
    f.new_attr::<bool>()
        .create("compress")
        .and_then(|a| a.write_scalar(&true))
        .map_err(h5(path, "compress"))?;
    Ok(())
}

/// Every `.hdf5` file under `dir`, sorted (the official loader walks the tree the same way).
pub fn episode_files(dir: &Path) -> Result<Vec<PathBuf>, FormatError> {
    let mut out = Vec::new();
    let mut entries: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(io(dir))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .collect();
    entries.sort();
    for p in entries {
        if p.is_dir() {
            out.extend(episode_files(&p)?);
        } else if p.extension().is_some_and(|x| x == "hdf5") {
            out.push(p);
        }
    }
    Ok(out)
}

/// Reads one episode file into an episode mapped through its embodiment (the file's
/// `embodiment` attribute, else the layout's own agilex_aloha) at its `control_hz` (else the
/// embodiment's), with the instruction from the JSON file beside it.
pub fn read(
    path: &Path,
    embodiments: &Embodiments,
) -> Result<(Vec<Episode>, SessionReport), FormatError> {
    let f = hdf5::File::open(path).map_err(h5(path, "file"))?;
    let name = match f.attr("embodiment") {
        Ok(a) => a
            .read_scalar::<VarLenUnicode>()
            .map_err(h5(path, "embodiment"))?
            .as_str()
            .to_string(),
        Err(_) => EMBODIMENT.to_string(),
    };
    let e = embodiments.get(&name).cloned().ok_or_else(|| {
        FormatError::field(
            path,
            "embodiment",
            format!(
                "{name:?} is no known embodiment (known: {})",
                embodiments.names().join(", ")
            ),
        )
    })?;
    let datasets = camera_datasets(&e)?;
    let control_hz = match f.attr("control_hz") {
        Ok(a) => a.read_scalar::<u32>().map_err(h5(path, "control_hz"))? as f32,
        Err(_) => e.control_hz as f32,
    };
    let dims = e.dims();
    let matrix = |name: &str| -> Result<Vec<Vec<f32>>, FormatError> {
        let d = f.dataset(name).map_err(h5(path, name))?;
        let shape = d.shape();
        if shape.len() != 2 || shape[1] != dims {
            return Err(FormatError::field(
                path,
                name,
                format!("shape {shape:?}, want (T, {dims})"),
            ));
        }
        let v = d.read_raw::<f32>().map_err(h5(path, name))?;
        Ok(v.chunks(dims).map(<[f32]>::to_vec).collect())
    };
    let qpos = matrix("observations/qpos")?;
    let action = matrix("action")?;
    if qpos.len() != action.len() || qpos.is_empty() {
        return Err(FormatError::field(
            path,
            "action",
            format!(
                "{} rows against {} of observations/qpos",
                action.len(),
                qpos.len()
            ),
        ));
    }
    let t = qpos.len();
    let mut frames: Vec<Vec<Option<Arc<[u8]>>>> = Vec::new();
    for name in &datasets {
        let field = format!("observations/images/{name}");
        let d = f.dataset(&field).map_err(h5(path, &field))?;
        let shape = d.shape();
        if shape.len() != 2 || shape[0] != t {
            return Err(FormatError::field(
                path,
                &field,
                format!("shape {shape:?}, want ({t}, longest JPEG) uint8"),
            ));
        }
        let raw = d.read_raw::<u8>().map_err(h5(path, &field))?;
        frames.push(
            raw.chunks(shape[1].max(1))
                .map(|row| {
                    // JPEG ends with FF D9: the zero padding after it is not part of the frame.
                    let end = row.iter().rposition(|&b| b != 0).map_or(0, |i| i + 1);
                    (end > 0).then(|| Arc::from(&row[..end]))
                })
                .collect(),
        );
    }
    let instruction = instruction_beside(path)?;
    let step_ns = 1e9 / f64::from(control_hz);
    let rows = (0..t)
        .map(|k| {
            let stamp_ns = (k as f64 * step_ns).round() as u64;
            Row {
                index: k,
                stamp_ns,
                state: qpos[k].clone(),
                action: action[k].clone(),
                frames: frames
                    .iter()
                    .map(|cam| cam[k].clone().map(|jpeg| Frame { stamp_ns, jpeg }))
                    .collect(),
            }
        })
        .collect();
    let report = SessionReport {
        file: path.to_path_buf(),
        embodiment: e.name.clone(),
        ticks: t,
        ..SessionReport::default()
    };
    let episode = Episode {
        source: path.to_path_buf(),
        robot: "dataset".into(),
        embodiment: e.name.clone(),
        control_hz,
        instruction,
        cameras: e.cameras.clone(),
        rows,
    };
    Ok((vec![episode], report))
}

/// The `instruction` of the JSON file beside an episode (the first, if it is a list).
fn instruction_beside(episode: &Path) -> Result<String, FormatError> {
    let path = episode.with_file_name(INSTRUCTION_FILE);
    let text = std::fs::read_to_string(&path).map_err(io(&path))?;
    let v: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| FormatError::field(&path, "json", e))?;
    let s = match &v["instruction"] {
        serde_json::Value::String(s) => Some(s.clone()),
        serde_json::Value::Array(a) => a.first().and_then(|x| x.as_str()).map(str::to_string),
        _ => None,
    };
    s.filter(|s| !s.is_empty())
        .ok_or_else(|| FormatError::field(&path, "instruction", "missing or empty"))
}
