//! `operator-console`: the TUI by default; subcommands for scripts and session files.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::Context as _;
use clap::{Args, Parser, Subcommand};
use operator_console::commands::{Commander, ControlVerb};
use operator_console::foxglove_ws::{self, FoxgloveLive, DEFAULT_ADDR};
use operator_console::record::RecordTarget;
use operator_console::tui::{self, TuiOptions};
use operator_console::zenoh_config::ZenohArgs;
use schemas::shutdown::Shutdown;
use zenoh::Wait;

#[derive(Parser)]
#[command(name = "operator-console", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
    #[command(flatten)]
    tui: TuiArgs,
}

#[derive(Subcommand)]
enum Command {
    /// The whole stack on this machine: simulated robot, policy service (small model with
    /// RANDOM weights unless --policy-config gives real ones) and this console, recorded to
    /// sessions/. Opens the TUI; --headless runs for --duration seconds and prints a summary.
    /// Needs the `demo` cargo feature (on by default).
    Demo(DemoArgs),
    /// Record scripted-expert demonstrations: for each task and seed, the simulated agent in
    /// expert mode through its real control loop, recorded like `record` does to
    /// DIR/<task>_s<seed>.mcap with an `episode` metadata record, and DIR/index.json. Real time
    /// at the control rate. Needs the `demo` cargo feature (on by default).
    Collect(CollectArgs),
    /// Send an instruction to a robot and exit once an agent has received it.
    Send(SendArgs),
    /// Send a mode change (start, pause, resume, stop, estop, reset, home) to a robot.
    Control(ControlArgs),
    /// Record a robot's session (and the policy services') to MCAP until Ctrl-C or --duration.
    Record(RecordArgs),
    /// Rewrite a recording that was cut short (killed recorder) with a summary and indexes.
    Repair(RepairArgs),
    /// Summarise a recording: topics, instructions, chunk round trips, safety, drops; PNG plots.
    Review(ReviewArgs),
    /// Republish a recording with the recorded timing (under <robot>-replay, without its
    /// controls and instructions, unless asked).
    Replay(ReplayArgs),
    /// Measure recorder throughput at a bimanual robot's load and multiples of it.
    BenchRecord(BenchRecordArgs),
    /// Train a policy on recorded sessions (from `collect` or live ones with commands) or on
    /// LeRobotDataset / RDT HDF5 datasets: the
    /// official RDT objective in candle on frozen encoders, EMA, checkpoints that `serve` and
    /// `demo --policy-config OUT/policy.toml` load; resumes from OUT's latest checkpoint.
    /// Needs the `demo` cargo feature.
    Train(TrainArgs),
    /// Evaluate a policy closed loop through the real stack: per instruction N episodes on held-out
    /// seeds, each a fresh sim agent on one policy service over Zenoh, recorded to OUT; prints
    /// success / wrong arm / wrong cube / time / safety table and writes OUT/eval.json. Without
    /// --policy-config it evaluates the small model with random weights (the baseline row).
    /// Needs the `demo` cargo feature.
    Eval(EvalArgs),
    /// Pool finished `eval` folders of one policy under one execution (seed ranges or task
    /// groups run side by side) into one table, as if one `eval` had run them all: every
    /// episode is scored again from its MCAP. --out writes the pooled eval.json. Needs the
    /// `demo` cargo feature.
    EvalReport(EvalReportArgs),
    /// Score a policy open loop on recorded sessions: each chosen tick's observation (frames,
    /// state, instruction) is sent to a policy service over Zenoh as the agent would send it,
    /// and the chunk is compared with the commands the session executed next (MSE and max
    /// error per joint, MSE per horizon step, gripper agreement); prints a table, writes
    /// OUT/eval_open.json, horizon.png and joints.png. With --self-check it also asks again for
    /// every chunk the session's agent accepted and compares the answers with the recorded
    /// chunks: against the checkpoint that recorded the session they agree (exit status 1 when
    /// they do not). Needs the `demo` cargo feature.
    EvalOpen(EvalOpenArgs),
    /// Export recorded sessions as a dataset: `lerobot` writes a LeRobotDataset v3.0 folder
    /// (parquet tables, one H.264 MP4 per camera), `hdf5` the RDT / ALOHA layout (one file per
    /// episode with JPEG frames, the instruction JSON beside it). One row per control tick with
    /// each camera's nearest earlier frame; prints how far that moved frames, and the speed.
    /// `train --data` reads both back. Needs the `demo` cargo feature.
    Export(ExportArgs),
    /// Measure export speed on sessions: reading and resampling them (the baseline), then the
    /// LeRobotDataset and HDF5 exports into a temporary folder; frames/s, MB/s and multiples of
    /// real time. Needs the `demo` cargo feature.
    BenchExport(BenchExportArgs),
}

