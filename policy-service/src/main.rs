//! `policy-service`: a thin dispatcher into the library.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{bail, Context};
use clap::{Parser, Subcommand, ValueEnum};
use policy_service::bench::{self, Baseline, BenchOptions};
use policy_service::kernels::GemmPlan;
use policy_service::rdt::{RdtRunner, RunnerConfig};
use policy_service::serve::bench_serve::{self, BenchServeOptions};
use policy_service::serve::{ServeConfig, Service};
use policy_service::train::{self, optim::LrDecay, ModelInit, TrainOptions};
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
    /// Write a designed (not learned) vision tower of the `small` model (safetensors, HF
    /// names). Trained policies use one where no pretrained SigLIP can be downloaded
    /// (`[vision] weights`, `train --vision-weights`).
    DesignedTower {
        /// `pixel-cells`: each token is the mean colour of 4 x 4 cells of its patch.
        /// `colour-centroids`: those tokens, and tokens 0-2 carry where the red, green and
        /// blue cube is in the image. `centroids-only`: tokens 0-2 as in `colour-centroids`,
        /// every other token zero (only where the cubes are reaches the policy).
        #[arg(long, value_enum)]
        design: TowerDesign,
        #[arg(long)]
        out: PathBuf,
    },
    /// Write the designed (not learned) instruction encoder of the `small` model: a T5 directory
    /// (config.json, tokenizer.json, model.safetensors) whose every token states which colour,
    /// arm and action words the instruction holds. Trained policies use it where no pretrained
    /// T5 can be downloaded (`[language] kind = "t5"`, `train --language-t5`).
    DesignedLanguage {
        /// The directory to write (created if missing).
        #[arg(long, value_name = "DIR")]
        out: PathBuf,
    },
    /// Train RDT (the official loss, AdamW, EMA) into checkpoint-N/ directories that `serve`
    /// loads; resumes from the latest checkpoint in --out.
    Train(Box<TrainArgs>),
    /// Time forward / predict / steady-state predict with random weights, and a training step.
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
        /// Model of the `train` row (steps/s and peak RSS of training steps).
        #[arg(long, default_value = "small")]
        train_model: String,
        /// Batch size of the `train` row.
        #[arg(long, default_value_t = 8)]
        train_batch: usize,
        /// Timed training steps of the `train` row (after one untimed warm-up step).
        #[arg(long, default_value_t = 5)]
        train_steps: u64,
        /// Skip the `train` row.
        #[arg(long)]
        no_train: bool,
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
        /// Batch sizes of the batch table (the model driven directly, against batch 1).
        #[arg(long, value_delimiter = ',', default_value = "1,2,4,8")]
        batch_sizes: Vec<usize>,
        /// Timed batches per size in the batch table (small model; 0 skips the table).
        #[arg(long, default_value_t = 5)]
        batch_rounds: usize,
        /// Timed batches per size of RDT-170M in the batch table (0 skips its rows).
        #[arg(long, default_value_t = 0)]
        rdt170m_batch_rounds: usize,
        /// Timed rounds of the prefix table: one request at a time without and with a
        /// real-time-chunking prefix (small model; 0 skips the table).
        #[arg(long, default_value_t = 10)]
        prefix_rounds: usize,
        /// A policy.toml whose model the prefix table times instead of the small random one.
        #[arg(long, value_name = "FILE")]
        prefix_policy: Option<std::path::PathBuf>,
    },
}

