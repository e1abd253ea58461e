//! `operator-console train`: a policy trained on recorded sessions, in the stack that serves it.
//!
//! Sessions become samples through the service's own preprocessing and frozen encoders
//! ([`crate::dataset`]); whole session files are held out for the validation loss; the run
//! itself is `policy_service::train` (official loss, AdamW, EMA, atomic checkpoints, resume).
//! At the end it writes `loss.png` and a `policy.toml` beside the checkpoints that serves the
//! EMA weights with the same encoders, so `demo --policy-config OUT/policy.toml` runs it.

use std::path::{Path, PathBuf};
use std::time::Instant;

use policy_service::rdt::RunnerConfig;
use policy_service::serve::config::{Grounding, LanguageKind, ServeConfig};
use policy_service::train::{self, ModelInit, TrainData, TrainError, TrainOptions, TrainReport};

use crate::dataset::{
    sources, DatasetError, SampleBuilder, SessionReport, SkipReason, TickSampling,
};
use crate::plot::{self, Canvas, PlotError, Rect, Series};

/// Layers of the built-in language encoder the trained policies use (the `small` default).
const LANGUAGE_LAYERS: usize = 2;

/// What `train` is asked to do.
#[derive(Debug, Clone)]
pub struct TrainCommand {
    /// Session files, folders of them, LeRobotDataset folders, or HDF5 episodes (files or
    /// folders); see [`sources`].
    pub data: Vec<PathBuf>,
    pub out: PathBuf,
    /// The model whose encoders and token layout to use: `small` or a `config.json`.
    pub model: String,
    /// Width, depth and heads of the DiT, replacing the model's (the encoders stay).
    pub hidden: Option<usize>,
    pub depth: Option<usize>,
    pub heads: Option<usize>,
    /// Seed of the frozen stand-in encoders (served with the same seed).
    pub encoder_seed: u64,
    /// A frozen vision tower file (e.g. `policy-service designed-tower`) instead of the seeded
    /// random one.
    pub vision_weights: Option<PathBuf>,
    /// A frozen T5 directory (e.g. `policy-service designed-language`) instead of the seeded
    /// built-in language encoder.
    pub language_t5: Option<PathBuf>,
    /// `[vision] ground` for the samples and the written policy.toml.
    pub ground: Grounding,
    pub init: Option<PathBuf>,
    /// Every `val_every_file`-th split unit (session file, dataset episode, HDF5 file) is held
    /// out (0 = none).
    pub val_every_file: usize,
    pub sampling: TickSampling,
    pub options: TrainOptions,
    /// Where the DiT trains: `cpu`, `cuda` or `cuda:<n>` (the frozen encoders run on the CPU
    /// while the dataset is built).
    pub device: String,
}