#[derive(Args)]
#[cfg_attr(not(feature = "demo"), allow(dead_code))]
struct BenchExportArgs {
    /// Session files, or folders of `.mcap` sessions.
    #[arg(value_name = "SESSION", num_args = 1.., required = true)]
    sessions: Vec<PathBuf>,
    /// Folder for the exports (default: the system temp folder); removed after each row.
    #[arg(long, value_name = "DIR")]
    dir: Option<PathBuf>,
    /// One JSON object per row instead of the table.
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
#[cfg_attr(not(feature = "demo"), allow(dead_code))]
struct ExportArgs {
    /// Session files, or folders of `.mcap` sessions (one embodiment). Failed episodes are
    /// left out and listed.
    #[arg(value_name = "SESSION", num_args = 1.., required = true)]
    sessions: Vec<PathBuf>,
    /// lerobot (LeRobotDataset v3.0) or hdf5 (RDT / ALOHA episodes).
    #[arg(long, value_parser = ["lerobot", "hdf5"])]
    format: String,
    /// Output folder (created; must be empty).
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
    /// Embodiment files besides the built-in ones.
    #[arg(long, value_name = "FILE")]
    embodiment: Vec<PathBuf>,
    /// The report as one JSON object.
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
#[cfg_attr(not(feature = "demo"), allow(dead_code))]
struct EvalOpenArgs {
    /// Session files, or folders of `.mcap` sessions (one embodiment).
    #[arg(value_name = "SESSION", num_args = 1.., required = true)]
    sessions: Vec<PathBuf>,
    /// Start this policy.toml here on a loopback port and score it (instead of --policy).
    #[arg(long, value_name = "FILE", conflicts_with = "policy")]
    policy_config: Option<PathBuf>,
    /// Score a running service: its id, or `any` (reached through --connect).
    #[arg(long, value_name = "SERVICE", default_value = "any")]
    policy: String,
    /// Score every N-th running tick.
    #[arg(long, value_name = "N", default_value_t = 8)]
    every: usize,
    /// Score only ticks of each episode's first S seconds: where the policy decides which cube
    /// and which arm (with --instruction, whether the words steer that decision).
    #[arg(long, value_name = "S", value_parser = seconds_arg)]
    first_s: Option<f32>,
    /// Per-request timeout, and how long to wait for a service to appear.
    #[arg(long, value_name = "SECONDS", default_value_t = 10.0)]
    timeout_s: f64,
    /// Embodiment files besides the built-in ones.
    #[arg(long, value_name = "FILE")]
    embodiment: Vec<PathBuf>,
    /// Output directory: eval_open.json, horizon.png, joints.png.
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
    /// Replay every recorded request the agent got a chunk for (rdt/<robot>/request, the seed
    /// the service echoed) and compare the new chunks with the recorded ones: near zero when
    /// the policy is the checkpoint that recorded the session. Fails (exit status 1) otherwise.
    #[arg(long)]
    self_check: bool,
    /// Ask every scored tick with this instruction instead of the recorded one: whether the
    /// policy listens (its error should rise when told another cube or arm than the session's).
    #[arg(long, value_name = "TEXT")]
    instruction: Option<String>,
    #[command(flatten)]
    zenoh: ZenohArgs,
}

#[derive(Args)]
struct EvalArgs {
    /// The policy to evaluate (e.g. a `train` run's policy.toml); default: random weights.
    #[arg(long, value_name = "FILE")]
    policy_config: Option<PathBuf>,
    /// `all` or comma-separated task names.
    #[arg(long, default_value = "all")]
    tasks: String,
    #[arg(long, value_name = "N", default_value_t = 20)]
    episodes_per_task: u64,
    /// Episode i of each task uses seed S + i (far from collect's default seeds).
    #[arg(long, value_name = "S", default_value_t = 1_000_000)]
    seed_base: u64,
    /// Output directory: one MCAP per episode, index.json, eval.json.
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
    /// Camera resolution (the same as the demonstrations the policy was trained on).
    #[arg(long, default_value_t = 320)]
    width: u32,
    #[arg(long, default_value_t = 240)]
    height: u32,
    /// Seconds before an episode that has not succeeded ends as timed_out.
    #[arg(long, value_name = "SECONDS", default_value_t = 20.0)]
    time_limit_s: f64,
    /// The agents' merge mode (default: the sim config's); `rtc` sends the queue as a committed
    /// prefix that the policy continues.
    #[arg(long, value_parser = ["replace", "crossfade", "ensemble", "rtc"])]
    blend: Option<String>,
    /// The agents' request margin (ms; default: the sim config's 1800): a new chunk is asked
    /// for once the queue holds less than RTT p95 + margin, so a larger margin replans sooner.
    #[arg(long, value_name = "MS")]
    request_margin_ms: Option<u64>,
    /// Latency the policy service adds to every reply (ms), as a slower model or link would.
    #[arg(long, value_name = "MS", default_value_t = 0.0)]
    added_latency_ms: f64,
}

#[derive(Args)]
#[cfg_attr(not(feature = "demo"), allow(dead_code))]
struct EvalReportArgs {
    /// `eval --out` folders (each with its eval.json and episode files).
    #[arg(value_name = "DIR", num_args = 1.., required = true)]
    dirs: Vec<PathBuf>,
    /// Write the pooled report (settings, rows, every episode with its path) here.
    #[arg(long, value_name = "FILE")]
    out: Option<PathBuf>,
}

/// `train --ground`: see `[vision] ground` in the service config.
#[derive(Clone, Copy, Debug, clap::ValueEnum)]
enum GroundArg {
    None,
    NamedColour,
}

#[derive(Args)]
struct TrainArgs {
    /// Session files or folders of `.mcap` sessions, LeRobotDataset v3.0 folders (with
    /// meta/info.json), `.hdf5` episodes or folders of them (RDT / ALOHA layout); all go through
    /// the same sample path. `operator-console export` writes both dataset formats.
    #[arg(long, value_name = "PATH", num_args = 1.., required = true)]
    data: Vec<PathBuf>,
    /// Run folder: checkpoints, metrics.jsonl, loss.png, policy.toml.
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
    /// Encoders and token layout: `small` or a config.json.
    #[arg(long, default_value = "small")]
    model: String,
    /// DiT width (default: the model's).
    #[arg(long)]
    hidden: Option<usize>,
    /// DiT blocks (default: the model's).
    #[arg(long)]
    depth: Option<usize>,
    /// Attention heads (default: the model's).
    #[arg(long)]
    heads: Option<usize>,
    /// Seed of the frozen stand-in encoders; the written policy.toml serves with it.
    #[arg(long, default_value_t = 7)]
    encoder_seed: u64,
    /// A frozen vision tower file instead of the seeded random one (`policy-service
    /// designed-tower` writes ones whose features keep colour and place); policy.toml serves it.
    #[arg(long, value_name = "FILE")]
    vision_weights: Option<PathBuf>,
    /// A frozen T5 directory instead of the seeded built-in language encoder (`policy-service
    /// designed-language` writes one whose tokens state the colour, arm and action words);
    /// policy.toml serves it.
    #[arg(long, value_name = "DIR")]
    language_t5: Option<PathBuf>,
    /// Ground the tower's tokens in the instruction: `named-colour` moves the named cube's
    /// colour channels of a `designed-tower --design centroids-only` tower first, so the DiT
    /// need not bind the colour word itself; policy.toml serves the same.
    #[arg(long, value_enum, default_value_t = GroundArg::None)]
    ground: GroundArg,
    /// Fine-tune from these weights (a checkpoint or official RDT file) instead of a random start.
    #[arg(long, value_name = "WEIGHTS")]
    init: Option<PathBuf>,
    /// Optimizer steps of the whole run.
    #[arg(long, default_value_t = 2000)]
    steps: u64,
    #[arg(long, default_value_t = 32)]
    batch: usize,
    /// Peak learning rate (official fine-tuning: 1e-4).
    #[arg(long, default_value_t = 1e-4)]
    lr: f64,
    #[arg(long, default_value_t = 100)]
    warmup: u64,
    /// Decay after warm-up: constant or cosine.
    #[arg(long, default_value = "cosine")]
    decay: String,
    /// Hold out every N-th split unit (a session, a dataset episode, an HDF5 file) for the
    /// validation loss (0 = none).
    #[arg(long, default_value_t = 10)]
    val_every_file: usize,
    /// Held-out loss every N steps.
    #[arg(long, default_value_t = 200)]
    val_every: u64,
    /// Checkpoint every N steps (a kill loses at most this many).
    #[arg(long, default_value_t = 200)]
    checkpoint_every: u64,
    /// Keep every N-th recorded tick as a sample.
    #[arg(long, default_value_t = 1)]
    stride: usize,
    /// Besides, keep every tick of each episode's first S seconds, where the policy decides
    /// which cube and which arm (the stride would thin that short stretch like the rest).
    #[arg(long, default_value_t = 0.0, value_name = "S", value_parser = seconds_arg)]
    dense_first_s: f32,
    /// Keep only ticks of each episode's first S seconds: a fine-tuning pass on the decision
    /// alone, where the instruction is the only cue (later ticks show the target in the motion).
    #[arg(long, value_name = "S", value_parser = seconds_arg)]
    only_first_s: Option<f32>,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Start over even if OUT has a checkpoint.
    #[arg(long)]
    no_resume: bool,
    /// Stop after this many steps of this invocation (resume continues the schedule).
    #[arg(long)]
    stop_after: Option<u64>,
    /// Where the DiT trains: cpu, cuda or cuda:<n> (CUDA needs `--features cuda`).
    #[arg(long, default_value = "cpu")]
    device: String,
}

#[derive(Args)]
struct RecordArgs {
    #[arg(long)]
    robot: String,
    /// The MCAP file to create (never overwritten).
    #[arg(long, value_name = "FILE")]
    out: PathBuf,
    /// Stop after this many seconds (default: until Ctrl-C or SIGTERM).
    #[arg(long, value_name = "SECONDS")]
    duration: Option<f64>,
    /// Extra session metadata, e.g. `--meta operator=ana` (repeatable).
    #[arg(long, value_name = "KEY=VALUE", value_parser = parse_key_value)]
    meta: Vec<(String, String)>,
    #[command(flatten)]
    zenoh: ZenohArgs,
    #[command(flatten)]
    foxglove: FoxgloveArgs,
}

#[derive(Args)]
// Parsed but unused in a console built without the `demo` feature (which refuses the command).
#[cfg_attr(not(feature = "demo"), allow(dead_code))]
struct DemoArgs {
    /// No TUI: run for --duration seconds, then print a summary and the review of the file.
    #[arg(long)]
    headless: bool,
    /// Seconds to run in --headless mode.
    #[arg(long, value_name = "SECONDS", default_value_t = 30.0)]
    duration: f64,
    /// The recording (default: sessions/rdt-<robot>-<UTC time>.mcap).
    #[arg(long, value_name = "FILE")]
    out: Option<PathBuf>,
    /// Simulated task: lift_{red,green,blue}_{left,right} or handover_right_to_left (an
    /// instruction typed in the TUI that names another task switches to it).
    #[arg(long, default_value = "lift_red_left")]
    task: String,
    /// Scene seed.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Serve this policy.toml instead of the shipped trained policy (e.g. official RDT weights).
    #[arg(long, value_name = "FILE", conflicts_with = "random_weights")]
    policy_config: Option<PathBuf>,
    /// Serve the small model with untrained random weights instead of the shipped policy.
    #[arg(long)]
    random_weights: bool,
    /// Write logs here (default: sessions/demo.log with the TUI, stderr when headless).
    #[arg(long, value_name = "FILE")]
    log: Option<PathBuf>,
    #[command(flatten)]
    foxglove: FoxgloveArgs,
}

#[derive(Args)]
// Parsed but unused in a console built without the `demo` feature (which refuses the command).
#[cfg_attr(not(feature = "demo"), allow(dead_code))]
struct CollectArgs {
    /// `all` or comma-separated task names (lift_red_left, ..., handover_right_to_left).
    #[arg(long, default_value = "all")]
    tasks: String,
    #[arg(long, value_name = "N", default_value_t = 1)]
    episodes_per_task: u64,
    /// Episode i of each task uses seed S + i.
    #[arg(long, value_name = "S", default_value_t = 0)]
    seed_base: u64,
    /// Output directory (created; existing episode files are never overwritten).
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
    /// Camera resolution: 320x240 keeps three cameras' render + JPEG well inside the 40 ms
    /// tick on a 2-core machine (640x480 takes about all of it; see `robot-agent bench`).
    #[arg(long, default_value_t = 320)]
    width: u32,
    #[arg(long, default_value_t = 240)]
    height: u32,
    /// Seconds before an episode that has not succeeded ends as timed_out.
    #[arg(long, value_name = "SECONDS", default_value_t = 20.0)]
    time_limit_s: f64,
    /// Seconds a success keeps recording, so the held state is in the file.
    #[arg(long, value_name = "SECONDS", default_value_t = 1.0)]
    hold_s: f64,
    /// The expert aims its first pre-grasp up to this far (m, uniform over a disc, drawn per
    /// seed) from above the cube and corrects on the way down, so the demonstrations show the
    /// recovery a policy needs after a misplaced approach (0: the expert aims true).
    #[arg(long, value_name = "METRES", default_value_t = 0.0)]
    pregrasp_jitter_m: f64,
}

#[derive(Args)]
struct RepairArgs {
    file: PathBuf,
    /// Write the repaired file here instead of replacing FILE.
    #[arg(long, value_name = "FILE")]
    out: Option<PathBuf>,
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
struct ReviewArgs {
    file: PathBuf,
    /// Write PNG plots (joints, round-trip histogram, queue depth) into this folder.
    #[arg(long, value_name = "DIR")]
    plot: Option<PathBuf>,
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
struct ReplayArgs {
    file: PathBuf,
    /// Speed factor: 2 replays twice as fast.
    #[arg(long, default_value_t = 1.0)]
    rate: f64,
    /// Only these key expressions (wildcards allowed; repeatable or comma-separated).
    #[arg(long, value_delimiter = ',', num_args = 1..)]
    topics: Vec<String>,
    /// Publish the robots' keys under this robot id (default: <recorded id>-replay).
    #[arg(long, value_name = "ROBOT")]
    as_robot: Option<String>,
    /// Also publish the recorded controls and instructions (never by default: a replay must
    /// not drive a robot).
    #[arg(long)]
    commands: bool,
    /// Publish even onto the keys of a robot that is live.
    #[arg(long)]
    force: bool,
    #[command(flatten)]
    zenoh: ZenohArgs,
    #[command(flatten)]
    foxglove: FoxgloveArgs,
}

#[derive(Args)]
struct BenchRecordArgs {
    /// One JSON object per row instead of the table.
    #[arg(long)]
    json: bool,
    /// Seconds per row.
    #[arg(long, default_value_t = 5.0)]
    seconds: f64,
    /// Load multipliers of the base load (3 cameras at 30 Hz + state at 50 Hz).
    #[arg(long, value_delimiter = ',', default_value = "1,10")]
    loads: Vec<u32>,
    /// Folder for the benchmark's recordings.
    #[arg(long, value_name = "DIR")]
    dir: Option<PathBuf>,
    /// Keep the recordings.
    #[arg(long)]
    keep: bool,
}

/// A span of seconds on the command line: finite and not negative.
fn seconds_arg(s: &str) -> Result<f32, String> {
    match s.parse::<f32>() {
        Ok(v) if v.is_finite() && v >= 0.0 => Ok(v),
        _ => Err(format!("{s:?} is not a number of seconds (0 or more)")),
    }
}

fn parse_key_value(s: &str) -> Result<(String, String), String> {
    s.split_once('=')
        .map(|(k, v)| (k.to_string(), v.to_string()))
        .ok_or_else(|| format!("{s:?} is not KEY=VALUE"))
}

/// `--foxglove-ws`, shared by the TUI, `record` and `replay`.
#[derive(Args)]
struct FoxgloveArgs {
    /// Serve the live topics to the Foxglove app over WebSocket (default address 127.0.0.1:8765;
    /// write `--foxglove-ws=ADDR` when a file argument follows).
    #[arg(long, value_name = "ADDR", num_args = 0..=1, default_missing_value = DEFAULT_ADDR,
          value_parser = foxglove_ws::parse_addr)]
    foxglove_ws: Option<SocketAddr>,
}

impl FoxgloveArgs {
    /// Starts the live view for `record`/`replay`, telling the operator where to point Foxglove.
    fn start(
        &self,
        session: &zenoh::Session,
        robot: Option<&str>,
    ) -> anyhow::Result<Option<FoxgloveLive>> {
        let Some(addr) = self.foxglove_ws else {
            return Ok(None);
        };
        let live = FoxgloveLive::start(session, robot, addr)?;
        eprintln!("foxglove live view on {}", live.stats().url);
        Ok(Some(live))
    }
}

/// The TUI (no subcommand).
#[derive(Args)]
struct TuiArgs {
    /// Robot to select at start (otherwise the first one discovered).
    #[arg(long)]
    robot: Option<String>,
    #[command(flatten)]
    zenoh: ZenohArgs,
    /// Record to this MCAP file (default: rdt-<robot>-<UTC time>.mcap here).
    #[arg(long, value_name = "FILE", conflicts_with = "no_record")]
    record: Option<PathBuf>,
    /// Do not record the session.
    #[arg(long)]
    no_record: bool,
    #[command(flatten)]
    foxglove: FoxgloveArgs,
    /// Write logs to this file (the screen belongs to the TUI).
    #[arg(long, value_name = "FILE")]
    log: Option<PathBuf>,
    /// Panic after the first frame (tests that the terminal is restored).
    #[arg(long, hide = true)]
    debug_panic: bool,
}

#[derive(Args)]
struct SendArgs {
    #[arg(long)]
    robot: String,
    /// The instruction; several words are joined with spaces.
    #[arg(required = true, num_args = 1..)]
    text: Vec<String>,
    #[command(flatten)]
    delivery: DeliveryArgs,
}

#[derive(Args)]
struct ControlArgs {
    #[arg(long)]
    robot: String,
    #[arg(value_enum)]
    command: ControlVerb,
    #[command(flatten)]
    delivery: DeliveryArgs,
}

#[derive(Args)]
struct DeliveryArgs {
    #[command(flatten)]
    zenoh: ZenohArgs,
    /// Seconds to wait for an agent to subscribe before giving up.
    #[arg(long, default_value_t = 5.0)]
    timeout: f64,
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    match cli.command {
        None => run_tui(cli.tui),
        Some(Command::Demo(args)) => demo(args),
        Some(Command::Train(args)) => train(args),
        Some(Command::Eval(args)) => eval(args),
        Some(Command::EvalReport(args)) => eval_report(args),
        Some(Command::EvalOpen(args)) => eval_open(args),
        Some(Command::Export(args)) => export(args),
        Some(Command::BenchExport(args)) => bench_export(args),
        Some(Command::Collect(args)) => {
            log_to_stderr();
            collect(args)
        }
        Some(Command::Send(args)) => {
            log_to_stderr();
            deliver(&args.delivery, |commander, timeout| {
                commander.deliver_instruction(&args.robot, &args.text.join(" "), timeout)
            })
        }
        Some(Command::Control(args)) => {
            log_to_stderr();
            deliver(&args.delivery, |commander, timeout| {
                commander.deliver_control(&args.robot, args.command, timeout)
            })
        }
        Some(Command::Record(args)) => {
            log_to_stderr();
            record(args)
        }
        Some(Command::Repair(args)) => {
            let report = operator_console::repair::repair(&args.file, args.out.as_deref())?;
            print_report(&report, args.json)
        }
        Some(Command::Review(args)) => {
            let review = operator_console::review::review(&args.file, args.plot.as_deref())?;
            print_report(&review, args.json)
        }
        Some(Command::Replay(args)) => {
            log_to_stderr();
            let session = args.zenoh.open()?;
            // The view subscribes on the replaying session, so it sees what replay publishes.
            let live = args.foxglove.start(&session, None)?;
            let options = operator_console::replay::ReplayOptions {
                rate: args.rate,
                topics: args.topics,
                as_robot: args.as_robot,
                commands: args.commands,
                force: args.force,
                ..operator_console::replay::ReplayOptions::new(args.file)
            };
            let report = operator_console::replay::replay(&session, &options);
            drop(live);
            let _ = session.close().wait();
            println!("{}", report?);
            Ok(())
        }
        Some(Command::BenchRecord(args)) => bench_record(args),
    }
}

/// Prints a report as text, or as one JSON object.
fn print_report<T: serde::Serialize + std::fmt::Display>(
    report: &T,
    json: bool,
) -> anyhow::Result<()> {
    if json {
        println!("{}", serde_json::to_string(report)?);
    } else {
        println!("{report}");
    }
    Ok(())
}

/// Prints one benchmark row as it is measured; the row callback cannot fail, so a row that
/// does not serialise is reported on stderr.
fn print_row<T: serde::Serialize + std::fmt::Display>(row: &T, json: bool) {
    if let Err(e) = print_report(row, json) {
        eprintln!("serialising a row: {e}");
    }
}

/// How often `record` prints its progress line.
const STATS_PERIOD: Duration = Duration::from_secs(1);

fn record(args: RecordArgs) -> anyhow::Result<()> {
    use operator_console::record::{RecordOptions, Recorder};
    let session = args.zenoh.open()?;
    let mut options = RecordOptions::new(&args.robot, &args.out);
    let settings = args.zenoh.settings();
    options
        .metadata
        .insert("recorded_by".into(), "operator-console record".into());
    options
        .metadata
        .insert("zenoh.connect".into(), settings.connect.join(","));
    options
        .metadata
        .insert("zenoh.listen".into(), settings.listen.join(","));
    if let Some(file) = &settings.config_file {
        options
            .metadata
            .insert("zenoh.config_file".into(), file.display().to_string());
    }
    options.metadata.extend(args.meta);
    let recorder = Recorder::start(&session, options)?;
    let live = args.foxglove.start(&session, Some(&args.robot))?;
    let duration = args
        .duration
        .map(Duration::try_from_secs_f64)
        .transpose()
        .with_context(|| format!("--duration {:?}", args.duration))?;
    let shutdown = Shutdown::install().context("installing the SIGINT/SIGTERM handlers")?;
    let deadline = duration.map(|d| Instant::now() + d);
    loop {
        let s = recorder.stats();
        if let Some(e) = &s.error {
            // The disk thread stopped (a full disk, a failed write): stop saying "recording";
            // stop() below returns the error, so the exit code is non-zero.
            eprintln!("recording {} FAILED: {e}", s.file.display());
            break;
        }
        eprintln!(
            "recording {}: {} messages, {:.1} MB, {:.0} s, {} dropped",
            s.file.display(),
            s.messages,
            s.bytes as f64 / 1e6,
            s.duration_s,
            s.dropped
        );
        let wait = deadline.map_or(STATS_PERIOD, |d| {
            d.saturating_duration_since(Instant::now())
                .min(STATS_PERIOD)
        });
        if shutdown.wait_timeout(wait) || deadline.is_some_and(|d| Instant::now() >= d) {
            break;
        }
    }
    drop(live);
    let summary = recorder.stop()?;
    let _ = session.close().wait();
    let s = summary.stats;
    println!(
        "recorded {}: {} messages on {} channels in {} chunks, {:.1} MB, {:.1} s, {} dropped, {} rejected",
        s.file.display(),
        s.messages,
        summary.written.channels,
        summary.written.chunks,
        s.bytes as f64 / 1e6,
        s.duration_s,
        s.dropped,
        s.rejected_total()
    );
    Ok(())
}

fn bench_record(args: BenchRecordArgs) -> anyhow::Result<()> {
    use operator_console::bench_record::{self, BenchOptions};
    let options = BenchOptions {
        seconds: args.seconds,
        loads: args.loads,
        dir: args.dir.unwrap_or_else(std::env::temp_dir),
        keep: args.keep,
    };
    if !args.json {
        println!("{}", bench_record::table_header());
    }
    bench_record::run(&options, |row| {
        print_row(row, args.json);
    })?;
    Ok(())
}

fn log_to_stderr() {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "warn".into()),
        )
        .with_writer(std::io::stderr)
        .init();
}

