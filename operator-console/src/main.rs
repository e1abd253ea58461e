//! `operator-console`: the TUI by default; subcommands for scripts and session files.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context as _;
use clap::{Args, Parser, Subcommand};
use operator_console::commands::{Commander, ControlVerb};
use operator_console::foxglove_ws::{self, DEFAULT_ADDR};
use operator_console::tui::{self, RecordTarget, TuiOptions};
use operator_console::zenoh_config::ZenohArgs;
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
    /// Send an instruction to a robot and exit once an agent has received it.
    Send(SendArgs),
    /// Send a mode change (start, pause, resume, stop, estop, reset, home) to a robot.
    Control(ControlArgs),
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
    /// Serve the live topics to the Foxglove app over WebSocket.
    #[arg(long, value_name = "ADDR", num_args = 0..=1, default_missing_value = DEFAULT_ADDR,
          value_parser = foxglove_ws::parse_addr)]
    foxglove_ws: Option<SocketAddr>,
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
    }
}

fn log_to_stderr() {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| "warn".into()),
        )
        .with_writer(std::io::stderr)
        .init();
}

fn run_tui(args: TuiArgs) -> anyhow::Result<()> {
    if let Some(path) = &args.log {
        let file = std::fs::File::create(path)
            .with_context(|| format!("creating log file {}", path.display()))?;
        tracing_subscriber::fmt()
            .with_env_filter(
                tracing_subscriber::EnvFilter::try_from_default_env()
                    .unwrap_or_else(|_| "info".into()),
            )
            .with_ansi(false)
            .with_writer(std::sync::Mutex::new(file))
            .init();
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
        foxglove_ws: args.foxglove_ws,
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
    ) -> Result<operator_console::commands::Sent, operator_console::commands::CommandError>,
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
