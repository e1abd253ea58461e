//! `policy-service`: a thin dispatcher into the library.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{bail, Context};
use clap::{Parser, Subcommand};
use policy_service::bench::{self, BenchOptions};
use policy_service::rdt::{Gemm, RdtRunner, RunnerConfig};
use policy_service::verify;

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
        /// Comma-separated GEMM backends (candle, openblas); default: all built in.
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
    },
}

fn main() -> anyhow::Result<ExitCode> {
    match Cli::parse().cmd {
        Command::Verify { golden } => {
            let mut ok = true;
            for path in &golden {
                let checks = verify::verify_file(path).with_context(|| format!("verifying {}", path.display()))?;
                let passed = checks.iter().filter(|c| c.passed).count();
                println!("{}: {passed}/{} checks passed", path.display(), checks.len());
                print!("{}", verify::format_checks(&checks));
                ok &= passed == checks.len() && !checks.is_empty();
            }
            Ok(if ok { ExitCode::SUCCESS } else { ExitCode::FAILURE })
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
        } => {
            let gemms = if gemm.is_empty() {
                Gemm::built()
            } else {
                let mut v = Vec::new();
                for g in &gemm {
                    let Some(b) = Gemm::parse(g) else { bail!("unknown GEMM backend `{g}` (candle, openblas)") };
                    b.ensure_built()?;
                    v.push(b);
                }
                v
            };
            let opts = BenchOptions {
                models,
                gemms,
                bf16,
                steps,
                linear_rows: !no_linear,
                ..BenchOptions::default()
            };
            bench::run(&opts, json, &mut std::io::stdout().lock())?;
            Ok(ExitCode::SUCCESS)
        }
    }
}