/// Why training stopped.
#[derive(Debug, thiserror::Error)]
pub enum TrainingError {
    #[error(transparent)]
    Dataset(#[from] DatasetError),
    /// Boxed: a training error is large and every step here returns this type.
    #[error("training: {0}")]
    Train(Box<TrainError>),
    #[error("model config: {0}")]
    Model(String),
    #[error(transparent)]
    Plot(#[from] PlotError),
    #[error("{path}: {source}")]
    Write {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("no training samples: every session was held out or yielded nothing")]
    NoSamples,
    #[error("--device: {0}")]
    Device(#[from] policy_service::serve::model::ModelError),
}

impl From<TrainError> for TrainingError {
    fn from(e: TrainError) -> Self {
        TrainingError::Train(Box::new(e))
    }
}

/// What a run produced.
#[derive(Debug)]
pub struct TrainSummary {
    pub sessions: Vec<SessionReport>,
    pub train_samples: usize,
    pub val_samples: usize,
    pub dataset_seconds: f64,
    pub report: TrainReport,
    pub policy_config: PathBuf,
    pub loss_plot: PathBuf,
}

/// The frozen encoders samples are made with and the policy is served with: each is the seeded
/// stand-in unless a file (tower) or directory (T5) is given.
#[derive(Debug, Clone, Copy)]
pub struct Encoders<'a> {
    pub seed: u64,
    pub vision_weights: Option<&'a Path>,
    pub language_t5: Option<&'a Path>,
    pub ground: Grounding,
}

impl Encoders<'_> {
    /// The seeded stand-ins only.
    pub fn seeded(seed: u64) -> Self {
        Encoders {
            seed,
            vision_weights: None,
            language_t5: None,
            ground: Grounding::None,
        }
    }
}

/// The service config whose encoders the samples are made with (and the policy is served with).
pub fn encoder_config(model: &str, enc: Encoders) -> ServeConfig {
    let mut cfg = ServeConfig::random("train", model);
    cfg.vision.config = Some(policy_service::serve::small::NAME.into());
    match enc.vision_weights {
        Some(w) => cfg.vision.weights = Some(w.to_path_buf()),
        None => cfg.vision.seed = Some(enc.seed),
    }
    cfg.vision.ground = enc.ground;
    match enc.language_t5 {
        Some(dir) => {
            cfg.language.kind = Some(LanguageKind::T5);
            cfg.language.t5 = Some(dir.to_path_buf());
        }
        None => {
            cfg.language.kind = Some(LanguageKind::Builtin);
            cfg.language.layers = Some(LANGUAGE_LAYERS);
            cfg.language.seed = Some(enc.seed);
        }
    }
    cfg
}

impl TrainCommand {
    fn encoders(&self) -> Encoders<'_> {
        Encoders {
            seed: self.encoder_seed,
            vision_weights: self.vision_weights.as_deref(),
            language_t5: self.language_t5.as_deref(),
            ground: self.ground,
        }
    }
}

/// The DiT to train: `model`'s layout with the requested width, depth and heads.
pub fn model_config(cmd: &TrainCommand) -> Result<RunnerConfig, TrainingError> {
    let mut cfg = policy_service::serve::model::runner_config(&cmd.model)
        .map_err(|e| TrainingError::Model(e.to_string()))?;
    if let Some(h) = cmd.hidden {
        cfg.model.hidden_size = h;
    }
    if let Some(d) = cmd.depth {
        cfg.model.depth = d;
    }
    if let Some(n) = cmd.heads {
        cfg.model.num_heads = n;
    }
    if cfg.model.num_heads == 0 || cfg.model.hidden_size % cfg.model.num_heads != 0 {
        return Err(TrainingError::Model(format!(
            "hidden {} is not a multiple of heads {}",
            cfg.model.hidden_size, cfg.model.num_heads
        )));
    }
    Ok(cfg)
}

