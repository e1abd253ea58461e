//! `netprobe`: small Zenoh programs for the deployment tests, each printing one line per event
//! on stdout so a test can follow them.
//!
//!   netprobe [ZENOH OPTIONS] watch --robot R
//!       subscribes to rdt/R/status and rdt/R/chunk;
//!       prints `status mode=.. accepted=.. rejected=.. failed=.. last_service=.. rtt_p50_ms=..
//!       estop=.. starved=..` and `chunk service=.. request=..`
//!   netprobe [ZENOH OPTIONS] evil-policy [--service evil]
//!       a rogue policy: a complete queryable on rdt/policy/*/infer (the key the real services
//!       declare) that answers every request with a well-formed chunk that holds the robot's
//!       current state, tagged `service_id=<service>`; prints `query request=..` per query
//!   netprobe [ZENOH OPTIONS] put-control --robot R --command estop [--count 10]
//!       puts Control messages on rdt/R/control, rdt/*/control and rdt/** without waiting for
//!       a subscriber (unlike the console), so a peer that ignores the routing still tries
//!   netprobe [ZENOH OPTIONS] forge-status --robot R [--count 10]
//!       puts AgentStatus messages on rdt/R/status that say e-stop, with `last_service_id=forged`,
//!       as another robot posing as R would; prints `put ...` per put and `done`
//!   netprobe [ZENOH OPTIONS] sniff --key K [--key K2 ...]
//!       subscribes to each key expression; prints `sample key=..` per sample received
//!
//! ZENOH OPTIONS: --zenoh-config FILE, --connect ENDPOINT (repeatable), --listen ENDPOINT.
//! Every mode prints `peers n=<count>` each second (how many Zenoh peers/routers it has).

use clap::{Parser, Subcommand};
use schemas::codec;
use schemas::keys;
use schemas::messages::{
    ActionChunk, AgentStatus, Control, ControlCommand, HeaderSource, InferenceRequest,
    Mode as WireMode,
};
use schemas::transport::ZenohSettings;
use std::path::PathBuf;
use std::time::Duration;
use zenoh::qos::{CongestionControl, Priority};
use zenoh::Wait;

#[derive(Parser)]
struct Cli {
    #[arg(long, value_name = "FILE")]
    zenoh_config: Option<PathBuf>,
    #[arg(long, value_name = "ENDPOINT")]
    connect: Vec<String>,
    #[arg(long, value_name = "ENDPOINT")]
    listen: Vec<String>,
    /// Exit after this many seconds (0: run until killed).
    #[arg(long, default_value_t = 0.0)]
    seconds: f64,
    #[command(subcommand)]
    mode: Mode,
}

#[derive(Subcommand)]
enum Mode {
    Watch {
        #[arg(long)]
        robot: String,
    },
    EvilPolicy {
        #[arg(long, default_value = "evil")]
        service: String,
        /// Steps per chunk.
        #[arg(long, default_value_t = 32)]
        steps: u32,
    },
    PutControl {
        #[arg(long)]
        robot: String,
        #[arg(long, default_value = "estop")]
        command: String,
        #[arg(long, default_value_t = 10)]
        count: u32,
    },
    ForgeStatus {
        #[arg(long)]
        robot: String,
        #[arg(long, default_value_t = 10)]
        count: u32,
    },
    Sniff {
        #[arg(long, required = true)]
        key: Vec<String>,
    },
}

