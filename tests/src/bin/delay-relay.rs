//! `delay-relay`: forwards TCP connections with a per-segment delay of 20 ms +/- 5 ms (by
//! default), standing in for `tc netem` where the kernel lacks it.
//!
//!   delay-relay [--delay-ms 20] [--jitter-ms 5] [--seed N] LISTEN=TARGET...
//!
//! Prints `listening <addr> -> <target>` per route once bound, then a `stats ...` line a
//! second (connections, segments, bytes, mean delay applied) until killed.

use integration_tests::relay::{DelayModel, Relay, Route};
use std::sync::atomic::Ordering;
use std::time::Duration;

fn main() {
    if let Err(e) = run() {
        eprintln!("delay-relay: {e}");
        std::process::exit(2);
    }
}

fn run() -> anyhow::Result<()> {
    let mut model = DelayModel::default();
    let mut seed = 1u64;
    let mut routes = Vec::new();
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        let mut value = |name: &str| -> anyhow::Result<String> {
            args.next()
                .ok_or_else(|| anyhow::anyhow!("{name} needs a value"))
        };
        match a.as_str() {
            "--delay-ms" => model.delay = Duration::from_secs_f64(value(&a)?.parse::<f64>()? / 1e3),
            "--jitter-ms" => {
                model.jitter = Duration::from_secs_f64(value(&a)?.parse::<f64>()? / 1e3)
            }
            "--seed" => seed = value(&a)?.parse()?,
            "-h" | "--help" => {
                println!("usage: delay-relay [--delay-ms MS] [--jitter-ms MS] [--seed N] LISTEN=TARGET...");
                return Ok(());
            }
            route => routes.push(route.parse::<Route>()?),
        }
    }
    anyhow::ensure!(!routes.is_empty(), "no route given (LISTEN=TARGET)");
    let relay = Relay::start(&routes, model, seed)?;
    for (addr, route) in relay.local_addrs().iter().zip(&routes) {
        println!("listening {addr} -> {}", route.target);
    }
    // One stats line a second, for tests that check the traffic really took this path.
    loop {
        std::thread::sleep(Duration::from_secs(1));
        let st = &relay.stats;
        println!(
            "stats connections={} segments={} bytes={} mean_delay_ms={:.2}",
            st.connections.load(Ordering::Relaxed),
            st.segments.load(Ordering::Relaxed),
            st.bytes.load(Ordering::Relaxed),
            st.mean_delay().map_or(0.0, |d| d.as_secs_f64() * 1e3)
        );
    }
}