/// Logs go to a file while the TUI owns the screen.
fn log_to_file(path: &std::path::Path) -> anyhow::Result<()> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let file = std::fs::File::create(path)
        .with_context(|| format!("creating log file {}", path.display()))?;
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_ansi(false)
        .with_writer(std::sync::Mutex::new(file))
        .init();
    Ok(())
}

#[cfg(not(feature = "demo"))]
fn demo(_: DemoArgs) -> anyhow::Result<()> {
    anyhow::bail!(
        "this operator-console was built without the `demo` feature (the simulated robot and \
         the policy service); build it with default features: \
         cargo build --release -p operator-console"
    )
}

#[cfg(not(feature = "demo"))]
fn train(_: TrainArgs) -> anyhow::Result<()> {
    anyhow::bail!(
        "this operator-console was built without the `demo` feature (which brings the policy \
         service's model and trainer); build it with default features"
    )
}

#[cfg(not(feature = "demo"))]
fn eval_open(_: EvalOpenArgs) -> anyhow::Result<()> {
    anyhow::bail!(
        "this operator-console was built without the `demo` feature (the policy service); \
         build it with default features"
    )
}

#[cfg(not(feature = "demo"))]
fn eval(_: EvalArgs) -> anyhow::Result<()> {
    anyhow::bail!(
        "this operator-console was built without the `demo` feature (the simulated robot and \
         the policy service); build it with default features"
    )
}

