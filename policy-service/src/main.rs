//! `policy-service`: a thin dispatcher into the library.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{bail, Context};
use clap::{Parser, Subcommand};
use policy_service::bench::{self, Baseline, BenchOptions};
use policy_service::kernels::GemmPlan;
use policy_service::rdt::{RdtRunner, RunnerConfig};
use policy_service::serve::bench_serve::{self, BenchServeOptions};
use policy_service::serve::{ServeConfig, Service};
use policy_service::verify;
use schemas::shutdown::Shutdown;

#[derive(Parser)]
#[command(name = "policy-service", about = "RDT policy service", version)]
struct Cli {
    #[command(subcommand)]
    cmd: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Check the model against golden tensors from the official PyTorch code.
    Verify {
        /// Golden safetensors file(s); kind, config, sizes and names are read from each file.
        #[arg(long, required = true, num_args = 1..)]
        golden: Vec<PathBuf>,
    },
    /// Write seeded random weights in the official layout (safetensors).
    InitWeights {
        /// rdt-1b, rdt-170m, or a path to a config.json.
        #[arg(long)]
        model: String,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long)]
        out: PathBuf,
    },
    /// Time forward / predict / steady-state predict with random weights.
    Bench {
        /// One JSON object per row instead of a table.
        #[arg(long)]
        json: bool,
        /// Comma-separated model names or config paths.
        #[arg(long, value_delimiter = ',', default_value = "rdt-170m,rdt-1b")]
        models: Vec<String>,
        /// Comma-separated GEMM plans for the model rows: auto (packed kernel for the per-step
        /// layers, candle/openblas for the image projections), packed, candle, openblas.
        /// Default: auto. The single-layer rows always compare every backend built in.
        #[arg(long, value_delimiter = ',')]
        gemm: Vec<String>,
        /// Add a bf16 predict row with its error against f32.
        #[arg(long)]
        bf16: bool,
        #[arg(long, default_value_t = 5)]
        steps: usize,
        /// Skip the single-layer GEMM rows.
        #[arg(long)]
        no_linear: bool,
        /// Runs per measurement; each row reports the fastest (robust to a busy machine).
        #[arg(long, default_value_t = 1)]
        repeat: usize,
        /// An official-code measurement taken on this machine to print our time against
        /// (repeatable; --help gives the file format).
        #[arg(long, value_name = "FILE", long_help = baseline_help())]
        baseline: Vec<PathBuf>,
    },
    /// Serve action chunks on rdt/policy/<service>/infer until interrupted.
    Serve {
        /// A policy.toml (see policy-service/configs/).
        #[arg(
            long,
            required_unless_present = "random_weights",
            conflicts_with = "random_weights"
        )]
        config: Option<PathBuf>,
        /// Serve seeded random weights of this model instead (small, rdt-170m, rdt-1b or a
        /// config.json): for demos and tests; every chunk is marked untrained.
        #[arg(long, value_name = "MODEL")]
        random_weights: Option<String>,
        /// Overrides the config's service id.
        #[arg(long)]
        service_id: Option<String>,
        /// Zenoh endpoints to listen on (added to the config's).
        #[arg(long)]
        listen: Vec<String>,
        /// Zenoh endpoints to connect to (added to the config's).
        #[arg(long)]
        connect: Vec<String>,
        /// A Zenoh JSON5 config file (replaces the config's).
        #[arg(long)]
        zenoh_config: Option<PathBuf>,
    },
    /// Round trips over Zenoh: 1/2/4/8 simulated robots on the small model, RDT-170M with one
    /// robot, and a bare Zenoh query/reply of the same sizes.
    BenchServe {
        /// One JSON object per row instead of a table.
        #[arg(long)]
        json: bool,
        /// Counted requests per robot.
        #[arg(long, default_value_t = 20)]
        requests: usize,
        /// Comma-separated robot counts.
        #[arg(long, value_delimiter = ',', default_value = "1,2,4,8")]
        robots: Vec<usize>,
        /// Counted requests of the RDT-170M row (0 skips it).
        #[arg(long, default_value_t = 3)]
        rdt170m_requests: usize,
        /// The service's batching wait.
        #[arg(long, default_value_t = 2.0)]
        max_wait_ms: f64,
        /// Loopback port of the benchmarked service (and the next one).
        #[arg(long, default_value_t = 17990)]
        port: u16,
    },
}

