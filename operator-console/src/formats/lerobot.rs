//! LeRobotDataset v3.0 (the `lerobot` package's `datasets/utils.py` layout): `meta/info.json`,
//! `meta/stats.json`, `meta/tasks.parquet`, `meta/episodes/chunk-000/file-000.parquet`,
//! `data/chunk-000/file-000.parquet` and one H.264 MP4 per camera under
//! `videos/observation.images.<camera>/chunk-000/file-000.mp4`, every episode one after the
//! other in each file. Vectors are parquet LISTs of float32 (pyarrow reads `list<float>`, which
//! LeRobot's loader casts to its fixed-length feature); state and action are the embodiment's
//! native joints in its order, with its joint names. Image statistics (per channel, pixels
//! scaled to 0..1, shape [3, 1, 1]) are in `meta/stats.json` only, not per episode.

use std::collections::BTreeMap;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use parquet::basic::{ConvertedType, LogicalType, Repetition, Type as Physical};
use parquet::data_type::{ByteArray, ByteArrayType, DoubleType, FloatType, Int64Type};
use parquet::file::metadata::KeyValue;
use parquet::file::properties::WriterProperties;
use parquet::file::reader::FileReader;
use parquet::file::serialized_reader::SerializedFileReader;
use parquet::file::writer::SerializedFileWriter;
use parquet::record::Field;
use parquet::schema::types::Type;
use policy_service::serve::request::Embodiments;
use schemas::embodiment::Embodiment;
use serde_json::{json, Value};

use super::video::{self, VideoWriter};
use super::{io, jpeg_to_rgb, rgb_to_jpeg, tree_bytes, FormatError};
use crate::dataset::{Episode, Frame, Row, SessionReport};

const DATA_FILE: &str = "data/chunk-000/file-000.parquet";
const EPISODES_FILE: &str = "meta/episodes/chunk-000/file-000.parquet";
const TASKS_FILE: &str = "meta/tasks.parquet";
/// LeRobot's check of consecutive timestamps (`tolerance_s`).
pub const TOLERANCE_S: f64 = 1e-4;
/// The grey a camera that had no frame yet at a row is written as.
const NO_FRAME_GREY: u8 = 128;

/// The video feature (and folder) of a camera.
pub fn video_key(camera: &str) -> String {
    format!("observation.images.{camera}")
}

/// One parquet column.
enum Column {
    I64(Vec<i64>),
    F32(Vec<f32>),
    F64(Vec<f64>),
    Str(Vec<String>),
    ListF32(Vec<Vec<f32>>),
    ListF64(Vec<Vec<f64>>),
    ListI64(Vec<Vec<i64>>),
    ListStr(Vec<Vec<String>>),
}

impl Column {
    fn schema(&self, name: &str) -> parquet::errors::Result<Type> {
        let leaf = |n: &str, p: Physical, string: bool| {
            let b = Type::primitive_type_builder(n, p).with_repetition(Repetition::REQUIRED);
            if string {
                b.with_logical_type(Some(LogicalType::String))
                    .with_converted_type(ConvertedType::UTF8)
                    .build()
            } else {
                b.build()
            }
        };
        let list = |p: Physical, string: bool| -> parquet::errors::Result<Type> {
            let element = leaf("element", p, string)?;
            let repeated = Type::group_type_builder("list")
                .with_repetition(Repetition::REPEATED)
                .with_fields(vec![Arc::new(element)])
                .build()?;
            Type::group_type_builder(name)
                .with_repetition(Repetition::REQUIRED)
                .with_logical_type(Some(LogicalType::List))
                .with_converted_type(ConvertedType::LIST)
                .with_fields(vec![Arc::new(repeated)])
                .build()
        };
        match self {
            Column::I64(_) => leaf(name, Physical::INT64, false),
            Column::F32(_) => leaf(name, Physical::FLOAT, false),
            Column::F64(_) => leaf(name, Physical::DOUBLE, false),
            Column::Str(_) => leaf(name, Physical::BYTE_ARRAY, true),
            Column::ListF32(_) => list(Physical::FLOAT, false),
            Column::ListF64(_) => list(Physical::DOUBLE, false),
            Column::ListI64(_) => list(Physical::INT64, false),
            Column::ListStr(_) => list(Physical::BYTE_ARRAY, true),
        }
    }
}

/// Definition and repetition levels of non-empty lists of required elements.
fn levels<T>(rows: &[Vec<T>]) -> (Vec<i16>, Vec<i16>) {
    let mut def = Vec::new();
    let mut rep = Vec::new();
    for r in rows {
        for i in 0..r.len() {
            def.push(1);
            rep.push(i16::from(i > 0));
        }
    }
    (def, rep)
}