#[cfg(not(feature = "demo"))]
fn eval_report(_: EvalReportArgs) -> anyhow::Result<()> {
    anyhow::bail!("this operator-console was built without the `demo` feature")
}

#[cfg(feature = "demo")]
fn eval_report(args: EvalReportArgs) -> anyhow::Result<()> {
    let report = operator_console::eval::pool(&args.dirs, args.out.as_deref())?;
    println!("{report}");
    if let Some(out) = &args.out {
        println!("pooled report: {}", out.display());
    }
    Ok(())
}

#[cfg(not(feature = "demo"))]
fn export(_: ExportArgs) -> anyhow::Result<()> {
    anyhow::bail!(
        "this operator-console was built without the `demo` feature (which brings the dataset \
         reader and the dataset formats); build it with default features"
    )
}

#[cfg(not(feature = "demo"))]
fn bench_export(_: BenchExportArgs) -> anyhow::Result<()> {
    anyhow::bail!("this operator-console was built without the `demo` feature")
}

#[cfg(feature = "demo")]
fn bench_export(args: BenchExportArgs) -> anyhow::Result<()> {
    use operator_console::formats::bench;
    log_to_stderr();
    let files = operator_console::dataset::session_files(&args.sessions)?;
    let embodiments = policy_service::serve::request::Embodiments::load(&[])?;
    if !args.json {
        println!("{}", bench::table_header());
    }
    let dir = args.dir.unwrap_or_else(std::env::temp_dir);
    bench::run(&files, &embodiments, &dir, |row| {
        print_row(row, args.json);
    })?;
    Ok(())
}