/// `train`'s arguments.
#[derive(clap::Args)]
struct TrainArgs {
    /// Output directory: checkpoint-N/ (config.json, model.safetensors, ema/, train_state) and
    /// metrics.jsonl.
    #[arg(long)]
    out: PathBuf,
    /// small, rdt-170m, rdt-1b, or a path to a config.json (any size).
    #[arg(long, default_value = "small")]
    model: String,
    /// Train on a generated dataset whose targets depend on the conditions (smoke tests, demos).
    #[arg(long, conflicts_with = "data", required_unless_present = "data")]
    synthetic: bool,
    /// Recorded sessions to train on.
    #[arg(long)]
    data: Option<PathBuf>,
    /// Start from these weights (ours or an official pytorch_model.bin) instead of a random init.
    #[arg(long)]
    init: Option<PathBuf>,
    #[arg(long, default_value_t = 1000)]
    steps: u64,
    #[arg(long, default_value_t = 32)]
    batch_size: usize,
    #[arg(long, default_value_t = 1e-4)]
    lr: f64,
    #[arg(long, default_value_t = 0.01)]
    weight_decay: f64,
    /// Linear warm-up steps from 0 to --lr.
    #[arg(long, default_value_t = 0)]
    warmup_steps: u64,
    /// After warm-up: constant or cosine (to 0 at --steps).
    #[arg(long, value_enum, default_value_t = DecayArg::Constant)]
    lr_decay: DecayArg,
    /// Global gradient-norm bound.
    #[arg(long, default_value_t = 1.0)]
    clip_norm: f64,
    /// Condition dropout probability for image, language and state each (official: 0.1).
    #[arg(long, default_value_t = 0.1)]
    cond_mask_prob: f64,
    /// Seed of the init, batch sampling, noise and dropout.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[arg(long, default_value_t = 10)]
    log_every: u64,
    /// Held-out loss (EMA weights) every this many steps, and at the end.
    #[arg(long, default_value_t = 100)]
    val_every: u64,
    #[arg(long, default_value_t = 500)]
    checkpoint_every: u64,
    /// Start fresh even if --out holds a checkpoint.
    #[arg(long)]
    no_resume: bool,
    /// Stop after this many steps of this invocation (a later run resumes).
    #[arg(long)]
    stop_after: Option<u64>,
    /// Where to train: cpu, cuda or cuda:<n> (CUDA needs the `cuda` feature).
    #[arg(long, default_value = "cpu")]
    device: String,
    /// Compute threads (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
    /// Samples of the synthetic training / held-out sets.
    #[arg(long, default_value_t = 512)]
    synthetic_samples: usize,
    #[arg(long, default_value_t = 32)]
    synthetic_val: usize,
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum DecayArg {
    Constant,
    Cosine,
}

fn run_train(a: &TrainArgs) -> anyhow::Result<ExitCode> {
    if let Some(n) = a.threads {
        // candle sizes its CPU kernels' thread count from RAYON_NUM_THREADS.
        std::env::set_var("RAYON_NUM_THREADS", n.to_string());
        rayon::ThreadPoolBuilder::new()
            .num_threads(n)
            .build_global()
            .context("setting the thread count")?;
    }
    let device = policy_service::serve::model::open_device(&a.device).context("--device")?;
    let cfg = train::runner_config(&a.model)?;
    let data = match &a.data {
        Some(path) => train::load_data(path)?,
        None => train::trainer::synthetic_data(&cfg, a.synthetic_samples, a.synthetic_val, a.seed),
    };
    let init = match &a.init {
        Some(p) => ModelInit::Weights(p.clone()),
        None => ModelInit::Random(a.seed),
    };
    let mut opts = TrainOptions::new(&a.out, a.steps, a.batch_size);
    opts.seed = a.seed;
    opts.adamw.lr = a.lr;
    opts.adamw.weight_decay = a.weight_decay;
    opts.warmup_steps = a.warmup_steps;
    opts.lr_decay = match a.lr_decay {
        DecayArg::Constant => LrDecay::Constant,
        DecayArg::Cosine => LrDecay::Cosine,
    };
    opts.clip_norm = a.clip_norm;
    opts.dropout = train::sample::CondDropout {
        image: a.cond_mask_prob,
        language: a.cond_mask_prob,
        state: a.cond_mask_prob,
    };
    opts.log_every = a.log_every;
    opts.val_every = a.val_every;
    opts.checkpoint_every = a.checkpoint_every;
    opts.resume = !a.no_resume;
    opts.stop_after = a.stop_after;
    opts.progress = true;
    let r = train::train(&cfg, &init, &data, &opts, &device)?;
    if let Some(from) = &r.resumed_from {
        println!("resumed from {}", from.display());
    }
    println!(
        "steps {}..{} of {}: loss {} -> {}, {:.2} steps/s",
        r.start_step,
        r.end_step,
        a.steps,
        r.losses.first().map_or("-".into(), |l| format!("{l:.4}")),
        r.losses.last().map_or("-".into(), |l| format!("{l:.4}")),
        r.steps_per_s
    );
    if let Some((step, v)) = r.val_losses.last() {
        println!("held-out loss (EMA) at step {step}: {v:.4}");
    }
    if let Some(c) = &r.checkpoint {
        println!("checkpoint: {}", c.display());
    }
    Ok(ExitCode::SUCCESS)
}

/// The designed towers `designed-tower` writes.
#[derive(Clone, Copy, Debug, ValueEnum)]
enum TowerDesign {
    PixelCells,
    ColourCentroids,
    CentroidsOnly,
}

fn main() -> anyhow::Result<ExitCode> {
    match Cli::parse().cmd {
        Command::Train(a) => run_train(&a),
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
        Command::DesignedLanguage { out } => {
            let n = policy_service::serve::small::write_instruction_word_encoder(&out)?;
            println!(
                "wrote config.json, tokenizer.json and {n} tensors to {}",
                out.display()
            );
            Ok(ExitCode::SUCCESS)
        }
        Command::DesignedTower { design, out } => {
            use policy_service::encoders::designed;
            use policy_service::serve::small;
            let (cfg, cells) = (small::vision_config(), small::PIXEL_CELLS);
            let tensors = match design {
                TowerDesign::PixelCells => designed::pixel_cell_weights(&cfg, cells)?,
                TowerDesign::ColourCentroids => designed::colour_centroid_weights(
                    &cfg,
                    cells,
                    designed::CentroidTokens::WithCells,
                )?,
                TowerDesign::CentroidsOnly => {
                    designed::colour_centroid_weights(&cfg, cells, designed::CentroidTokens::Only)?
                }
            };
            // Its layer norms rely on +-1e4 anchors: the file says it needs f32.
            policy_service::weights::save_safetensors_requiring(
                &tensors,
                &out,
                candle_core::DType::F32,
            )?;
            println!("wrote {} tensors to {}", tensors.len(), out.display());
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
            train_model,
            train_batch,
            train_steps,
            no_train,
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
                train: (!no_train).then_some(bench::TrainBench {
                    model: train_model,
                    batch: train_batch,
                    steps: train_steps,
                }),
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
            batch_sizes,
            batch_rounds,
            rdt170m_batch_rounds,
            prefix_rounds,
            prefix_policy,
        } => {
            let opts = BenchServeOptions {
                robots,
                requests,
                rdt170m_requests,
                max_wait_ms,
                port,
                batch_sizes: if batch_rounds == 0 {
                    Vec::new()
                } else {
                    batch_sizes
                },
                batch_rounds,
                rdt170m_batch_rounds,
                prefix_rounds,
                prefix_policy: prefix_policy.map(|p| ServeConfig::load(&p)).transpose()?,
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