/// Writes one table (one row group, uncompressed) to `path`.
fn write_table(
    path: &Path,
    columns: &[(String, Column)],
    metadata: Option<KeyValue>,
) -> Result<(), FormatError> {
    let pq = |e: parquet::errors::ParquetError| FormatError::field(path, "parquet", e);
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(io(dir))?;
    }
    let fields = columns
        .iter()
        .map(|(n, c)| c.schema(n).map(Arc::new))
        .collect::<Result<Vec<_>, _>>()
        .map_err(pq)?;
    let schema = Type::group_type_builder("schema")
        .with_fields(fields)
        .build()
        .map_err(pq)?;
    let props = WriterProperties::builder()
        .set_key_value_metadata(metadata.map(|kv| vec![kv]))
        .build();
    let file = File::create(path).map_err(io(path))?;
    let mut w = SerializedFileWriter::new(file, Arc::new(schema), Arc::new(props)).map_err(pq)?;
    let mut rg = w.next_row_group().map_err(pq)?;
    for (_, column) in columns {
        let mut cw = rg
            .next_column()
            .map_err(pq)?
            .ok_or_else(|| FormatError::field(path, "parquet", "fewer columns than the schema"))?;
        let strings = |v: &[String]| -> Vec<ByteArray> {
            v.iter().map(|s| ByteArray::from(s.as_str())).collect()
        };
        match column {
            Column::I64(v) => cw.typed::<Int64Type>().write_batch(v, None, None),
            Column::F32(v) => cw.typed::<FloatType>().write_batch(v, None, None),
            Column::F64(v) => cw.typed::<DoubleType>().write_batch(v, None, None),
            Column::Str(v) => cw
                .typed::<ByteArrayType>()
                .write_batch(&strings(v), None, None),
            Column::ListF32(rows) => {
                let (d, r) = levels(rows);
                cw.typed::<FloatType>()
                    .write_batch(&rows.concat(), Some(&d), Some(&r))
            }
            Column::ListF64(rows) => {
                let (d, r) = levels(rows);
                cw.typed::<DoubleType>()
                    .write_batch(&rows.concat(), Some(&d), Some(&r))
            }
            Column::ListI64(rows) => {
                let (d, r) = levels(rows);
                cw.typed::<Int64Type>()
                    .write_batch(&rows.concat(), Some(&d), Some(&r))
            }
            Column::ListStr(rows) => {
                let (d, r) = levels(rows);
                cw.typed::<ByteArrayType>().write_batch(
                    &strings(&rows.concat()),
                    Some(&d),
                    Some(&r),
                )
            }
        }
        .map_err(pq)?;
        cw.close().map_err(pq)?;
    }
    rg.close().map_err(pq)?;
    w.close().map_err(pq)?;
    Ok(())
}

/// min, max, mean, std (population) and count of each dimension of `rows`.
fn stats(rows: &[Vec<f64>]) -> BTreeMap<&'static str, Value> {
    let dims = rows.first().map_or(0, Vec::len);
    let n = rows.len().max(1) as f64;
    let (mut min, mut max) = (vec![f64::INFINITY; dims], vec![f64::NEG_INFINITY; dims]);
    let (mut sum, mut sq) = (vec![0.0; dims], vec![0.0; dims]);
    for r in rows {
        for (j, &v) in r.iter().enumerate().take(dims) {
            min[j] = min[j].min(v);
            max[j] = max[j].max(v);
            sum[j] += v;
            sq[j] += v * v;
        }
    }
    let mean: Vec<f64> = sum.iter().map(|s| s / n).collect();
    let std: Vec<f64> = sq
        .iter()
        .zip(&mean)
        .map(|(q, m)| (q / n - m * m).max(0.0).sqrt())
        .collect();
    BTreeMap::from([
        ("min", json!(min)),
        ("max", json!(max)),
        ("mean", json!(mean)),
        ("std", json!(std)),
        ("count", json!([rows.len()])),
    ])
}

/// The numeric per-frame features and their values as f64 rows (for statistics).
fn numeric_features(rows: &[&Row], scalars: &[(&str, Vec<f64>)]) -> Vec<(String, Vec<Vec<f64>>)> {
    let mut out = vec![
        (
            "observation.state".to_string(),
            rows.iter()
                .map(|r| r.state.iter().map(|&v| f64::from(v)).collect())
                .collect(),
        ),
        (
            "action".to_string(),
            rows.iter()
                .map(|r| r.action.iter().map(|&v| f64::from(v)).collect())
                .collect(),
        ),
    ];
    for (name, v) in scalars {
        out.push((name.to_string(), v.iter().map(|&x| vec![x]).collect()));
    }
    out
}