/// Builds the dataset, trains, and writes the loss plot and the serving config.
pub fn run(cmd: &TrainCommand) -> Result<TrainSummary, TrainingError> {
    // Before the dataset: a device that cannot open should not cost its minutes.
    let device = policy_service::serve::model::open_device(&cmd.device)?;
    let cfg = model_config(cmd)?;
    let serve = encoder_config(&cmd.model, cmd.encoders());
    let started = Instant::now();
    let mut builder = SampleBuilder::new(&serve)?;
    builder.sampling = cmd.sampling;
    let (mut train_set, mut val_set, mut reports) = (Vec::new(), Vec::new(), Vec::new());
    let mut embodiment = None;
    let all = sources(&cmd.data)?;
    let units = all
        .iter()
        .map(|source| builder.source(source))
        .flat_map(|r| match r {
            Ok(units) => units.into_iter().map(Ok).collect::<Vec<_>>(),
            Err(e) => vec![Err(e)],
        });
    for (i, s) in units.enumerate() {
        let s = s?;
        let held_out = cmd.val_every_file > 0 && i % cmd.val_every_file == cmd.val_every_file - 1;
        let note = if s
            .report
            .skipped
            .contains_key(SkipReason::FailedEpisode.name())
        {
            " (failed episode: not a demonstration)"
        } else if held_out {
            " (held out)"
        } else {
            ""
        };
        eprintln!(
            "dataset unit {} ({} sources): {} -> {} samples{note}",
            i + 1,
            all.len(),
            s.report.file.display(),
            s.samples.len(),
        );
        if embodiment.is_none() && !s.samples.is_empty() {
            embodiment = Some(s.report.embodiment.clone());
        }
        if held_out {
            val_set.extend(s.samples);
        } else {
            train_set.extend(s.samples);
        }
        reports.push(s.report);
    }
    if train_set.is_empty() {
        return Err(TrainingError::NoSamples);
    }
    let null = builder.null_conditions(embodiment.as_deref().unwrap_or("agilex_aloha"))?;
    let dataset_seconds = started.elapsed().as_secs_f64();
    let (train_samples, val_samples) = (train_set.len(), val_set.len());
    eprintln!(
        "dataset: {train_samples} training and {val_samples} held-out samples from {} units in {dataset_seconds:.0} s",
        reports.len()
    );
    let data = TrainData {
        train: train_set,
        val: val_set,
        null,
    };
    let init = match &cmd.init {
        Some(w) => ModelInit::Weights(w.clone()),
        None => ModelInit::Random(cmd.options.seed),
    };
    let report = train::train(&cfg, &init, &data, &cmd.options, &device)?;
    let loss_plot = cmd.out.join("loss.png");
    write_loss_plot(&report, &loss_plot)?;
    let checkpoint = report
        .checkpoint
        .clone()
        .ok_or_else(|| TrainingError::Model("the run wrote no checkpoint".into()))?;
    let policy_config = cmd.out.join("policy.toml");
    write_policy_config(&policy_config, &checkpoint, cmd.encoders())?;
    Ok(TrainSummary {
        sessions: reports,
        train_samples,
        val_samples,
        dataset_seconds,
        report,
        policy_config,
        loss_plot,
    })
}

/// A `policy.toml` serving `checkpoint`'s EMA weights with the encoders it was trained on.
pub fn write_policy_config(
    path: &Path,
    checkpoint: &Path,
    enc: Encoders,
) -> Result<(), TrainingError> {
    let absolute =
        |p: &Path| quoted_path(&std::path::absolute(p).unwrap_or_else(|_| p.to_path_buf()));
    let dir = path.parent().unwrap_or(Path::new("."));
    let rel = checkpoint.strip_prefix(dir).unwrap_or(checkpoint);
    let name = dir
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "trained".into());
    let text = format!(
        "# Written by `operator-console train`: the EMA weights of {ckpt}, served with the frozen\n\
         # encoders the policy was trained on (a stand-in's seed or tower file is part of the model).\n\
         service_id = \"{id}\"\n\n\
         [model]\n\
         config = {config}\n\
         weights = {weights}\n\
         model_id = {model_id}\n\n\
         [vision]\n\
         config = \"{vision}\"\n\
         {tower}\n\n\
         [language]\n\
         {language}\n",
        ckpt = quoted_path(rel),
        id = name.replace(|c: char| !c.is_ascii_alphanumeric(), "-"),
        config = quoted_path(&rel.join("config.json")),
        weights = quoted_path(&rel.join("ema/model.safetensors")),
        model_id = quoted(&name),
        vision = policy_service::serve::small::NAME,
        tower = match enc.vision_weights {
            Some(w) => format!("weights = {}", absolute(w)),
            None => format!("seed = {}", enc.seed),
        } + match enc.ground {
            Grounding::None => "",
            Grounding::NamedColour => "\nground = \"named-colour\"",
        },
        language = match enc.language_t5 {
            Some(dir) => format!("kind = \"t5\"\nt5 = {}", absolute(dir)),
            None => format!(
                "kind = \"builtin\"\nlayers = {LANGUAGE_LAYERS}\nseed = {}",
                enc.seed
            ),
        },
    );
    std::fs::write(path, text).map_err(|source| TrainingError::Write {
        path: path.to_path_buf(),
        source,
    })
}

/// `s` as a TOML basic string: quotes, backslashes and control characters escaped, so any
/// path or folder name reads back as written.
fn quoted(s: &str) -> String {
    toml::Value::String(s.to_owned()).to_string()
}

