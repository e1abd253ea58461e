//! `robot-agent`: runs the robot side of the stack, or benchmarks it.

use anyhow::Context;
use clap::{Parser, Subcommand};
use robot_agent::bench::{self, BenchOptions};
use robot_agent::config::REFERENCE;
use robot_agent::fleet::{self, FleetOptions};
use robot_agent::{Agent, AgentConfig};
use schemas::shutdown::Shutdown;
use std::path::PathBuf;

/// Drives a robot (or the built-in simulator): publishes cameras and joint state over Zenoh,
/// asks a policy service for action chunks and plays them through the safety filter.
#[derive(Parser)]
#[command(version, after_long_help = REFERENCE)]
struct Cli {
    /// Agent config file (TOML); every option is described below (`--help`).
    #[arg(long, short, value_name = "FILE")]
    config: Option<PathBuf>,
    /// Check the config and exit without starting anything.
    #[arg(long)]
    check: bool,
    #[command(subcommand)]
    command: Option<Command>,
}

#[derive(Subcommand)]
enum Command {
    /// Measure sim render + encode time and control-loop tick jitter at 25 and 50 Hz, quiet and
    /// under a flood of malformed and valid messages.
    Bench {
        /// One JSON object per row instead of a table.
        #[arg(long)]
        json: bool,
        /// Seconds the agent runs at each loop rate.
        #[arg(long, default_value_t = 10.0)]
        seconds: f64,
        /// Frames per camera in the render benchmark.
        #[arg(long, default_value_t = 100)]
        frames: usize,
        /// Loop rates to measure, Hz.
        #[arg(long, value_delimiter = ',', default_value = "25,50")]
        rates: Vec<f64>,
        /// Camera capture rate while the loop runs, Hz.
        #[arg(long, default_value_t = 25.0)]
        camera_hz: f64,
        /// SCHED_FIFO priority of the control thread (0 = normal scheduling).
        #[arg(long, default_value_t = 10)]
        realtime_priority: i32,
    },
    /// Load policy services as a fleet would: N real agents in this process (each its own
    /// Zenoh session, control loop, executor, requester and cameras) on cheap robots showing
    /// pre-rendered frames, distinct per robot and capture. Prints per fleet size the round
    /// trips, chunk rates, starved ticks and refusals after the warm-up, and the ratio of each
    /// size's worst p95 round trip to the first size's.
    Fleet {
        /// Fleet sizes to run one after another, e.g. 1,8,32.
        #[arg(long, value_delimiter = ',', default_value = "1,8")]
        robots: Vec<usize>,
        /// Endpoints every robot connects to (services or routers), e.g. tcp/127.0.0.1:7447.
        #[arg(long, value_delimiter = ',')]
        connect: Vec<String>,
        /// Endpoints spread over the robots instead: robot i lists them all starting at the
        /// (i mod n)-th, so with a client config (--zenoh-config) each robot attaches to its
        /// own router and fails over to the others when it dies.
        #[arg(long, value_delimiter = ',')]
        spread: Vec<String>,
        /// Zenoh JSON5 config for every robot, e.g. deploy/zenoh/mesh/robot.json5 (its
        /// endpoints are replaced by --connect or --spread). Default: peers.
        #[arg(long, value_name = "FILE")]
        zenoh_config: Option<PathBuf>,
        /// Seconds per fleet size, warm-up included.
        #[arg(long, default_value_t = 30.0)]
        seconds: f64,
        /// Seconds excluded from the numbers at the start of each size.
        #[arg(long, default_value_t = 8.0)]
        warmup: f64,
        #[arg(long, default_value_t = 320)]
        width: u32,
        #[arg(long, default_value_t = 240)]
        height: u32,
        /// Camera capture + publish rate per camera, Hz.
        #[arg(long, default_value_t = 25.0)]
        camera_hz: f64,
        /// Robot ids are <prefix>-<i>.
        #[arg(long, default_value = "fleet")]
        prefix: String,
        /// `[requester]` settings for every agent, e.g. --requester margin_ms=400 (replaces
        /// the fleet's default, margin_ms = 500).
        #[arg(long)]
        requester: Vec<String>,
        /// Also print every robot's row (with its longest hold: running, no action due).
        #[arg(long)]
        per_robot: bool,
        /// One JSON report per size instead of the table.
        #[arg(long)]
        json: bool,
    },
}

fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| "info,zenoh=warn".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    match cli.command {
        Some(Command::Bench {
            json,
            seconds,
            frames,
            rates,
            camera_hz,
            realtime_priority,
        }) => {
            let opts = BenchOptions {
                frames,
                seconds,
                rates,
                camera_hz,
                realtime_priority,
                ..BenchOptions::default()
            };
            let mut rows = Vec::new();
            bench::run(&opts, |row| {
                if json {
                    println!("{}", row.to_json());
                } else {
                    eprintln!("measured: {}", row.label);
                }
                rows.push(row.clone());
            })?;
            if !json {
                bench::print_table(&rows);
            }
            Ok(())
        }
        Some(Command::Fleet {
            robots,
            connect,
            spread,
            zenoh_config,
            seconds,
            warmup,
            width,
            height,
            camera_hz,
            prefix,
            requester,
            per_robot,
            json,
        }) => {
            let mut reports = Vec::new();
            for n in robots {
                let opts = FleetOptions {
                    robots: n,
                    connect: connect.clone(),
                    spread: spread.clone(),
                    zenoh_config: zenoh_config.clone(),
                    seconds,
                    warmup_s: warmup,
                    width,
                    height,
                    camera_hz,
                    prefix: prefix.clone(),
                    ..FleetOptions::default()
                };
                let opts = if requester.is_empty() {
                    opts
                } else {
                    FleetOptions {
                        requester: requester.clone(),
                        ..opts
                    }
                };
                let report = fleet::run(&opts, |m| eprintln!("fleet of {n}: {m}"))?;
                if json {
                    println!("{}", serde_json::to_string(&report)?);
                }
                reports.push(report);
            }
            if !json {
                fleet::print_table(&reports, per_robot);
            }
            Ok(())
        }
        None => {
            let path = cli
                .config
                .context("--config FILE is required (see --help)")?;
            let config = AgentConfig::load(&path)?;
            if cli.check {
                println!("{}: ok", path.display());
                return Ok(());
            }
            let robot_id = config.robot_id.clone();
            let agent = Agent::start(config)
                .with_context(|| format!("starting the agent from {}", path.display()))?;
            let shutdown = Shutdown::install().context("installing the signal handlers")?;
            tracing::info!(robot = %robot_id, "running; Ctrl-C to stop");
            while !shutdown.wait_timeout(std::time::Duration::from_millis(100)) {
                if let Some(failure) = agent.failure() {
                    agent.stop();
                    anyhow::bail!("{failure}");
                }
            }
            tracing::info!("stopping");
            agent.stop();
            Ok(())
        }
    }
}
