//! What the serve tests share: a small random-weights service on a loopback port and a client
//! session connected to it. Every test file uses its own ports (scouting is off).
#![allow(dead_code)]

use policy_service::serve::{ServeConfig, Service, ServiceHandle};
use schemas::transport::ZenohSettings;
use std::time::{Duration, Instant};
use zenoh::Wait;

/// The small demo model, random weights, listening on `127.0.0.1:<port>`.
pub fn small_config(service_id: &str, port: u16) -> ServeConfig {
    let mut cfg = ServeConfig::random(service_id, "small");
    cfg.zenoh = ZenohSettings::loopback(Some(port), &[]);
    cfg.batching.preprocess_workers = 1;
    cfg.status_period_ms = 200;
    cfg
}

pub fn start(cfg: ServeConfig) -> ServiceHandle {
    Service::start(cfg).expect("service starts")
}

/// Starts the service of `cfg` (listening on `port`) and a client connected to it, once the
/// service is visible.
pub fn start_with_client(cfg: ServeConfig, port: u16) -> (ServiceHandle, zenoh::Session) {
    let service = start(cfg);
    let session = client(&[port]);
    wait_for_services(&session, 1);
    (service, session)
}

/// A client peer connected to the given loopback ports.
pub fn client(ports: &[u16]) -> zenoh::Session {
    let cfg = ZenohSettings::loopback(None, ports).to_config().unwrap();
    zenoh::open(cfg).wait().unwrap()
}

/// Waits until `n` policy services are visible through their liveliness tokens.
pub fn wait_for_services(session: &zenoh::Session, n: usize) -> Vec<String> {
    let deadline = Instant::now() + Duration::from_secs(20);
    loop {
        let replies = session
            .liveliness()
            .get(schemas::keys::ANY_POLICY_ALIVE)
            .timeout(Duration::from_secs(1))
            .wait()
            .unwrap();
        let mut keys = Vec::new();
        while let Ok(r) = replies.recv() {
            if let Ok(s) = r.result() {
                keys.push(s.key_expr().to_string());
            }
        }
        if keys.len() >= n {
            keys.sort();
            return keys;
        }
        assert!(
            Instant::now() < deadline,
            "only {keys:?} of {n} services came up"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
}

pub const TIMEOUT: Duration = Duration::from_secs(30);