/// Writes `episodes` as a LeRobotDataset under `out`; returns the bytes written.
pub fn write(
    episodes: &[Episode],
    e: &Embodiment,
    fps: u32,
    out: &Path,
) -> Result<u64, FormatError> {
    let mut tasks: Vec<String> = Vec::new();
    let task_of = |tasks: &mut Vec<String>, t: &str| -> i64 {
        match tasks.iter().position(|x| x == t) {
            Some(i) => i as i64,
            None => {
                tasks.push(t.to_string());
                tasks.len() as i64 - 1
            }
        }
    };
    // Per frame columns.
    let (mut ts, mut fi, mut ei, mut idx, mut ti) = (vec![], vec![], vec![], vec![], vec![]);
    let (mut state, mut action) = (vec![], vec![]);
    let mut ep_rows = Vec::new();
    for (n, ep) in episodes.iter().enumerate() {
        let task = task_of(&mut tasks, &ep.instruction);
        let from = idx.len() as i64;
        for (k, row) in ep.rows.iter().enumerate() {
            for (what, v) in [("observation.state", &row.state), ("action", &row.action)] {
                if v.len() != e.dims() {
                    return Err(FormatError::field(
                        &ep.source,
                        what,
                        format!(
                            "tick {}: {} values for {} joints",
                            row.index,
                            v.len(),
                            e.dims()
                        ),
                    ));
                }
            }
            ts.push((k as f64 / f64::from(fps)) as f32);
            fi.push(k as i64);
            ei.push(n as i64);
            idx.push(idx.len() as i64);
            ti.push(task);
            state.push(row.state.clone());
            action.push(row.action.clone());
        }
        ep_rows.push((from, idx.len() as i64, task));
    }
    write_table(
        &out.join(DATA_FILE),
        &[
            ("observation.state".into(), Column::ListF32(state)),
            ("action".into(), Column::ListF32(action)),
            ("timestamp".into(), Column::F32(ts.clone())),
            ("frame_index".into(), Column::I64(fi.clone())),
            ("episode_index".into(), Column::I64(ei.clone())),
            ("index".into(), Column::I64(idx.clone())),
            ("task_index".into(), Column::I64(ti.clone())),
        ],
        None,
    )?;

    let (width, height, pixel_stats) = write_videos(episodes, e, fps, out)?;

    // Episodes table with per-episode statistics, and the dataset's statistics.
    let all_rows: Vec<&Row> = episodes.iter().flat_map(|ep| ep.rows.iter()).collect();
    let scalars = |range: std::ops::Range<usize>| -> Vec<(&'static str, Vec<f64>)> {
        vec![
            (
                "timestamp",
                ts[range.clone()].iter().map(|&v| f64::from(v)).collect(),
            ),
            (
                "frame_index",
                fi[range.clone()].iter().map(|&v| v as f64).collect(),
            ),
            (
                "episode_index",
                ei[range.clone()].iter().map(|&v| v as f64).collect(),
            ),
            (
                "index",
                idx[range.clone()].iter().map(|&v| v as f64).collect(),
            ),
            ("task_index", ti[range].iter().map(|&v| v as f64).collect()),
        ]
    };
    let mut columns: Vec<(String, Column)> = vec![
        (
            "episode_index".into(),
            Column::I64((0..episodes.len() as i64).collect()),
        ),
        (
            "tasks".into(),
            Column::ListStr(
                episodes
                    .iter()
                    .map(|ep| vec![ep.instruction.clone()])
                    .collect(),
            ),
        ),
        (
            "length".into(),
            Column::I64(episodes.iter().map(|ep| ep.rows.len() as i64).collect()),
        ),
        (
            "data/chunk_index".into(),
            Column::I64(vec![0; episodes.len()]),
        ),
        (
            "data/file_index".into(),
            Column::I64(vec![0; episodes.len()]),
        ),
        (
            "dataset_from_index".into(),
            Column::I64(ep_rows.iter().map(|r| r.0).collect()),
        ),
        (
            "dataset_to_index".into(),
            Column::I64(ep_rows.iter().map(|r| r.1).collect()),
        ),
    ];
    for cam in &e.cameras {
        let key = video_key(cam);
        let t = |i: i64| i as f64 / f64::from(fps);
        columns.push((
            format!("videos/{key}/chunk_index"),
            Column::I64(vec![0; episodes.len()]),
        ));
        columns.push((
            format!("videos/{key}/file_index"),
            Column::I64(vec![0; episodes.len()]),
        ));
        columns.push((
            format!("videos/{key}/from_timestamp"),
            Column::F64(ep_rows.iter().map(|r| t(r.0)).collect()),
        ));
        columns.push((
            format!("videos/{key}/to_timestamp"),
            Column::F64(ep_rows.iter().map(|r| t(r.1)).collect()),
        ));
    }
    let per_episode: Vec<Vec<(String, BTreeMap<&str, Value>)>> = ep_rows
        .iter()
        .map(|&(from, to, _)| {
            let range = from as usize..to as usize;
            numeric_features(&all_rows[range.clone()], &scalars(range))
                .into_iter()
                .map(|(name, v)| (name, stats(&v)))
                .collect()
        })
        .collect();
    if let Some(first) = per_episode.first() {
        for (f, (name, _)) in first.iter().enumerate() {
            for stat in ["min", "max", "mean", "std"] {
                let v = per_episode
                    .iter()
                    .map(|ep| {
                        ep[f].1[stat]
                            .as_array()
                            .map(|a| a.iter().filter_map(Value::as_f64).collect())
                            .unwrap_or_default()
                    })
                    .collect();
                columns.push((format!("stats/{name}/{stat}"), Column::ListF64(v)));
            }
            let counts = ep_rows.iter().map(|r| vec![r.1 - r.0]).collect();
            columns.push((format!("stats/{name}/count"), Column::ListI64(counts)));
        }
    }
    columns.push((
        "meta/episodes/chunk_index".into(),
        Column::I64(vec![0; episodes.len()]),
    ));
    columns.push((
        "meta/episodes/file_index".into(),
        Column::I64(vec![0; episodes.len()]),
    ));
    write_table(&out.join(EPISODES_FILE), &columns, None)?;

    // Tasks: the task string is the pandas index, as `pd.read_parquet` restores it.
    let pandas = json!({
        "index_columns": ["task"],
        "column_indexes": [],
        "columns": [
            {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": null},
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64", "metadata": null}
        ],
        "creator": {"library": "operator-console", "version": env!("CARGO_PKG_VERSION")},
        "pandas_version": "2.2.0"
    });
    write_table(
        &out.join(TASKS_FILE),
        &[
            ("task".into(), Column::Str(tasks.clone())),
            (
                "task_index".into(),
                Column::I64((0..tasks.len() as i64).collect()),
            ),
        ],
        Some(KeyValue::new("pandas".into(), pandas.to_string())),
    )?;

    let mut dataset_stats: serde_json::Map<String, Value> =
        numeric_features(&all_rows, &scalars(0..all_rows.len()))
            .into_iter()
            .map(|(name, v)| (name, json!(stats(&v))))
            .collect();
    for (cam, p) in e.cameras.iter().zip(&pixel_stats) {
        dataset_stats.insert(video_key(cam), p.json());
    }
    write_json(&out.join("meta/stats.json"), &Value::Object(dataset_stats))?;
    write_json(
        &out.join("meta/info.json"),
        &info(
            e,
            fps,
            episodes.len(),
            all_rows.len(),
            tasks.len(),
            width,
            height,
        ),
    )?;
    Ok(tree_bytes(out))
}

fn write_json(path: &Path, v: &Value) -> Result<(), FormatError> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(io(dir))?;
    }
    let text = serde_json::to_string_pretty(v).map_err(|e| FormatError::field(path, "json", e))?;
    std::fs::write(path, text).map_err(io(path))
}