fn quoted_path(p: &Path) -> String {
    quoted(&p.display().to_string())
}

/// Training loss per step and held-out loss, on one chart.
fn write_loss_plot(report: &TrainReport, path: &Path) -> Result<(), TrainingError> {
    let train: Vec<(f64, f64)> = report
        .losses
        .iter()
        .enumerate()
        .map(|(i, &l)| ((report.start_step + i as u64 + 1) as f64, f64::from(l)))
        .collect();
    let val: Vec<(f64, f64)> = report
        .val_losses
        .iter()
        .map(|&(s, l)| (s as f64, f64::from(l)))
        .collect();
    let mut c = Canvas::new(800, 400, plot::WHITE);
    plot::line_chart(
        &mut c,
        Rect {
            x: 0,
            y: 0,
            w: 800,
            h: 400,
        },
        "LOSS",
        "STEP",
        &[
            Series {
                label: "TRAIN",
                color: plot::BLUE,
                points: &train,
            },
            Series {
                label: "HELD OUT (EMA)",
                color: plot::ORANGE,
                points: &val,
            },
        ],
    );
    c.save_png(path)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A device that cannot open fails the run at once, before any session is read (the
    /// data path here does not exist, so reading it first would be a dataset error).
    #[test]
    fn an_unusable_device_fails_before_the_dataset_is_built() {
        let tmp = tempfile::tempdir().unwrap();
        let cmd = |device: &str| TrainCommand {
            data: vec![tmp.path().join("no-such-sessions")],
            out: tmp.path().join("run"),
            model: "small".into(),
            hidden: None,
            depth: None,
            heads: None,
            encoder_seed: 0,
            vision_weights: None,
            language_t5: None,
            ground: Grounding::None,
            init: None,
            val_every_file: 0,
            sampling: TickSampling::every(1),
            options: TrainOptions::new(tmp.path().join("run"), 1, 1),
            device: device.into(),
        };
        let err = run(&cmd("tpu")).unwrap_err();
        assert!(matches!(err, TrainingError::Device(_)), "{err}");
        assert!(err.to_string().contains("tpu"), "{err}");
        if !cfg!(feature = "cuda") {
            let err = run(&cmd("cuda:0")).unwrap_err();
            assert!(err.to_string().contains("`cuda` feature"), "{err}");
        }
        assert!(!tmp.path().join("run").exists());
        assert!(matches!(
            run(&cmd("cpu")).unwrap_err(),
            TrainingError::Dataset(_)
        ));
    }

    /// Folder names with quotes, backslashes and a tab used to make the written file invalid
    /// TOML or point at other paths; every path must read back as the checkpoint's.
    #[test]
    fn the_written_policy_config_reads_back_paths_with_any_characters() {
        let tmp = tempfile::tempdir().unwrap();
        let run = tmp.path().join("run \"q\" \\ x\ty");
        let checkpoint = run.join("checkpoint-10");
        let tower = tmp.path().join("tower \"c\".safetensors");
        let language = tmp.path().join("lang\\dir");
        std::fs::create_dir_all(&checkpoint).unwrap();
        let path = run.join("policy.toml");
        let enc = Encoders {
            seed: 7,
            vision_weights: Some(&tower),
            language_t5: Some(&language),
            ground: Grounding::NamedColour,
        };
        write_policy_config(&path, &checkpoint, enc).unwrap();
        let cfg = ServeConfig::load(&path).unwrap();
        assert_eq!(cfg.vision.ground, Grounding::NamedColour);
        assert_eq!(
            PathBuf::from(&cfg.model.config),
            checkpoint.join("config.json")
        );
        assert_eq!(
            cfg.model.weights,
            Some(checkpoint.join("ema/model.safetensors"))
        );
        assert_eq!(cfg.model.model_id.as_deref(), Some("run \"q\" \\ x\ty"));
        assert_eq!(cfg.vision.weights, Some(tower));
        assert_eq!(cfg.language.t5, Some(language));
        assert_eq!(cfg.language.kind, Some(LanguageKind::T5));
    }
}
