//! `zenoh-router`: a Zenoh router for deployments without `zenohd` (the router variant in
//! deploy/zenoh/router-tls/). It opens one session in router mode from a JSON5 config file
//! (TLS, access control and endpoints as the file says) and routes until SIGTERM/SIGINT.
//!
//!   zenoh-router --config deploy/zenoh/router-tls/router.json5 [--listen ENDPOINT]...
//!
//! Prints `router zid=<zid> listening=<endpoints>` once it is up.

use clap::Parser;
use schemas::shutdown::Shutdown;
use schemas::transport::ZenohSettings;
use std::path::PathBuf;
use zenoh::Wait;

#[derive(Parser)]
struct Cli {
    /// Zenoh JSON5 config; its `mode` is forced to "router".
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
    /// Endpoints to listen on (replace the file's), e.g. `tls/0.0.0.0:7447`.
    #[arg(long, value_name = "ENDPOINT")]
    listen: Vec<String>,
    /// Endpoints of other routers to connect to.
    #[arg(long, value_name = "ENDPOINT")]
    connect: Vec<String>,
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    let shutdown = Shutdown::install()?;
    let settings = ZenohSettings {
        config_file: cli.config,
        connect: cli.connect,
        listen: cli.listen,
        multicast_scouting: false,
    };
    let mut config = settings.to_config()?;
    config
        .insert_json5("mode", "\"router\"")
        .map_err(|e| anyhow::anyhow!("mode: {e}"))?;
    let listening = config
        .get_json("listen/endpoints")
        .map_err(|e| anyhow::anyhow!("listen/endpoints: {e}"))?;
    let session = zenoh::open(config)
        .wait()
        .map_err(|e| anyhow::anyhow!("opening the router: {e}"))?;
    println!("router zid={} listening={listening}", session.zid());
    shutdown.wait();
    session
        .close()
        .wait()
        .map_err(|e| anyhow::anyhow!("closing: {e}"))?;
    Ok(())
}