/// `meta/info.json`.
fn info(
    e: &Embodiment,
    fps: u32,
    episodes: usize,
    frames: usize,
    tasks: usize,
    width: usize,
    height: usize,
) -> Value {
    let names = e.joint_names();
    let mut features = serde_json::Map::new();
    for key in ["observation.state", "action"] {
        features.insert(
            key.into(),
            json!({"dtype": "float32", "shape": [names.len()], "names": names}),
        );
    }
    for cam in &e.cameras {
        features.insert(
            video_key(cam),
            json!({
                "dtype": "video",
                "shape": [height, width, 3],
                "names": ["height", "width", "channels"],
                "info": {
                    "video.height": height,
                    "video.width": width,
                    "video.codec": "h264",
                    "video.pix_fmt": "yuv420p",
                    "video.is_depth_map": false,
                    "video.fps": fps,
                    "video.channels": 3,
                    "has_audio": false
                }
            }),
        );
    }
    features.insert(
        "timestamp".into(),
        json!({"dtype": "float32", "shape": [1], "names": null}),
    );
    for key in ["frame_index", "episode_index", "index", "task_index"] {
        features.insert(
            key.into(),
            json!({"dtype": "int64", "shape": [1], "names": null}),
        );
    }
    json!({
        "codebase_version": "v3.0",
        "robot_type": e.name,
        "total_episodes": episodes,
        "total_frames": frames,
        "total_tasks": tasks,
        "chunks_size": 1000,
        "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 200,
        "fps": fps,
        "splits": {"train": format!("0:{episodes}")},
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
        "features": features,
    })
}

/// Per-channel pixel statistics of the frames of one camera.
#[derive(Debug, Clone)]
struct PixelStats {
    frames: u64,
    pixels: u64,
    sum: [u64; 3],
    sq: [u64; 3],
    min: [u8; 3],
    max: [u8; 3],
}