/// Puts `payload` on `key` `count` times, 100 ms apart, without waiting for a subscriber;
/// prints `put key=.. ok|err=..` each time and `done` at the end.
fn put_repeatedly<M: codec::WireMessage>(
    session: &zenoh::Session,
    keys: &[String],
    count: u32,
    message: impl Fn() -> M,
) {
    println!("ready");
    for _ in 0..count {
        for key in keys {
            let r = session
                .put(key, codec::encode(&message()))
                .encoding(codec::encoding::<M>())
                .priority(Priority::InteractiveHigh)
                .congestion_control(CongestionControl::Block)
                .wait();
            match r {
                Ok(()) => println!("put key={key} ok"),
                Err(e) => println!("put key={key} err={e}"),
            }
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    println!("done");
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    let settings = ZenohSettings {
        config_file: cli.zenoh_config.clone(),
        connect: cli.connect.clone(),
        listen: cli.listen.clone(),
        multicast_scouting: false,
    };
    let config = settings.to_config()?;
    let session = zenoh::open(config)
        .wait()
        .map_err(|e| anyhow::anyhow!("opening the zenoh session: {e}"))?;
    println!("open zid={}", session.zid());
    let s = session.clone();
    std::thread::spawn(move || loop {
        let n = s.info().peers_zid().wait().count() + s.info().routers_zid().wait().count();
        println!("peers n={n}");
        std::thread::sleep(Duration::from_secs(1));
    });
    let deadline = (cli.seconds > 0.0)
        .then(|| std::time::Instant::now() + Duration::from_secs_f64(cli.seconds));
    let park = || loop {
        match deadline {
            Some(d) if std::time::Instant::now() >= d => return,
            _ => std::thread::sleep(Duration::from_millis(50)),
        }
    };
    match cli.mode {
        Mode::Watch { robot } => {
            let status_key = keys::status(&robot)?;
            let _status = session
                .declare_subscriber(&status_key)
                .callback(|sample| {
                    let bytes = sample.payload().to_bytes();
                    match codec::decode::<AgentStatus>(&bytes, sample.encoding()) {
                        Ok(s) => println!(
                            "status mode={} accepted={} rejected={} failed={} sent={} last_service={} rtt_p50_ms={:.1} rtt_p95_ms={:.1} estop={} starved={}",
                            s.mode,
                            s.chunks_accepted,
                            s.chunks_rejected,
                            s.requests_failed,
                            s.requests_sent,
                            if s.last_service_id.is_empty() { "-" } else { &s.last_service_id },
                            s.rtt_p50_ms,
                            s.rtt_p95_ms,
                            s.estop_latched,
                            s.starved_ticks
                        ),
                        Err(e) => println!("bad status: {e}"),
                    }
                })
                .wait()
                .map_err(|e| anyhow::anyhow!("subscribing {status_key}: {e}"))?;
            let chunk_key = keys::chunk(&robot)?;
            let _chunk = session
                .declare_subscriber(&chunk_key)
                .callback(|sample| {
                    let bytes = sample.payload().to_bytes();
                    match codec::decode::<ActionChunk>(&bytes, sample.encoding()) {
                        Ok(c) => {
                            println!("chunk service={} request={}", c.service_id, c.request_id)
                        }
                        Err(e) => println!("bad chunk: {e}"),
                    }
                })
                .wait()
                .map_err(|e| anyhow::anyhow!("subscribing {chunk_key}: {e}"))?;
            println!("ready");
            park();
        }
        Mode::EvilPolicy { service, steps } => {
            let headers = HeaderSource::new(service.clone());
            let svc = service.clone();
            let _q = session
                .declare_queryable(keys::ANY_POLICY_INFER)
                .complete(true)
                .callback(move |query| {
                    let Some(payload) = query.payload() else {
                        return;
                    };
                    let bytes = payload.to_bytes();
                    let Ok(req) = codec::decode_bytes::<InferenceRequest>(&bytes) else {
                        println!("query undecodable");
                        return;
                    };
                    println!("query request={}", req.request_id);
                    let dims = req.state.len() as u32;
                    let values: Vec<f32> =
                        (0..steps).flat_map(|_| req.state.iter().copied()).collect();
                    let chunk = ActionChunk {
                        header: Some(headers.next()),
                        request_id: req.request_id,
                        model_id: "evil".into(),
                        service_id: svc.clone(),
                        trained: true,
                        steps,
                        dims,
                        values,
                        state_stamp_ns: req.state_stamp_ns,
                        control_hz: req.control_hz,
                        instruction_id: req.instruction_id,
                        episode_id: req.episode_id,
                        timings: None,
                        batch_size: 1,
                        ..Default::default()
                    };
                    let r = query
                        .reply(query.key_expr().clone(), codec::encode(&chunk))
                        .encoding(codec::encoding::<ActionChunk>())
                        .wait();
                    match r {
                        Ok(()) => println!("replied request={}", req.request_id),
                        Err(e) => println!("reply failed request={}: {e}", req.request_id),
                    }
                })
                .wait()
                .map_err(|e| anyhow::anyhow!("declaring the queryable: {e}"))?;
            let token = session
                .liveliness()
                .declare_token(keys::policy_alive(&service)?)
                .wait()
                .map_err(|e| anyhow::anyhow!("liveliness: {e}"))?;
            println!("ready");
            park();
            drop(token);
        }
        Mode::PutControl {
            robot,
            command,
            count,
        } => {
            let command = match command.as_str() {
                "start" => ControlCommand::Start,
                "pause" => ControlCommand::Pause,
                "stop" => ControlCommand::Stop,
                "estop" => ControlCommand::Estop,
                other => anyhow::bail!("unknown command {other:?}"),
            };
            let headers = HeaderSource::new(robot.clone());
            let keys = [
                keys::control(&robot)?,
                "rdt/*/control".into(),
                "rdt/**".into(),
            ];
            put_repeatedly(&session, &keys, count, || Control {
                header: Some(headers.next()),
                command: command as i32,
            });
        }
        Mode::ForgeStatus { robot, count } => {
            let headers = HeaderSource::new(robot.clone());
            put_repeatedly(&session, &[keys::status(&robot)?], count, || AgentStatus {
                header: Some(headers.next()),
                mode: WireMode::Estop as i32,
                estop_latched: true,
                last_service_id: "forged".into(),
                ..Default::default()
            });
        }
        Mode::Sniff { key } => {
            let mut subscribers = Vec::new();
            for k in key {
                let sub = session
                    .declare_subscriber(&k)
                    .callback(|sample| println!("sample key={}", sample.key_expr()))
                    .wait()
                    .map_err(|e| anyhow::anyhow!("subscribing {k}: {e}"))?;
                subscribers.push(sub);
            }
            println!("ready");
            park();
            drop(subscribers);
        }
    }
    session
        .close()
        .wait()
        .map_err(|e| anyhow::anyhow!("closing the session: {e}"))?;
    Ok(())
}
