//! `operator-console eval-open`: a policy scored open loop on recorded sessions.
//!
//! Each chosen tick of a session becomes the request the agent would have sent then (the same
//! [`Recorded::ticks`] the training samples come from: state, each camera's frame at the tick
//! and at the tick before, instruction), sent to a policy service over Zenoh through the client the agent's path uses,
//! with a fixed noise seed per tick so a rerun scores the same. The returned chunk is compared
//! with the commands the session actually executed after that tick: MSE and max error per
//! joint (command units), MSE per horizon step, and gripper open/close agreement. This is the
//! number RDT's own training loop watches (sampled chunks against the demonstrated ones).
//!
//! The self-check (`--self-check`) asks the service again for every chunk the session's agent
//! accepted: the request as the agent recorded it (`rdt/<robot>/request`, its frames from the
//! camera keys by capture stamp, the seed the service echoed). Against the checkpoint that
//! played the session the new chunks equal the recorded ones to numerical noise, which shows
//! that the replay path rebuilds observations exactly; against any other weights they do not.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use policy_service::serve::client::{self, ClientError};
use policy_service::serve::request::{EmbodimentFileError, Embodiments};
use policy_service::serve::{ServeConfig, Service};
use schemas::embodiment::{Embodiment, JointKind};
use schemas::messages::{ActionChunk, InferenceRequest};
use schemas::transport::{free_local_port, ZenohSettings};
use serde::Serialize;
use zenoh::Wait;

use crate::dataset::{DatasetError, Recorded, SessionReport, TickSampling, HORIZON};
use crate::plot::{self, Canvas, PlotError, Rect, Series};
use crate::zenoh_config::{self, ZenohConfigError};