#[cfg(feature = "demo")]
fn export(args: ExportArgs) -> anyhow::Result<()> {
    use operator_console::formats::{self, Format};
    log_to_stderr();
    let files = operator_console::dataset::session_files(&args.sessions)?;
    let embodiments = policy_service::serve::request::Embodiments::load(&args.embodiment)?;
    let format = match args.format.as_str() {
        "hdf5" => Format::Hdf5,
        _ => Format::Lerobot,
    };
    let report = formats::export(&files, format, &args.out, &embodiments)?;
    print_report(&report, args.json)
}

#[cfg(feature = "demo")]
fn eval_open(args: EvalOpenArgs) -> anyhow::Result<()> {
    use operator_console::eval_open::{self, OpenLoopOptions};
    log_to_stderr();
    let files = operator_console::dataset::session_files(&args.sessions)?;
    let timeout = Duration::try_from_secs_f64(args.timeout_s)
        .with_context(|| format!("--timeout-s {}", args.timeout_s))?;
    let options = OpenLoopOptions {
        key: if args.policy == "any" {
            schemas::keys::ANY_POLICY_INFER.to_string()
        } else {
            schemas::keys::policy_infer(&args.policy)?
        },
        every: args.every.max(1),
        first_s: args.first_s,
        timeout,
        out: Some(args.out.clone()),
        self_check: args.self_check,
        instruction: args.instruction,
    };
    let progress = |done: usize, total: usize| {
        if done.is_multiple_of(10) || done == total {
            eprint!("\rscored {done}/{total} chunks");
        }
        if done == total {
            eprintln!();
        }
    };
    let report = match &args.policy_config {
        Some(path) => {
            let serve = policy_service::serve::ServeConfig::load(path)?;
            eval_open::run_local(serve, &files, &options, progress)?
        }
        None => {
            let session = args.zenoh.open()?;
            let embodiments = policy_service::serve::request::Embodiments::load(&args.embodiment)?;
            eval_open::run(&session, &embodiments, &files, &options, progress)?
        }
    };
    println!("{report}");
    println!(
        "wrote {}/eval_open.json, horizon.png, joints.png",
        args.out.display()
    );
    if report.self_check.as_ref().is_some_and(|c| !c.passed) {
        anyhow::bail!("the self-check failed: the replayed chunks differ from the recorded ones");
    }
    Ok(())
}