fn main() -> anyhow::Result<ExitCode> {
    match Cli::parse().cmd {
        Command::Verify { golden } => {
            let mut ok = true;
            for path in &golden {
                let checks = verify::verify_file(path)
                    .with_context(|| format!("verifying {}", path.display()))?;
                let passed = checks.iter().filter(|c| c.passed).count();
                println!(
                    "{}: {passed}/{} checks passed",
                    path.display(),
                    checks.len()
                );
                print!("{}", verify::format_checks(&checks));
                ok &= passed == checks.len() && !checks.is_empty();
            }
            Ok(if ok {
                ExitCode::SUCCESS
            } else {
                ExitCode::FAILURE
            })
        }
        Command::InitWeights { model, seed, out } => {
            let cfg = RunnerConfig::from_name_or_path(&model)?;
            let n = RdtRunner::init_weights(cfg, seed, &out)?;
            println!("wrote {n} tensors to {}", out.display());
            Ok(ExitCode::SUCCESS)
        }
        Command::Bench {
            json,
            models,
            gemm,
            bf16,
            steps,
            no_linear,
            repeat,
            baseline,
        } => {
            let plans = if gemm.is_empty() {
                vec![GemmPlan::default()]
            } else {
                let mut v = Vec::new();
                for g in &gemm {
                    let Some(p) = GemmPlan::parse(g) else {
                        bail!("unknown GEMM plan `{g}` (auto, packed, candle, openblas)")
                    };
                    p.ensure_built()?;
                    v.push(p);
                }
                v
            };
            let mut baselines = Vec::new();
            for path in &baseline {
                baselines.extend(Baseline::load(path)?);
            }
            let opts = BenchOptions {
                models,
                plans,
                bf16,
                steps,
                linear_rows: !no_linear,
                repeat,
                baselines,
                ..BenchOptions::default()
            };
            bench::run(&opts, json, &mut std::io::stdout().lock())?;
            Ok(ExitCode::SUCCESS)
        }
        Command::Serve {
            config,
            random_weights,
            service_id,
            listen,
            connect,
            zenoh_config,
        } => {
            init_logging();
            let mut cfg = match (&config, &random_weights) {
                (Some(path), _) => ServeConfig::load(path)?,
                (None, Some(model)) => {
                    ServeConfig::random(service_id.as_deref().unwrap_or("demo"), model)
                }
                (None, None) => bail!("give --config <policy.toml> or --random-weights <model>"),
            };
            if let Some(id) = service_id {
                cfg.service_id = id;
            }
            cfg.zenoh.listen.extend(listen);
            cfg.zenoh.connect.extend(connect);
            if zenoh_config.is_some() {
                cfg.zenoh.config_file = zenoh_config;
            }
            let handle = Service::start(cfg).context("starting the service")?;
            Shutdown::install()
                .context("installing the SIGINT/SIGTERM handlers")?
                .wait();
            tracing::info!(service = handle.service_id(), "stopping");
            handle.stop();
            Ok(ExitCode::SUCCESS)
        }
        Command::BenchServe {
            json,
            requests,
            robots,
            rdt170m_requests,
            max_wait_ms,
            port,
        } => {
            let opts = BenchServeOptions {
                robots,
                requests,
                rdt170m_requests,
                max_wait_ms,
                port,
                ..BenchServeOptions::default()
            };
            bench_serve::run(&opts, json, &mut std::io::stdout().lock())?;
            Ok(ExitCode::SUCCESS)
        }
    }
}

/// `bench --baseline`'s long help: what it does and the file format.
fn baseline_help() -> String {
    format!(
        "A measurement of the official code taken on this machine; the table then prints our time \
         against it (without one it prints no ratio: the reference column is from another \
         machine). Repeatable.\n\n{}",
        bench::BASELINE_FORMAT
    )
}

/// Logs to stderr; `RUST_LOG` overrides the default `info`.
fn init_logging() {
    let filter =
        tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into());
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .init();
}