impl PixelStats {
    fn new() -> Self {
        PixelStats {
            frames: 0,
            pixels: 0,
            sum: [0; 3],
            sq: [0; 3],
            min: [u8::MAX; 3],
            max: [0; 3],
        }
    }

    /// One frame's statistics.
    fn of(rgb: &[u8]) -> Self {
        let mut s = PixelStats::new();
        for px in rgb.chunks_exact(3) {
            for (c, &v) in px.iter().enumerate() {
                s.sum[c] += u64::from(v);
                s.sq[c] += u64::from(v) * u64::from(v);
                s.min[c] = s.min[c].min(v);
                s.max[c] = s.max[c].max(v);
            }
        }
        s.frames = 1;
        s.pixels = (rgb.len() / 3) as u64;
        s
    }

    fn add(&mut self, o: &PixelStats) {
        self.frames += o.frames;
        self.pixels += o.pixels;
        for c in 0..3 {
            self.sum[c] += o.sum[c];
            self.sq[c] += o.sq[c];
            self.min[c] = self.min[c].min(o.min[c]);
            self.max[c] = self.max[c].max(o.max[c]);
        }
    }

    /// LeRobot's image statistics: per channel, scaled to 0..1, shape [3, 1, 1].
    fn json(&self) -> Value {
        let n = self.pixels.max(1) as f64;
        let per = |f: &dyn Fn(usize) -> f64| -> Value {
            json!((0..3).map(|c| vec![vec![f(c)]]).collect::<Vec<_>>())
        };
        let mean = |c: usize| self.sum[c] as f64 / n / 255.0;
        json!({
            "min": per(&|c| f64::from(self.min[c]) / 255.0),
            "max": per(&|c| f64::from(self.max[c]) / 255.0),
            "mean": per(&mean),
            "std": per(&|c| {
                let m = self.sum[c] as f64 / n;
                (self.sq[c] as f64 / n - m * m).max(0.0).sqrt() / 255.0
            }),
            "count": [self.frames],
        })
    }
}

/// One MP4 per camera, every row a frame, cameras encoded in parallel; returns the frame size
/// and each camera's pixel statistics.
fn write_videos(
    episodes: &[Episode],
    e: &Embodiment,
    fps: u32,
    out: &Path,
) -> Result<(usize, usize, Vec<PixelStats>), FormatError> {
    let first = episodes
        .iter()
        .flat_map(|ep| ep.rows.iter())
        .flat_map(|r| r.frames.iter().flatten())
        .next()
        .ok_or_else(|| {
            FormatError::field(&episodes[0].source, "cameras", "no camera frame at all")
        })?;
    let (width, height, _) = jpeg_to_rgb(&episodes[0].source, "camera frame", &first.jpeg)?;
    let results: Vec<Result<PixelStats, FormatError>> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..e.cameras.len())
            .map(|c| {
                let key = video_key(&e.cameras[c]);
                let path = out.join(format!("videos/{key}/chunk-000/file-000.mp4"));
                let handle = s.spawn(move || camera_video(episodes, c, &path, width, height, fps));
                (key, handle)
            })
            .collect();
        handles
            .into_iter()
            .map(|(key, h)| {
                h.join().unwrap_or_else(|_| {
                    Err(FormatError::field(out, key, "the encoder thread panicked"))
                })
            })
            .collect()
    });
    let stats = results.into_iter().collect::<Result<Vec<_>, _>>()?;
    Ok((width, height, stats))
}

fn camera_video(
    episodes: &[Episode],
    c: usize,
    path: &Path,
    width: usize,
    height: usize,
    fps: u32,
) -> Result<PixelStats, FormatError> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(io(dir))?;
    }
    let mut writer = VideoWriter::create(path, width, height, fps)?;
    let grey = vec![NO_FRAME_GREY; width * height * 3];
    let grey_stats = PixelStats::of(&grey);
    let mut total = PixelStats::new();
    let mut last: Option<(Arc<[u8]>, Vec<u8>, PixelStats)> = None;
    for ep in episodes {
        for row in &ep.rows {
            match row.frames.get(c).and_then(Option::as_ref) {
                None => {
                    writer.push_rgb(&grey)?;
                    total.add(&grey_stats);
                }
                Some(f) => {
                    // Consecutive rows often hold the same frame: decode it once.
                    if !last
                        .as_ref()
                        .is_some_and(|(j, _, _)| Arc::ptr_eq(j, &f.jpeg))
                    {
                        let (w, h, rgb) = jpeg_to_rgb(&ep.source, "camera frame", &f.jpeg)?;
                        if (w, h) != (width, height) {
                            return Err(FormatError::field(
                                &ep.source,
                                format!("camera {c} frame at tick {}", row.index),
                                format!("{w}x{h}, the video is {width}x{height}"),
                            ));
                        }
                        let stats = PixelStats::of(&rgb);
                        last = Some((f.jpeg.clone(), rgb, stats));
                    }
                    if let Some((_, rgb, stats)) = &last {
                        writer.push_rgb(rgb)?;
                        total.add(stats);
                    }
                }
            }
        }
    }
    writer.finish()?;
    Ok(total)
}