/// Why an open-loop evaluation could not run.
#[derive(Debug, thiserror::Error)]
pub enum EvalOpenError {
    #[error(transparent)]
    Dataset(#[from] DatasetError),
    #[error("{file}: embodiment {name:?} is not known (known: {known})")]
    Embodiment {
        file: PathBuf,
        name: String,
        known: String,
    },
    #[error("{file}: no tick to score (no running ticks with an instruction)")]
    NothingToScore { file: PathBuf },
    #[error("no policy service is live (rdt/policy/*/alive) after {0:?}")]
    NoService(Duration),
    #[error("no request was answered: {0}")]
    NoAnswers(String),
    #[error("{file}: the sessions mix embodiments ({first} and {other})")]
    MixedEmbodiments {
        file: PathBuf,
        first: String,
        other: String,
    },
    #[error(transparent)]
    Plot(#[from] PlotError),
    #[error(transparent)]
    EmbodimentFile(#[from] EmbodimentFileError),
    #[error("finding a free loopback port: {0}")]
    Ports(std::io::Error),
    #[error("starting the policy service: {0}")]
    Policy(String),
    #[error(transparent)]
    Zenoh(#[from] ZenohConfigError),
    #[error("writing {path}: {message}")]
    Write { path: PathBuf, message: String },
}

/// What to score.
#[derive(Debug, Clone)]
pub struct OpenLoopOptions {
    /// Zenoh key of the service(s) to ask (`rdt/policy/<id>/infer` or `rdt/policy/*/infer`).
    pub key: String,
    /// Score every N-th running tick.
    pub every: usize,
    /// Score only ticks of each episode's first this many seconds, where a policy decides
    /// which cube and which arm (`None`: the whole episode).
    pub first_s: Option<f32>,
    pub timeout: Duration,
    /// Writes `eval_open.json`, `horizon.png` and `joints.png` here (when given).
    pub out: Option<PathBuf>,
    /// Also replay every accepted chunk's own request ([`SelfCheck`]).
    pub self_check: bool,
    /// Ask with this instruction instead of each tick's recorded one: a counterfactual that
    /// shows whether the chunks depend on the words (a policy that listens scores worse when
    /// told another cube or arm than the session's). Replays of the self-check keep theirs.
    pub instruction: Option<String>,
}

/// A self-check passes when no value of a replayed chunk is further than this from the
/// recorded one (command units: rad, m, gripper units). The same weights, request and seed
/// give the same chunk; what is left is float summation order (batch composition, threads).
pub const SELF_CHECK_TOLERANCE: f64 = 1e-3;

/// The policy's chunks for the session's own recorded requests against the chunks the agent
/// accepted for them.
#[derive(Debug, Clone, Default, Serialize)]
pub struct SelfCheck {
    /// The model that produced the recorded chunks (the first one's id).
    pub recorded_model_id: String,
    /// Recorded requests asked again and compared.
    pub chunks: usize,
    /// Recorded requests that could not be rebuilt exactly, by reason (not asked).
    pub skipped: BTreeMap<String, usize>,
    /// Requests that got no chunk now, by reason.
    pub failed: BTreeMap<String, usize>,
    /// Replies whose steps, dims or first tick differ from the recorded chunk's.
    pub shape_mismatch: usize,
    /// Largest |replayed - recorded| over every value, command units.
    pub max_abs: f64,
    pub mse: f64,
    pub tolerance: f64,
    pub passed: bool,
}

impl SelfCheck {
    fn add(&mut self, recorded: &ActionChunk, replayed: &ActionChunk, sq: &mut f64, n: &mut u64) {
        let same_shape = (recorded.steps, recorded.dims, recorded.first_tick)
            == (replayed.steps, replayed.dims, replayed.first_tick)
            && recorded.values.len() == replayed.values.len();
        if !same_shape {
            self.shape_mismatch += 1;
            return;
        }
        for (a, b) in recorded.values.iter().zip(&replayed.values) {
            let d = f64::from(a - b);
            *sq += d * d;
            self.max_abs = self.max_abs.max(d.abs());
        }
        *n += recorded.values.len() as u64;
        self.chunks += 1;
    }
}

/// One joint's error over every scored step.
#[derive(Debug, Clone, Serialize)]
pub struct JointError {
    pub joint: String,
    /// Mean squared error in command units.
    pub mse: f64,
    pub max_abs: f64,
}

/// The scores of a policy on the sessions.
#[derive(Debug, Clone, Serialize)]
pub struct OpenLoopReport {
    pub model_id: String,
    pub trained: bool,
    pub embodiment: String,
    pub sessions: Vec<PathBuf>,
    /// [`OpenLoopOptions::instruction`]: the instruction every scored request carried instead
    /// of the recorded one.
    pub instruction: Option<String>,
    /// [`OpenLoopOptions::first_s`]: only ticks of each episode's first this many seconds.
    pub first_s: Option<f32>,
    /// Requests answered with a chunk and scored.
    pub chunks: usize,
    /// Requests that got no chunk, by reason (never silently left out of the scores).
    pub failed: BTreeMap<String, usize>,
    pub joints: Vec<JointError>,
    /// MSE per horizon step in the unified space (each joint's error over its action scale),
    /// over joints and chunks: how the error grows along the chunk.
    pub horizon_mse: Vec<f64>,
    /// MSE over everything, unified space.
    pub mse: f64,
    /// Fraction of gripper steps where the chunk and the executed command agree on open vs
    /// closed (split at the middle of the gripper's range); `None` without grippers.
    pub gripper_agreement: Option<f64>,
    /// With [`OpenLoopOptions::self_check`].
    pub self_check: Option<SelfCheck>,
}

/// Running sums for the scores.
struct Scores {
    sq: Vec<f64>,
    max_abs: Vec<f64>,
    steps: Vec<u64>,
    horizon_sq: Vec<f64>,
    horizon_n: Vec<u64>,
    gripper_agree: u64,
    gripper_n: u64,
}

impl Scores {
    fn new(dof: usize) -> Self {
        Scores {
            sq: vec![0.0; dof],
            max_abs: vec![0.0; dof],
            steps: vec![0; dof],
            horizon_sq: vec![0.0; HORIZON],
            horizon_n: vec![0; HORIZON],
            gripper_agree: 0,
            gripper_n: 0,
        }
    }

    /// Adds one chunk (`steps x dof`, native) against the executed commands.
    fn add(&mut self, e: &Embodiment, predicted: &[f32], executed: &[f32]) {
        let dof = e.joints.len();
        let steps = (predicted.len() / dof).min(HORIZON);
        for s in 0..steps {
            for (j, joint) in e.joints.iter().enumerate() {
                let (p, x) = (predicted[s * dof + j], executed[s * dof + j]);
                let d = f64::from(p - x);
                self.sq[j] += d * d;
                self.max_abs[j] = self.max_abs[j].max(d.abs());
                self.steps[j] += 1;
                let u = d / f64::from(joint.action_scale);
                self.horizon_sq[s] += u * u;
                self.horizon_n[s] += 1;
                if joint.kind == JointKind::Gripper {
                    let (lo, hi) = joint.command_limits();
                    let mid = 0.5 * (lo + hi);
                    self.gripper_n += 1;
                    self.gripper_agree += u64::from((p > mid) == (x > mid));
                }
            }
        }
    }
}

/// Scores the service at `options.key` on every session in `files`; `progress` hears each
/// scored chunk as (done, total).
pub fn run(
    session: &zenoh::Session,
    embodiments: &Embodiments,
    files: &[PathBuf],
    options: &OpenLoopOptions,
    mut progress: impl FnMut(usize, usize),
) -> Result<OpenLoopReport, EvalOpenError> {
    let mut embodiment: Option<std::sync::Arc<Embodiment>> = None;
    let mut work = Vec::new();
    let mut check = SelfCheck {
        tolerance: SELF_CHECK_TOLERANCE,
        ..SelfCheck::default()
    };
    let mut replays = Vec::new();
    for file in files {
        let rec = Recorded::read(file)?;
        let name = rec.embodiment_name().unwrap_or_default().to_string();
        let e = embodiments
            .get(&name)
            .cloned()
            .ok_or_else(|| EvalOpenError::Embodiment {
                file: file.clone(),
                name: name.clone(),
                known: embodiments.names().join(", "),
            })?;
        if let Some(first) = &embodiment {
            if first.name != e.name {
                return Err(EvalOpenError::MixedEmbodiments {
                    file: file.clone(),
                    first: first.name.clone(),
                    other: e.name.clone(),
                });
            }
        }
        let hz = rec.control_hz().unwrap_or(e.control_hz as f32);
        let mut report = SessionReport::default();
        let sampling = TickSampling {
            only_first_s: options.first_s,
            ..TickSampling::every(options.every.max(1))
        };
        let ticks = rec.ticks(&e, hz, sampling, &mut report);
        if ticks.is_empty() {
            return Err(EvalOpenError::NothingToScore { file: file.clone() });
        }
        work.extend(ticks);
        if options.self_check {
            replays.extend(rec.answered_requests(&mut check.skipped));
        }
        embodiment = Some(e);
    }
    let Some(e) = embodiment else {
        return Err(EvalOpenError::NoAnswers("no sessions given".into()));
    };
    wait_for_service(session, options.timeout)?;
    let total = work.len() + replays.len();
    let mut scores = Scores::new(e.joints.len());
    let mut failed: BTreeMap<String, usize> = BTreeMap::new();
    let (mut model_id, mut trained, mut chunks) = (String::new(), false, 0usize);
    let ask = |request: &InferenceRequest, failed: &mut BTreeMap<String, usize>| match client::infer(
        session,
        &options.key,
        request,
        options.timeout,
    ) {
        Ok(answer) if answer.chunk.dims as usize != e.joints.len() => {
            *failed.entry("wrong_dims".into()).or_default() += 1;
            None
        }
        Ok(answer) => Some(answer.chunk),
        Err(err) => {
            *failed.entry(failure_name(&err)).or_default() += 1;
            None
        }
    };
    let mut done = 0;
    for mut tick in work {
        // A fixed seed per tick: the score of a checkpoint is reproducible.
        tick.request.noise_seed = tick.index as u64 + 1;
        if let Some(text) = &options.instruction {
            tick.request.instruction.clone_from(text);
        }
        if let Some(c) = ask(&tick.request, &mut failed) {
            scores.add(&e, &c.values, &tick.executed);
            model_id = c.model_id;
            trained = c.trained;
            chunks += 1;
        }
        done += 1;
        progress(done, total);
    }
    let (mut sq, mut n) = (0.0, 0u64);
    for (request, recorded) in &replays {
        if check.recorded_model_id.is_empty() {
            check.recorded_model_id.clone_from(&recorded.model_id);
        }
        if let Some(c) = ask(request, &mut check.failed) {
            check.add(recorded, &c, &mut sq, &mut n);
        }
        done += 1;
        progress(done, total);
    }
    check.mse = sq / n.max(1) as f64;
    check.passed = check.chunks > 0
        && check.failed.is_empty()
        && check.shape_mismatch == 0
        && check.max_abs <= check.tolerance;
    if chunks == 0 {
        return Err(EvalOpenError::NoAnswers(format!("{failed:?}")));
    }
    let joints: Vec<JointError> = e
        .joints
        .iter()
        .enumerate()
        .map(|(j, joint)| JointError {
            joint: joint.name.clone(),
            mse: scores.sq[j] / scores.steps[j].max(1) as f64,
            max_abs: scores.max_abs[j],
        })
        .collect();
    let horizon_mse: Vec<f64> = scores
        .horizon_sq
        .iter()
        .zip(&scores.horizon_n)
        .map(|(s, n)| s / (*n).max(1) as f64)
        .collect();
    let mse =
        scores.horizon_sq.iter().sum::<f64>() / scores.horizon_n.iter().sum::<u64>().max(1) as f64;
    let report = OpenLoopReport {
        model_id,
        trained,
        embodiment: e.name.clone(),
        sessions: files.to_vec(),
        instruction: options.instruction.clone(),
        first_s: options.first_s,
        chunks,
        failed,
        joints,
        horizon_mse,
        mse,
        gripper_agreement: (scores.gripper_n > 0)
            .then(|| scores.gripper_agree as f64 / scores.gripper_n as f64),
        self_check: options.self_check.then_some(check),
    };
    if let Some(dir) = &options.out {
        write_outputs(&report, dir)?;
    }
    Ok(report)
}

/// [`run`] against a service started here from `serve` on a loopback port (`options.key` is
/// replaced by its key), stopped afterwards.
pub fn run_local(
    mut serve: ServeConfig,
    files: &[PathBuf],
    options: &OpenLoopOptions,
    progress: impl FnMut(usize, usize),
) -> Result<OpenLoopReport, EvalOpenError> {
    let port = free_local_port().map_err(EvalOpenError::Ports)?;
    serve.zenoh = ZenohSettings::loopback(Some(port), &[]);
    let embodiments = Embodiments::load(&serve.embodiments)?;
    let service = Service::start(serve).map_err(|e| EvalOpenError::Policy(e.to_string()))?;
    let options = OpenLoopOptions {
        key: schemas::keys::ANY_POLICY_INFER.into(),
        ..options.clone()
    };
    let result = zenoh_config::open(&ZenohSettings::loopback(None, &[port]))
        .map_err(EvalOpenError::from)
        .and_then(|session| {
            let r = run(&session, &embodiments, files, &options, progress);
            let _ = session.close().wait();
            r
        });
    service.stop();
    result
}

/// Waits until some policy service's liveliness token is visible, so the first request is not
/// lost to routes still being set up.
fn wait_for_service(session: &zenoh::Session, timeout: Duration) -> Result<(), EvalOpenError> {
    let deadline = Instant::now() + timeout;
    loop {
        let live = session
            .liveliness()
            .get(schemas::keys::ANY_POLICY_ALIVE)
            .timeout(Duration::from_millis(500))
            .wait()
            .is_ok_and(|replies| replies.recv().is_ok());
        if live {
            return Ok(());
        }
        if Instant::now() >= deadline {
            return Err(EvalOpenError::NoService(timeout));
        }
        std::thread::sleep(Duration::from_millis(100));
    }
}

fn failure_name(e: &ClientError) -> String {
    match e {
        ClientError::NoReply { .. } => "no_reply".into(),
        ClientError::Refused { reply } => format!("refused_{:?}", reply.kind()).to_lowercase(),
        ClientError::Transport { .. } => "transport".into(),
        ClientError::Decode(_) => "bad_reply".into(),
        ClientError::Zenoh(_) => "zenoh".into(),
    }
}

/// `eval_open.json` and the two plots.
fn write_outputs(report: &OpenLoopReport, dir: &Path) -> Result<(), EvalOpenError> {
    let write_err = |path: &Path, e: &dyn std::fmt::Display| EvalOpenError::Write {
        path: path.to_path_buf(),
        message: e.to_string(),
    };
    std::fs::create_dir_all(dir).map_err(|e| write_err(dir, &e))?;
    let json = dir.join("eval_open.json");
    let text = serde_json::to_vec_pretty(report).map_err(|e| write_err(&json, &e))?;
    std::fs::write(&json, text).map_err(|e| write_err(&json, &e))?;

    let chart = |title: &str, x_label: &str, points: Vec<(f64, f64)>, path: &Path| {
        let mut c = Canvas::new(720, 360, plot::WHITE);
        let area = Rect {
            x: 0,
            y: 0,
            w: 720,
            h: 360,
        };
        plot::line_chart(
            &mut c,
            area,
            title,
            x_label,
            &[Series {
                label: "mse",
                color: plot::BLUE,
                points: &points,
            }],
        );
        c.save_png(path)
    };
    let horizon: Vec<(f64, f64)> = (report.horizon_mse.iter().enumerate())
        .map(|(s, v)| (s as f64, *v))
        .collect();
    chart(
        &format!("{}: MSE per horizon step (unified)", report.model_id),
        "step",
        horizon,
        &dir.join("horizon.png"),
    )?;
    let joints: Vec<(f64, f64)> = (report.joints.iter().enumerate())
        .map(|(j, e)| (j as f64, e.mse))
        .collect();
    chart(
        &format!("{}: MSE per joint (command units)", report.model_id),
        "joint index",
        joints,
        &dir.join("joints.png"),
    )?;
    Ok(())
}

impl std::fmt::Display for OpenLoopReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let weights = if self.trained { "TRAINED" } else { "RANDOM" };
        writeln!(
            f,
            "open loop: {} ({weights}) on {} sessions, {} chunks scored{}",
            self.model_id,
            self.sessions.len(),
            self.chunks,
            if self.failed.is_empty() {
                String::new()
            } else {
                format!(", failed {:?}", self.failed)
            }
        )?;
        if let Some(text) = &self.instruction {
            writeln!(
                f,
                "every request told {text:?} instead of its recorded instruction"
            )?;
        }
        if let Some(s) = self.first_s {
            writeln!(f, "only ticks of each episode's first {s} s")?;
        }
        writeln!(f, "| joint | MSE | max abs error |")?;
        writeln!(f, "|---|---|---|")?;
        for j in &self.joints {
            writeln!(f, "| {} | {:.5} | {:.4} |", j.joint, j.mse, j.max_abs)?;
        }
        let at = |s: usize| self.horizon_mse.get(s).copied().unwrap_or(f64::NAN);
        writeln!(
            f,
            "unified MSE {:.5}; by horizon step: 0 {:.5}, 15 {:.5}, 31 {:.5}, 63 {:.5}",
            self.mse,
            at(0),
            at(15),
            at(31),
            at(63)
        )?;
        match self.gripper_agreement {
            Some(a) => write!(f, "gripper open/close agreement {:.1}%", 100.0 * a)?,
            None => write!(f, "no grippers")?,
        }
        if let Some(c) = &self.self_check {
            write!(
                f,
                "\nself-check {}: {} recorded chunks of {} asked again, max |replayed - recorded| {:.2e} \
                 (tolerance {:.0e}), MSE {:.2e}",
                if c.passed { "PASSED" } else { "FAILED" },
                c.chunks,
                c.recorded_model_id,
                c.max_abs,
                c.tolerance,
                c.mse
            )?;
            for (what, map) in [("not rebuilt", &c.skipped), ("failed", &c.failed)] {
                if !map.is_empty() {
                    write!(f, "; {what} {map:?}")?;
                }
            }
            if c.shape_mismatch > 0 {
                write!(f, "; {} of another shape", c.shape_mismatch)?;
            }
        }
        Ok(())
    }
}