#[cfg(feature = "demo")]
fn eval(args: EvalArgs) -> anyhow::Result<()> {
    use operator_console::collect;
    log_to_stderr();
    let mut serve = match &args.policy_config {
        Some(path) => policy_service::serve::ServeConfig::load(path)?,
        None => {
            policy_service::serve::ServeConfig::random("eval", policy_service::serve::small::NAME)
        }
    };
    serve.batching.added_latency_ms = args.added_latency_ms;
    let blend = args.blend.as_deref().and_then(|b| {
        operator_console::eval::BLENDS
            .iter()
            .find(|(name, _)| *name == b)
            .map(|(_, k)| *k)
    });
    let execution = collect::Execution {
        blend,
        request_margin_ms: args.request_margin_ms,
    };
    let time_limit = Duration::try_from_secs_f64(args.time_limit_s)
        .with_context(|| format!("--time-limit-s {}", args.time_limit_s))?;
    let episodes = collect::CollectOptions {
        driver: collect::Driver::Expert,
        pregrasp_jitter_m: 0.0,
        tasks: collect::parse_tasks(&args.tasks)?,
        episodes_per_task: args.episodes_per_task,
        seed_base: args.seed_base,
        out: args.out,
        width: args.width,
        height: args.height,
        time_limit,
        hold: Duration::from_secs(1),
    };
    let total = episodes.tasks.len() as u64 * episodes.episodes_per_task;
    let mut done = 0;
    let report =
        operator_console::eval::run(serve, episodes, execution, |r| {
            done += 1;
            println!(
            "[{done}/{total}] {} seed {}: {} ({:.1} s, {} safety interventions, {} starved ticks)",
            r.task, r.seed, r.outcome.name(), r.duration_s, r.safety_interventions, r.starved_ticks
        );
        })?;
    println!("{report}");
    Ok(())
}

