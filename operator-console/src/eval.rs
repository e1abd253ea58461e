//! `operator-console eval`: a policy, closed loop, through the real stack.
//!
//! One policy service (a `policy.toml`, or the small model with random weights as the baseline)
//! and, per episode, a fresh simulated agent connected to it over loopback Zenoh, with the
//! normal requester, chunk executor and safety filter, recorded like a live session. The episode
//! loop is `collect`'s with [`Driver::Policy`] instead of the scripted expert, so a demonstration
//! and an evaluation episode differ only in who plays. The table follows RDT's Table 3.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use policy_service::serve::{ServeConfig, Service};
use schemas::transport::{free_local_port, ZenohSettings};
use serde::{Deserialize, Serialize};

use robot_agent::sim::scene::Side;
use robot_agent::sim::tasks::Task;
use schemas::embodiment::{Embodiment, JointKind};

use crate::collect::{
    self, CollectError, CollectOptions, Driver, EpisodeOutcome, EpisodeRecord, Execution,
};
use crate::dataset::{DatasetError, Recorded};
use crate::review::seams::{self, SeamReport, SeamSummary};
use crate::review::{self, ReviewError};
use robot_agent::executor::BlendKind;
use robot_agent::safety::InterventionKind;

/// Why an evaluation could not run.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error(transparent)]
    Episodes(#[from] CollectError),
    #[error("finding a free loopback port: {0}")]
    Ports(std::io::Error),
    #[error("starting the policy service: {0}")]
    Policy(String),
    #[error("writing {path}: {message}")]
    Write { path: PathBuf, message: String },
    #[error("reading an episode back: {0}")]
    Episode(#[from] DatasetError),
    #[error("reviewing an episode: {0}")]
    Review(#[from] ReviewError),
    #[error("reading {path}: {message}")]
    Read { path: PathBuf, message: String },
    #[error("{path} was run with other settings than {first}: {this:?} against {theirs:?}; pool evaluations of one policy under one execution")]
    Settings {
        path: PathBuf,
        first: PathBuf,
        this: Box<Settings>,
        theirs: Box<Settings>,
    },
    #[error("no evaluation folders to pool")]
    NoFolders,
    #[error("{task} seed {seed} is in {path} and in an earlier folder: an episode counts once")]
    Duplicate {
        path: PathBuf,
        task: String,
        seed: u64,
    },
}

/// The merge modes `--blend` takes, by their config names.
pub const BLENDS: [(&str, BlendKind); 4] = [
    ("replace", BlendKind::Replace),
    ("crossfade", BlendKind::Crossfade),
    ("ensemble", BlendKind::Ensemble),
    ("rtc", BlendKind::Rtc),
];

/// Where the first episode's plots go (`review --plot` of it: seams.png marks the switches).
pub const PLOTS_DIR: &str = "plots";

/// One row of the table: an instruction's episodes.
#[derive(Debug, Clone, Serialize)]
pub struct EvalRow {
    pub instruction: String,
    pub episodes: usize,
    pub success_pct: f64,
    pub wrong_arm_pct: f64,
    pub wrong_cube_pct: f64,
    pub timed_out_pct: f64,
    /// Median seconds from Start to success, over the successful episodes.
    pub median_time_to_success_s: Option<f64>,
    pub safety_interventions_per_min: f64,
    /// The same by kind (`InterventionKind::reason`), summing to the total: a gripper command
    /// just past its range is clamped as surely as a joint step past its velocity limit, and
    /// the two say different things about a policy.
    pub safety_interventions_per_min_by_kind: BTreeMap<String, f64>,
    pub starved_ticks: u64,
    /// Of the two arms' commanded joint motion, the share of the arm the instruction names
    /// (mean over the episodes, %; lift tasks only): 50 is an instruction-blind policy.
    pub named_arm_motion_pct: Option<f64>,
    /// Chunk switches against inside-chunk motion, pooled over the episodes.
    pub seams: SeamSummary,
}

/// What was evaluated, and how the episodes were played.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Settings {
    pub model_id: String,
    pub trained: bool,
    /// The merge mode the agents ran (`sim` config's when not given) and the latency the
    /// service added to every reply.
    pub blend: String,
    /// The agents' `[requester] margin_ms` when the eval set it (`None`: the sim config's).
    pub request_margin_ms: Option<u64>,
    pub added_latency_ms: f64,
}

/// The whole evaluation.
#[derive(Debug, Clone, Serialize)]
pub struct EvalReport {
    #[serde(flatten)]
    pub settings: Settings,
    pub rows: Vec<EvalRow>,
    /// Every episode of every row, as listed in `index.json`.
    pub episodes: Vec<EpisodeRecord>,
}

/// Runs `episodes` (with [`CollectOptions::driver`] replaced by the started service, its agents'
/// chunk execution changed by `execution`) and writes `eval.json` beside the episodes' MCAP
/// files.
pub fn run(
    mut serve: ServeConfig,
    mut episodes: CollectOptions,
    execution: Execution,
    progress: impl FnMut(&EpisodeRecord),
) -> Result<EvalReport, EvalError> {
    let port = free_local_port().map_err(EvalError::Ports)?;
    serve.zenoh = ZenohSettings::loopback(Some(port), &[]);
    let model_id = serve.model_id();
    let added_latency_ms = serve.batching.added_latency_ms;
    let service = Service::start(serve).map_err(|e| EvalError::Policy(e.to_string()))?;
    let trained = service.status().trained;
    episodes.driver = Driver::Policy {
        port,
        name: model_id.clone(),
        execution,
    };
    let result = collect::run(&episodes, progress);
    service.stop();
    let records = result?;
    let settings = Settings {
        model_id,
        trained,
        blend: execution
            .blend
            .and_then(|b| BLENDS.iter().find(|(_, k)| *k == b))
            .map_or("sim config", |(name, _)| name)
            .to_string(),
        request_margin_ms: execution.request_margin_ms,
        added_latency_ms,
    };
    let report = score(settings, records, &episodes.out, true)?;
    write_json(&episodes.out.join("eval.json"), &report)?;
    Ok(report)
}

/// Scores `records` (their files relative to `dir`) into the report's rows; `plot` writes the
/// first episode's plots.
fn score(
    settings: Settings,
    records: Vec<EpisodeRecord>,
    dir: &Path,
    plot: bool,
) -> Result<EvalReport, EvalError> {
    let shares = records
        .iter()
        .map(|r| named_arm_share(r, dir))
        .collect::<Result<Vec<_>, _>>()?;
    let seams = records
        .iter()
        .enumerate()
        .map(|(i, r)| episode_seams(r, dir, plot && i == 0))
        .collect::<Result<Vec<_>, _>>()?;
    Ok(EvalReport {
        settings,
        rows: rows(&records, &shares, &seams),
        episodes: records,
    })
}

/// An `eval.json` read back: the settings and the episodes (the rows are scored again).
#[derive(Deserialize)]
struct Saved {
    #[serde(flatten)]
    settings: Settings,
    episodes: Vec<EpisodeRecord>,
}

/// Pools finished evaluations of one policy under one execution (`eval` folders run side by
/// side, or one per seed range) into one report, as if one `eval` had run them all. Every
/// episode is scored again from its MCAP as `run` scores it, and its `file` becomes its path
/// from the working directory. Writes `out` (the pooled `eval.json`) when given.
pub fn pool(dirs: &[PathBuf], out: Option<&Path>) -> Result<EvalReport, EvalError> {
    let mut first: Option<(PathBuf, Settings)> = None;
    let mut records: Vec<EpisodeRecord> = Vec::new();
    for dir in dirs {
        let path = dir.join("eval.json");
        let read = |message: String| EvalError::Read {
            path: path.clone(),
            message,
        };
        let text = std::fs::read_to_string(&path).map_err(|e| read(e.to_string()))?;
        let saved: Saved = serde_json::from_str(&text).map_err(|e| read(e.to_string()))?;
        match &first {
            Some((first, theirs)) if *theirs != saved.settings => {
                return Err(EvalError::Settings {
                    path,
                    first: first.clone(),
                    this: Box::new(saved.settings),
                    theirs: Box::new(theirs.clone()),
                })
            }
            Some(_) => {}
            None => first = Some((path.clone(), saved.settings)),
        }
        for mut r in saved.episodes {
            if records.iter().any(|e| e.task == r.task && e.seed == r.seed) {
                return Err(EvalError::Duplicate {
                    path,
                    task: r.task,
                    seed: r.seed,
                });
            }
            r.file = dir.join(&r.file).to_string_lossy().into_owned();
            records.push(r);
        }
    }
    let Some((_, settings)) = first else {
        return Err(EvalError::NoFolders);
    };
    let report = score(settings, records, Path::new(""), false)?;
    if let Some(out) = out {
        write_json(out, &report)?;
    }
    Ok(report)
}

/// The seam metrics of an episode (`review`'s); `plot` also writes its plots to `PLOTS_DIR`.
fn episode_seams(record: &EpisodeRecord, dir: &Path, plot: bool) -> Result<SeamReport, EvalError> {
    let plots = plot.then(|| dir.join(PLOTS_DIR));
    Ok(review::review(&dir.join(&record.file), plots.as_deref())?.seams)
}

/// The named arm's share of both arms' commanded joint motion in an episode (lift tasks).
fn named_arm_share(record: &EpisodeRecord, dir: &Path) -> Result<Option<f64>, EvalError> {
    let Ok(task) = record.task.parse::<Task>() else {
        return Ok(None);
    };
    if task == Task::HandoverRightToLeft {
        return Ok(None);
    }
    let rec = Recorded::read(&dir.join(&record.file))?;
    let Some(embodiment) = rec
        .embodiment_name()
        .and_then(|n| Embodiment::builtin(n).ok())
    else {
        return Ok(None);
    };
    let path = rec.commanded_path();
    let arm = |prefix: &str| -> f64 {
        (embodiment.joints.iter().zip(&path))
            .filter(|(j, _)| j.kind == JointKind::Revolute && j.name.starts_with(prefix))
            .map(|(_, p)| p)
            .sum()
    };
    let (left, right) = (arm("left_"), arm("right_"));
    let named = match task.picker() {
        Side::Left => left,
        Side::Right => right,
    };
    Ok((left + right > 0.0).then(|| named / (left + right)))
}

/// An episode with its named-arm motion share and seams.
type Scored<'a> = (&'a EpisodeRecord, Option<f64>, &'a SeamReport);

/// Per instruction, in first-seen order, then an `all` row.
fn rows(records: &[EpisodeRecord], shares: &[Option<f64>], seams: &[SeamReport]) -> Vec<EvalRow> {
    let mut by: BTreeMap<usize, (String, Vec<Scored<'_>>)> = BTreeMap::new();
    let mut order: Vec<String> = Vec::new();
    for (k, r) in records.iter().enumerate() {
        let i = match order.iter().position(|o| *o == r.instruction) {
            Some(i) => i,
            None => {
                order.push(r.instruction.clone());
                order.len() - 1
            }
        };
        by.entry(i)
            .or_insert_with(|| (r.instruction.clone(), Vec::new()))
            .1
            .push((r, shares.get(k).copied().flatten(), &seams[k]));
    }
    let mut out: Vec<EvalRow> = by.into_values().map(|(i, rs)| row(i, &rs)).collect();
    if out.len() > 1 {
        let all: Vec<Scored<'_>> = records
            .iter()
            .zip(shares)
            .zip(seams)
            .map(|((r, s), m)| (r, *s, m))
            .collect();
        out.push(row("all".into(), &all));
    }
    out
}

fn row(instruction: String, scored: &[Scored<'_>]) -> EvalRow {
    let rs: Vec<&EpisodeRecord> = scored.iter().map(|(r, _, _)| *r).collect();
    let shares: Vec<f64> = scored.iter().filter_map(|(_, s, _)| *s).collect();
    let seam_list: Vec<seams::Seam> = scored
        .iter()
        .flat_map(|(_, _, m)| m.seams.iter().copied())
        .collect();
    let within: Vec<seams::Motion> = scored
        .iter()
        .flat_map(|(_, _, m)| m.within.iter().copied())
        .collect();
    let n = rs.len().max(1) as f64;
    let pct = |o: EpisodeOutcome| 100.0 * rs.iter().filter(|r| r.outcome == o).count() as f64 / n;
    let mut times: Vec<f64> = rs
        .iter()
        .filter(|r| r.success)
        .filter_map(|r| r.time_to_outcome_s)
        .collect();
    times.sort_by(f64::total_cmp);
    let minutes: f64 = rs.iter().map(|r| r.duration_s).sum::<f64>() / 60.0;
    let per_min = |n: u64| {
        if minutes > 0.0 {
            n as f64 / minutes
        } else {
            0.0
        }
    };
    let by_kind = InterventionKind::ALL
        .iter()
        .map(|k| {
            let n = rs
                .iter()
                .map(|r| r.safety_by_kind.get(k.reason()).copied().unwrap_or(0))
                .sum();
            (k.reason().to_string(), per_min(n))
        })
        .collect();
    EvalRow {
        instruction,
        episodes: rs.len(),
        success_pct: pct(EpisodeOutcome::Success),
        wrong_arm_pct: pct(EpisodeOutcome::WrongArm),
        wrong_cube_pct: pct(EpisodeOutcome::WrongCube),
        timed_out_pct: pct(EpisodeOutcome::TimedOut),
        median_time_to_success_s: schemas::stats::nearest_rank(&times, 0.5),
        safety_interventions_per_min: per_min(rs.iter().map(|r| r.safety_interventions).sum()),
        safety_interventions_per_min_by_kind: by_kind,
        starved_ticks: rs.iter().map(|r| r.starved_ticks).sum(),
        named_arm_motion_pct: (!shares.is_empty())
            .then(|| 100.0 * shares.iter().sum::<f64>() / shares.len() as f64),
        seams: seams::summarize(&seam_list, &within),
    }
}

fn write_json(path: &Path, report: &EvalReport) -> Result<(), EvalError> {
    let err = |message: String| EvalError::Write {
        path: path.to_path_buf(),
        message,
    };
    let text = serde_json::to_string_pretty(report).map_err(|e| err(e.to_string()))?;
    std::fs::write(path, text).map_err(|e| err(e.to_string()))
}

impl std::fmt::Display for EvalReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let run = &self.settings;
        let weights = if run.trained { "TRAINED" } else { "RANDOM" };
        let margin = run
            .request_margin_ms
            .map_or_else(|| "sim config".to_string(), |m| format!("{m} ms"));
        writeln!(
            f,
            "eval of {} ({weights} weights), blend {}, request margin {margin}, added latency {} ms",
            run.model_id, run.blend, run.added_latency_ms
        )?;
        writeln!(
            f,
            "| instruction | episodes | success % | wrong arm % | wrong cube % | timed out % | median time to success s | safety interventions / min | of which gripper range / velocity / position / non-finite | starved ticks | named arm % of motion | seam jerk p50 / p99 rad/s^3 | inside-chunk jerk p99 rad/s^3 | seam p99 / inside p99 |"
        )?;
        writeln!(
            f,
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"
        )?;
        for r in &self.rows {
            let t = r
                .median_time_to_success_s
                .map_or_else(|| "-".to_string(), |t| format!("{t:.1}"));
            let arm = r
                .named_arm_motion_pct
                .map_or_else(|| "-".to_string(), |p| format!("{p:.0}"));
            let s = &r.seams;
            let seam = s.seam_jerk_rad_s3.map_or_else(
                || "-".to_string(),
                |t| format!("{:.1} / {:.1}", t.p50, t.p99),
            );
            let inside = s
                .within_jerk_rad_s3
                .map_or_else(|| "-".to_string(), |t| format!("{:.1}", t.p99));
            let ratio = s
                .jerk_p99_ratio
                .map_or_else(|| "-".to_string(), |x| format!("{x:.2}"));
            // In `InterventionKind::ALL`'s order, as the header names them.
            let kinds = InterventionKind::ALL
                .map(|k| {
                    let n = r.safety_interventions_per_min_by_kind.get(k.reason());
                    format!("{:.0}", n.copied().unwrap_or(0.0))
                })
                .join(" / ");
            writeln!(
                f,
                "| {} | {} | {:.0} | {:.0} | {:.0} | {:.0} | {t} | {:.0} | {kinds} | {} | {arm} | {seam} | {inside} | {ratio} |",
                r.instruction,
                r.episodes,
                r.success_pct,
                r.wrong_arm_pct,
                r.wrong_cube_pct,
                r.timed_out_pct,
                r.safety_interventions_per_min,
                r.starved_ticks
            )?;
        }
        Ok(())
    }
}