/// A parquet file read into columns of record fields.
struct Table {
    path: PathBuf,
    columns: BTreeMap<String, Vec<Field>>,
}

impl Table {
    fn read(path: &Path) -> Result<Self, FormatError> {
        let pq = |e: parquet::errors::ParquetError| FormatError::field(path, "parquet", e);
        let file = File::open(path).map_err(io(path))?;
        let reader = SerializedFileReader::new(file).map_err(pq)?;
        let mut columns: BTreeMap<String, Vec<Field>> = BTreeMap::new();
        for row in reader.get_row_iter(None).map_err(pq)? {
            for (name, field) in row.map_err(pq)?.into_columns() {
                columns.entry(name).or_default().push(field);
            }
        }
        Ok(Table {
            path: path.to_path_buf(),
            columns,
        })
    }

    fn column(&self, name: &str) -> Result<&[Field], FormatError> {
        self.columns
            .get(name)
            .map(Vec::as_slice)
            .ok_or_else(|| FormatError::field(&self.path, name, "missing column"))
    }

    fn i64s(&self, name: &str) -> Result<Vec<i64>, FormatError> {
        self.column(name)?
            .iter()
            .enumerate()
            .map(|(i, f)| {
                scalar(f)
                    .map(|v| v as i64)
                    .ok_or_else(|| self.bad(name, i, f))
            })
            .collect()
    }

    fn f64s(&self, name: &str) -> Result<Vec<f64>, FormatError> {
        self.column(name)?
            .iter()
            .enumerate()
            .map(|(i, f)| scalar(f).ok_or_else(|| self.bad(name, i, f)))
            .collect()
    }

    fn strings(&self, name: &str) -> Result<Vec<String>, FormatError> {
        self.column(name)?
            .iter()
            .enumerate()
            .map(|(i, f)| match f {
                Field::Str(s) => Ok(s.clone()),
                other => Err(self.bad(name, i, other)),
            })
            .collect()
    }

    /// A float32 vector column of `dims` values per row.
    fn vectors(&self, name: &str, dims: usize) -> Result<Vec<Vec<f32>>, FormatError> {
        self.column(name)?
            .iter()
            .enumerate()
            .map(|(i, f)| {
                let Field::ListInternal(list) = f else {
                    return Err(self.bad(name, i, f));
                };
                let v: Vec<f32> = list
                    .elements()
                    .iter()
                    .map(|x| match x {
                        Field::Float(v) => Ok(*v),
                        other => Err(self.bad(name, i, other)),
                    })
                    .collect::<Result<_, _>>()?;
                if v.len() != dims {
                    return Err(FormatError::field(
                        &self.path,
                        name,
                        format!("row {i}: {} values, the feature has {dims}", v.len()),
                    ));
                }
                Ok(v)
            })
            .collect()
    }

    fn bad(&self, name: &str, row: usize, f: &Field) -> FormatError {
        FormatError::field(&self.path, name, format!("row {row}: unexpected value {f}"))
    }
}

fn scalar(f: &Field) -> Option<f64> {
    match f {
        Field::Long(v) => Some(*v as f64),
        Field::Int(v) => Some(f64::from(*v)),
        Field::Float(v) => Some(f64::from(*v)),
        Field::Double(v) => Some(*v),
        _ => None,
    }
}

/// The parquet files of a `chunk-*/file-*.parquet` folder, in order.
fn parquet_files(dir: &Path) -> Result<Vec<PathBuf>, FormatError> {
    let mut out = Vec::new();
    let mut chunks: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(io(dir))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_dir())
        .collect();
    chunks.sort();
    for c in chunks {
        let mut files: Vec<PathBuf> = std::fs::read_dir(&c)
            .map_err(io(&c))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|x| x == "parquet"))
            .collect();
        files.sort();
        out.extend(files);
    }
    if out.is_empty() {
        return Err(FormatError::field(
            dir,
            "parquet",
            "no chunk-*/file-*.parquet files",
        ));
    }
    Ok(out)
}

/// One row of `data/`.
struct DataRow {
    episode: i64,
    frame: i64,
    index: i64,
    task: i64,
    timestamp: f64,
    state: Vec<f32>,
    action: Vec<f32>,
}