#[cfg(not(feature = "demo"))]
fn collect(_: CollectArgs) -> anyhow::Result<()> {
    anyhow::bail!(
        "this operator-console was built without the `demo` feature (the simulated robot); \
         build it with default features: cargo build --release -p operator-console"
    )
}

#[cfg(feature = "demo")]
fn train(args: TrainArgs) -> anyhow::Result<()> {
    use policy_service::train::optim::LrDecay;
    log_to_stderr();
    let mut options = policy_service::train::TrainOptions::new(&args.out, args.steps, args.batch);
    options.adamw.lr = args.lr;
    options.warmup_steps = args.warmup;
    options.lr_decay = match args.decay.as_str() {
        "constant" => LrDecay::Constant,
        "cosine" => LrDecay::Cosine,
        other => anyhow::bail!("--decay {other:?}: use constant or cosine"),
    };
    options.val_every = args.val_every;
    options.checkpoint_every = args.checkpoint_every;
    options.seed = args.seed;
    options.resume = !args.no_resume;
    options.stop_after = args.stop_after;
    options.progress = true;
    let cmd = operator_console::training::TrainCommand {
        data: args.data,
        out: args.out,
        model: args.model,
        hidden: args.hidden,
        depth: args.depth,
        heads: args.heads,
        encoder_seed: args.encoder_seed,
        vision_weights: args.vision_weights,
        language_t5: args.language_t5,
        ground: match args.ground {
            GroundArg::None => policy_service::serve::config::Grounding::None,
            GroundArg::NamedColour => policy_service::serve::config::Grounding::NamedColour,
        },
        init: args.init,
        val_every_file: args.val_every_file,
        sampling: operator_console::dataset::TickSampling {
            dense_first_s: args.dense_first_s,
            only_first_s: args.only_first_s,
            ..operator_console::dataset::TickSampling::every(args.stride)
        },
        options,
        device: args.device,
    };
    let s = operator_console::training::run(&cmd)?;
    let r = &s.report;
    println!(
        "trained steps {}..{} at {:.2} steps/s on {} samples ({} held out); dataset built in {:.0} s",
        r.start_step, r.end_step, r.steps_per_s, s.train_samples, s.val_samples, s.dataset_seconds
    );
    if let (Some(first), Some(last)) = (r.losses.first(), r.losses.last()) {
        println!("loss {first:.4} -> {last:.4}");
    }
    if let Some((step, v)) = r.val_losses.last() {
        println!("held-out loss {v:.4} at step {step}");
    }
    println!("loss curve: {}", s.loss_plot.display());
    println!(
        "serve it: operator-console demo --policy-config {}",
        s.policy_config.display()
    );
    Ok(())
}