/// A folder holds a LeRobotDataset when it has `meta/info.json`.
pub fn is_dataset(dir: &Path) -> bool {
    dir.join("meta/info.json").is_file()
}

/// Reads a LeRobotDataset folder into episodes, one split unit (episodes, report) per dataset
/// episode, mapped through the embodiment its `robot_type` names. Videos must be H.264 (what
/// `export` writes; LeRobot's default AV1 is refused with the file and codec named).
pub fn read(
    dir: &Path,
    embodiments: &Embodiments,
) -> Result<Vec<(Vec<Episode>, SessionReport)>, FormatError> {
    let info_path = dir.join("meta/info.json");
    let text = std::fs::read_to_string(&info_path).map_err(io(&info_path))?;
    let info: Value =
        serde_json::from_str(&text).map_err(|e| FormatError::field(&info_path, "json", e))?;
    let field = |name: &str, msg: &str| FormatError::field(&info_path, name, msg);
    let version = info["codebase_version"].as_str().unwrap_or_default();
    if !version.starts_with("v3") {
        return Err(field(
            "codebase_version",
            &format!("{version:?}: only v3.x is read"),
        ));
    }
    let fps = info["fps"]
        .as_f64()
        .filter(|f| *f > 0.0)
        .ok_or_else(|| field("fps", "missing or not a positive number"))?;
    let robot = info["robot_type"]
        .as_str()
        .ok_or_else(|| field("robot_type", "missing (it names the embodiment)"))?;
    let e = embodiments.get(robot).cloned().ok_or_else(|| {
        field(
            "robot_type",
            &format!(
                "{robot:?} is no known embodiment (known: {})",
                embodiments.names().join(", ")
            ),
        )
    })?;
    for key in ["observation.state", "action"] {
        let f = &info["features"][key];
        let names: Vec<String> = f["names"]
            .as_array()
            .map(|a| {
                a.iter()
                    .filter_map(|n| n.as_str().map(str::to_string))
                    .collect()
            })
            .unwrap_or_default();
        if f["dtype"] != "float32" || f["shape"] != json!([e.dims()]) {
            return Err(field(
                &format!("features.{key}"),
                &format!("{f}: want float32 of shape [{}] ({})", e.dims(), e.name),
            ));
        }
        if names != e.joint_names() {
            return Err(field(
                &format!("features.{key}.names"),
                &format!("{names:?}: not {}'s joints {:?}", e.name, e.joint_names()),
            ));
        }
    }
    for cam in &e.cameras {
        let f = &info["features"][video_key(cam)];
        if f["dtype"] != "video" {
            return Err(field(
                &format!("features.{}", video_key(cam)),
                &format!("{f}: want a video feature for {}'s camera {cam}", e.name),
            ));
        }
    }

    let tasks_path = dir.join(TASKS_FILE);
    let tasks = Table::read(&tasks_path)?;
    let task_col = if tasks.columns.contains_key("task") {
        "task"
    } else {
        "__index_level_0__"
    };
    let task_text: BTreeMap<i64, String> = tasks
        .i64s("task_index")?
        .into_iter()
        .zip(tasks.strings(task_col)?)
        .collect();

    let mut data = Vec::new();
    for p in parquet_files(&dir.join("data"))? {
        data.push(Table::read(&p)?);
    }
    let mut frames: Vec<DataRow> = Vec::new();
    for t in &data {
        let (episode, frame, index, task, timestamp) = (
            t.i64s("episode_index")?,
            t.i64s("frame_index")?,
            t.i64s("index")?,
            t.i64s("task_index")?,
            t.f64s("timestamp")?,
        );
        let state = t.vectors("observation.state", e.dims())?;
        let action = t.vectors("action", e.dims())?;
        for (i, (state, action)) in state.into_iter().zip(action).enumerate() {
            frames.push(DataRow {
                episode: episode[i],
                frame: frame[i],
                index: index[i],
                task: task[i],
                timestamp: timestamp[i],
                state,
                action,
            });
        }
    }
    frames.sort_by_key(|f| f.index);
    let mut by_episode: BTreeMap<i64, Vec<_>> = BTreeMap::new();
    for f in &frames {
        by_episode.entry(f.episode).or_default().push(f);
    }

    let mut episodes_meta = Vec::new();
    for p in parquet_files(&dir.join("meta/episodes"))? {
        episodes_meta.push(Table::read(&p)?);
    }
    let mut out = Vec::new();
    let mut videos: BTreeMap<PathBuf, Vec<Arc<[u8]>>> = BTreeMap::new();
    for meta in &episodes_meta {
        let index = meta.i64s("episode_index")?;
        let length = meta.i64s("length")?;
        let mut cams = Vec::new();
        for cam in &e.cameras {
            let key = video_key(cam);
            cams.push((
                meta.i64s(&format!("videos/{key}/chunk_index"))?,
                meta.i64s(&format!("videos/{key}/file_index"))?,
                meta.f64s(&format!("videos/{key}/from_timestamp"))?,
            ));
        }
        for (m, &ep_index) in index.iter().enumerate() {
            let unit = dir.join(format!("episode {ep_index}"));
            let rows = by_episode.remove(&ep_index).unwrap_or_default();
            if rows.len() as i64 != length[m] {
                return Err(FormatError::field(
                    &meta.path,
                    "length",
                    format!(
                        "episode {ep_index}: {} frames in data/, length says {}",
                        rows.len(),
                        length[m]
                    ),
                ));
            }
            for (k, r) in rows.iter().enumerate() {
                let want = k as f64 / fps;
                if r.frame != k as i64 || (r.timestamp - want).abs() > TOLERANCE_S {
                    return Err(FormatError::field(
                        &data[0].path,
                        "timestamp",
                        format!(
                            "episode {ep_index} frame {k}: frame_index {} at {} s, want {want} s (1/fps apart within {TOLERANCE_S} s)",
                            r.frame, r.timestamp
                        ),
                    ));
                }
            }
            let mut camera_frames: Vec<Vec<Arc<[u8]>>> = Vec::new();
            for (c, cam) in e.cameras.iter().enumerate() {
                let (chunk, file, from) = (cams[c].0[m], cams[c].1[m], cams[c].2[m]);
                let path = dir.join(format!(
                    "videos/{}/chunk-{chunk:03}/file-{file:03}.mp4",
                    video_key(cam)
                ));
                if !videos.contains_key(&path) {
                    let decoded = decode_jpegs(&path, fps)?;
                    videos.insert(path.clone(), decoded);
                }
                let all = &videos[&path];
                let start = (from * fps).round() as usize;
                let slice = all.get(start..start + rows.len()).ok_or_else(|| {
                    FormatError::field(
                        &path,
                        "frames",
                        format!(
                            "episode {ep_index} needs frames {start}..{} of {}",
                            start + rows.len(),
                            all.len()
                        ),
                    )
                })?;
                camera_frames.push(slice.to_vec());
            }
            let mut eps: Vec<Episode> = Vec::new();
            for (k, r) in rows.iter().enumerate() {
                let instruction = task_text.get(&r.task).cloned().ok_or_else(|| {
                    FormatError::field(
                        &tasks_path,
                        "task_index",
                        format!("{} is not in the tasks table", r.task),
                    )
                })?;
                if eps.last().is_none_or(|ep| ep.instruction != instruction) {
                    eps.push(Episode {
                        source: unit.clone(),
                        robot: "dataset".into(),
                        embodiment: e.name.clone(),
                        control_hz: fps as f32,
                        instruction,
                        cameras: e.cameras.clone(),
                        rows: Vec::new(),
                    });
                }
                let stamp_ns = (r.timestamp * 1e9).round() as u64;
                if let Some(ep) = eps.last_mut() {
                    ep.rows.push(Row {
                        index: r.index as usize,
                        stamp_ns,
                        state: r.state.clone(),
                        action: r.action.clone(),
                        frames: camera_frames
                            .iter()
                            .map(|f| {
                                Some(Frame {
                                    stamp_ns,
                                    jpeg: f[k].clone(),
                                })
                            })
                            .collect(),
                    });
                }
            }
            let report = SessionReport {
                file: unit,
                embodiment: e.name.clone(),
                ticks: rows.len(),
                ..SessionReport::default()
            };
            out.push((eps, report));
        }
    }
    if let Some((ep, rows)) = by_episode.iter().next() {
        return Err(FormatError::field(
            &data[0].path,
            "episode_index",
            format!(
                "{} frames of episode {ep} (and {} more episodes) have no row in meta/episodes",
                rows.len(),
                by_episode.len() - 1
            ),
        ));
    }
    Ok(out)
}

/// Every frame of one video as the JPEG a request carries, checked to sit on the 1/fps grid.
fn decode_jpegs(path: &Path, fps: f64) -> Result<Vec<Arc<[u8]>>, FormatError> {
    let mut out = Vec::new();
    let mut bad = None;
    let decoded: Result<(), FormatError> = video::read(path, |i, t, rgb, w, h| {
        if bad.is_none() && (t - i as f64 / fps).abs() > TOLERANCE_S {
            bad = Some((i, t));
        }
        out.push(Arc::from(rgb_to_jpeg(path, "frames", rgb, w, h)?));
        Ok(())
    });
    decoded?;
    if let Some((i, t)) = bad {
        return Err(FormatError::field(
            path,
            "pts",
            format!("frame {i} at {t} s is off the 1/{fps} s grid"),
        ));
    }
    Ok(out)
}