#[cfg(feature = "demo")]
fn collect(args: CollectArgs) -> anyhow::Result<()> {
    use operator_console::collect;
    let seconds = |name: &str, v: f64| {
        Duration::try_from_secs_f64(v).with_context(|| format!("--{name} {v}"))
    };
    let options = collect::CollectOptions {
        driver: collect::Driver::Expert,
        pregrasp_jitter_m: args.pregrasp_jitter_m,
        tasks: collect::parse_tasks(&args.tasks)?,
        episodes_per_task: args.episodes_per_task,
        seed_base: args.seed_base,
        out: args.out,
        width: args.width,
        height: args.height,
        time_limit: seconds("time-limit-s", args.time_limit_s)?,
        hold: seconds("hold-s", args.hold_s)?,
    };
    let total = options.tasks.len() as u64 * options.episodes_per_task;
    let mut done = 0;
    let started = Instant::now();
    let records = collect::run(&options, |r| {
        done += 1;
        let when = r
            .time_to_outcome_s
            .map_or_else(|| "-".to_string(), |t| format!("{t:.1} s"));
        println!(
            "[{done}/{total}] {} seed {}: {} at {when} ({:.1} s recorded, {} messages, {} dropped) -> {}",
            r.task, r.seed, r.outcome.name(), r.duration_s, r.messages, r.dropped, r.file
        );
    })?;
    let ok = records.iter().filter(|r| r.success).count();
    println!(
        "collected {} episodes ({ok} successful) in {:.0} s; index: {}",
        records.len(),
        started.elapsed().as_secs_f64(),
        options.out.join("index.json").display()
    );
    Ok(())
}

#[cfg(feature = "demo")]
fn demo(args: DemoArgs) -> anyhow::Result<()> {
    match (&args.log, args.headless) {
        (Some(path), _) => log_to_file(path)?,
        (None, true) => log_to_stderr(),
        (None, false) => log_to_file(std::path::Path::new("sessions/demo.log"))?,
    }
    let options = operator_console::demo::DemoOptions {
        headless: args.headless,
        duration: Duration::from_secs_f64(args.duration.max(0.0)),
        out: args.out,
        task: args.task,
        seed: args.seed,
        policy: match (args.policy_config, args.random_weights) {
            (Some(path), _) => operator_console::demo::DemoPolicy::Config(path),
            (None, true) => operator_console::demo::DemoPolicy::RandomWeights,
            (None, false) => operator_console::demo::DemoPolicy::Shipped,
        },
        foxglove_ws: args.foxglove.foxglove_ws,
    };
    if let Some(summary) = operator_console::demo::run(&options)? {
        println!("{summary}");
        println!();
        println!(
            "{}",
            operator_console::demo::review_recording(&summary.file)?
        );
    }
    Ok(())
}

fn run_tui(args: TuiArgs) -> anyhow::Result<()> {
    if let Some(path) = &args.log {
        log_to_file(path)?;
    }
    let record = match (args.no_record, args.record) {
        (true, _) => RecordTarget::Off,
        (false, Some(file)) => RecordTarget::File(file),
        (false, None) => RecordTarget::Auto(PathBuf::from(".")),
    };
    let session = args.zenoh.open()?;
    let options = TuiOptions {
        robot: args.robot,
        record,
        foxglove_ws: args.foxglove.foxglove_ws,
        panic_after_first_frame: args.debug_panic,
        ..TuiOptions::default()
    };
    let result = tui::run(&session, options);
    let _ = session.close().wait();
    Ok(result?)
}

/// Opens a session, sends one message once an agent listens, and closes the session (which
/// flushes the message onto the wire) before reporting success.
fn deliver(
    args: &DeliveryArgs,
    send: impl FnOnce(
        &mut Commander,
        Duration,
    ) -> Result<
        operator_console::commands::Sent,
        operator_console::commands::CommandError,
    >,
) -> anyhow::Result<()> {
    let timeout = Duration::try_from_secs_f64(args.timeout)
        .with_context(|| format!("--timeout {}", args.timeout))?;
    let session = args.zenoh.open()?;
    let mut commander = Commander::new(&session);
    let sent = send(&mut commander, timeout);
    drop(commander);
    session
        .close()
        .wait()
        .map_err(|e| anyhow::anyhow!("closing the zenoh session: {e}"))?;
    let sent = sent?;
    println!("sent {} on {}", sent.description, sent.key);
    Ok(())
}
