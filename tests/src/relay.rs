//! A TCP relay that delays every segment it forwards, for kernels without `tc netem`.
//!
//! For each accepted connection the relay dials the target and runs one pump per direction.
//! A pump's reader takes whatever the socket returns (one read = one "segment"), stamps it
//! with a due time `max(now + d, previous due)` where `d` is drawn uniformly from
//! `delay ± jitter`, and queues it; the pump's writer sleeps until each segment is due and
//! writes it. Order is preserved (the due times never decrease), so this behaves like a path
//! with a variable one-way delay and no loss, as TCP over netem without reordering would.
//! The relay acknowledges bytes at once (it is a TCP endpoint), so the sender's window does
//! not shrink with the delay; the queue per direction is bounded by `max_queued_segments`.

use rand::{Rng, SeedableRng};
use std::io::{self, Read, Write};
use std::net::{Shutdown, SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{self, Receiver, SyncSender};
use std::sync::Arc;
use std::thread;
use std::time::{Duration, Instant};

/// One forwarding rule: connections accepted on `listen` are relayed to `target`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Route {
    pub listen: SocketAddr,
    pub target: SocketAddr,
}

impl std::str::FromStr for Route {
    type Err = RelayError;

    /// `LISTEN=TARGET`, e.g. `10.0.1.2:7447=10.0.0.2:7447`.
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let bad = || RelayError::BadRoute(s.to_string());
        let (l, t) = s.split_once('=').ok_or_else(bad)?;
        Ok(Route {
            listen: l.trim().parse().map_err(|_| bad())?,
            target: t.trim().parse().map_err(|_| bad())?,
        })
    }
}

/// How segments are delayed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DelayModel {
    /// Mean one-way delay added to each segment.
    pub delay: Duration,
    /// Half-width of the uniform jitter around `delay`.
    pub jitter: Duration,
    /// Segments queued per direction before the reader stops reading (back-pressure).
    pub max_queued_segments: usize,
}

impl Default for DelayModel {
    fn default() -> Self {
        DelayModel {
            delay: Duration::from_millis(20),
            jitter: Duration::from_millis(5),
            max_queued_segments: 4096,
        }
    }
}

impl DelayModel {
    fn draw(&self, rng: &mut impl Rng) -> Duration {
        let j = self.jitter.as_secs_f64();
        let base = self.delay.as_secs_f64();
        let d = if j > 0.0 {
            base + rng.random_range(-j..=j)
        } else {
            base
        };
        Duration::from_secs_f64(d.max(0.0))
    }
}

/// A relay that could not be set up.
#[derive(Debug, thiserror::Error)]
pub enum RelayError {
    #[error("route {0:?}: expected LISTEN_ADDR=TARGET_ADDR, e.g. 10.0.1.2:7447=10.0.0.2:7447")]
    BadRoute(String),
    #[error("listening on {addr}: {source}")]
    Listen { addr: SocketAddr, source: io::Error },
}

/// Counters over the relay's lifetime (all connections, both directions).
#[derive(Debug, Default)]
pub struct RelayStats {
    pub connections: AtomicU64,
    pub segments: AtomicU64,
    pub bytes: AtomicU64,
    /// Sum of the delays applied (due time minus arrival), in microseconds.
    pub delay_us_sum: AtomicU64,
}

impl RelayStats {
    /// Mean delay applied per segment so far.
    pub fn mean_delay(&self) -> Option<Duration> {
        let n = self.segments.load(Ordering::Relaxed);
        (n > 0).then(|| Duration::from_micros(self.delay_us_sum.load(Ordering::Relaxed) / n))
    }
}

/// A running relay; dropping it stops accepting (open connections run until they close).
pub struct Relay {
    local: Vec<SocketAddr>,
    stop: Arc<AtomicBool>,
    pub stats: Arc<RelayStats>,
    acceptors: Vec<thread::JoinHandle<()>>,
}

impl Relay {
    /// Binds every route's listen address and starts forwarding.
    pub fn start(routes: &[Route], model: DelayModel, seed: u64) -> Result<Relay, RelayError> {
        let stop = Arc::new(AtomicBool::new(false));
        let stats = Arc::new(RelayStats::default());
        let mut local = Vec::new();
        let mut acceptors = Vec::new();
        for (i, route) in routes.iter().enumerate() {
            let listener =
                TcpListener::bind(route.listen).map_err(|source| RelayError::Listen {
                    addr: route.listen,
                    source,
                })?;
            let addr = listener.local_addr().map_err(|source| RelayError::Listen {
                addr: route.listen,
                source,
            })?;
            listener
                .set_nonblocking(true)
                .map_err(|source| RelayError::Listen { addr, source })?;
            local.push(addr);
            let target = route.target;
            let stop = stop.clone();
            let stats = stats.clone();
            let seed = seed.wrapping_add(1000 * i as u64);
            acceptors.push(thread::spawn(move || {
                accept_loop(listener, target, model, seed, stop, stats)
            }));
        }
        Ok(Relay {
            local,
            stop,
            stats,
            acceptors,
        })
    }

    /// The bound listen addresses, in route order (useful with port 0).
    pub fn local_addrs(&self) -> &[SocketAddr] {
        &self.local
    }
}

impl Drop for Relay {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        for a in self.acceptors.drain(..) {
            let _ = a.join();
        }
    }
}

fn accept_loop(
    listener: TcpListener,
    target: SocketAddr,
    model: DelayModel,
    seed: u64,
    stop: Arc<AtomicBool>,
    stats: Arc<RelayStats>,
) {
    let mut n = 0u64;
    while !stop.load(Ordering::Relaxed) {
        match listener.accept() {
            Ok((client, peer)) => {
                n += 1;
                let stats = stats.clone();
                let seed = seed.wrapping_add(2 * n);
                thread::spawn(move || {
                    if let Err(e) = relay_connection(client, target, model, seed, &stats) {
                        eprintln!("delay-relay: {peer} -> {target}: {e}");
                    }
                });
            }
            Err(e) if e.kind() == io::ErrorKind::WouldBlock => {
                thread::sleep(Duration::from_millis(5))
            }
            Err(e) => {
                eprintln!("delay-relay: accept: {e}");
                thread::sleep(Duration::from_millis(50));
            }
        }
    }
}

fn relay_connection(
    client: TcpStream,
    target: SocketAddr,
    model: DelayModel,
    seed: u64,
    stats: &Arc<RelayStats>,
) -> io::Result<()> {
    client.set_nonblocking(false)?;
    let server = TcpStream::connect_timeout(&target, Duration::from_secs(5))?;
    client.set_nodelay(true)?;
    server.set_nodelay(true)?;
    stats.connections.fetch_add(1, Ordering::Relaxed);
    let up = spawn_pump(client.try_clone()?, server.try_clone()?, model, seed, stats);
    let down = spawn_pump(server, client, model, seed + 1, stats);
    for p in [up, down] {
        let _ = p.reader.join();
        let _ = p.writer.join();
    }
    Ok(())
}

struct Pump {
    reader: thread::JoinHandle<()>,
    writer: thread::JoinHandle<()>,
}

enum Segment {
    Data { due: Instant, bytes: Vec<u8> },
    Eof { due: Instant },
}

/// Forwards `from` -> `to` with delays. If writing to `to` fails (its peer is gone), the pump
/// keeps reading `from` and drops the bytes until `from` ends, so the other direction's
/// segments still in flight are delivered, as they would be on a real path, and `from` is never
/// closed with unread data (which would make the kernel reset it and discard what its peer had
/// not read yet).
fn spawn_pump(
    mut from: TcpStream,
    mut to: TcpStream,
    model: DelayModel,
    seed: u64,
    stats: &Arc<RelayStats>,
) -> Pump {
    let (tx, rx): (SyncSender<Segment>, Receiver<Segment>) =
        mpsc::sync_channel(model.max_queued_segments.max(1));
    let stats_r = stats.clone();
    let reader = thread::spawn(move || {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut last_due = Instant::now();
        let mut buf = vec![0u8; 64 * 1024];
        loop {
            let n = match from.read(&mut buf) {
                Ok(n) => n,
                Err(e) if e.kind() == io::ErrorKind::Interrupted => continue,
                // A reset ends the stream like a close does.
                Err(_) => 0,
            };
            let now = Instant::now();
            let due = (now + model.draw(&mut rng)).max(last_due);
            last_due = due;
            if n == 0 {
                let _ = tx.send(Segment::Eof { due });
                return;
            }
            stats_r.segments.fetch_add(1, Ordering::Relaxed);
            stats_r.bytes.fetch_add(n as u64, Ordering::Relaxed);
            stats_r
                .delay_us_sum
                .fetch_add((due - now).as_micros() as u64, Ordering::Relaxed);
            if tx
                .send(Segment::Data {
                    due,
                    bytes: buf[..n].to_vec(),
                })
                .is_err()
            {
                return;
            }
        }
    });
    let writer = thread::spawn(move || {
        let mut broken = false;
        for seg in rx {
            if broken {
                if let Segment::Eof { .. } = seg {
                    return;
                }
                continue;
            }
            let due = match &seg {
                Segment::Data { due, .. } | Segment::Eof { due } => *due,
            };
            let now = Instant::now();
            if due > now {
                thread::sleep(due - now);
            }
            match seg {
                Segment::Data { bytes, .. } => broken = to.write_all(&bytes).is_err(),
                Segment::Eof { .. } => {
                    let _ = to.shutdown(Shutdown::Write);
                    return;
                }
            }
        }
    });
    Pump { reader, writer }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn echo_server() -> SocketAddr {
        let l = TcpListener::bind("127.0.0.1:0").unwrap();
        let addr = l.local_addr().unwrap();
        thread::spawn(move || {
            for s in l.incoming() {
                let mut s = s.unwrap();
                thread::spawn(move || {
                    let mut r = s.try_clone().unwrap();
                    let _ = io::copy(&mut r, &mut s);
                });
            }
        });
        addr
    }

    #[test]
    fn round_trips_take_twice_the_delay_and_bytes_stay_in_order() {
        let target = echo_server();
        let relay = Relay::start(
            &[Route {
                listen: "127.0.0.1:0".parse().unwrap(),
                target,
            }],
            DelayModel::default(),
            7,
        )
        .unwrap();
        let mut s = TcpStream::connect(relay.local_addrs()[0]).unwrap();
        s.set_nodelay(true).unwrap();
        s.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
        let mut rtts = Vec::new();
        for i in 0..20u32 {
            let msg = i.to_le_bytes();
            let t = Instant::now();
            s.write_all(&msg).unwrap();
            let mut back = [0u8; 4];
            s.read_exact(&mut back).unwrap();
            rtts.push(t.elapsed());
            assert_eq!(back, msg);
        }
        // Two relay passes, each 15..25 ms: never faster than 30 ms. Scheduling only adds, and
        // on a shared machine one stall can stretch a round trip, so the upper bound is on the
        // median (the applied delays themselves are checked against the model below).
        for rtt in &rtts {
            assert!(*rtt >= Duration::from_millis(30), "{rtt:?}");
        }
        let mean = rtts.iter().sum::<Duration>() / rtts.len() as u32;
        assert!(
            mean > Duration::from_millis(35),
            "mean {mean:?} of {rtts:?}"
        );
        let mut sorted = rtts.clone();
        sorted.sort();
        let median = sorted[sorted.len() / 2];
        assert!(
            median < Duration::from_millis(60),
            "median {median:?} of {rtts:?}"
        );
        let spread = rtts
            .iter()
            .max()
            .unwrap()
            .saturating_sub(*rtts.iter().min().unwrap());
        assert!(spread >= Duration::from_millis(3), "no jitter: {rtts:?}");

        // A burst of many small writes arrives complete and in order.
        let payload: Vec<u8> = (0..200_000u32).map(|i| (i % 251) as u8).collect();
        let mut writer = s.try_clone().unwrap();
        let sent = payload.clone();
        let w = thread::spawn(move || {
            for c in sent.chunks(997) {
                writer.write_all(c).unwrap();
            }
        });
        let mut got = vec![0u8; payload.len()];
        s.read_exact(&mut got).unwrap();
        w.join().unwrap();
        assert!(got == payload, "bytes reordered or corrupted");
        let mean_applied = relay.stats.mean_delay().unwrap();
        assert!(
            (Duration::from_millis(15)..=Duration::from_millis(25)).contains(&mean_applied),
            "{mean_applied:?}"
        );
    }

    /// A client that sends a last message and vanishes (its socket reset while the server is
    /// still talking to it) must not lose that message: it is already on the "wire".
    #[test]
    fn data_in_flight_survives_the_other_direction_breaking() {
        let l = TcpListener::bind("127.0.0.1:0").unwrap();
        let target = l.local_addr().unwrap();
        let (got_tx, got_rx) = mpsc::channel();
        thread::spawn(move || {
            let (mut s, _) = l.accept().unwrap();
            let mut w = s.try_clone().unwrap();
            // Keep talking to the client so the relay's write towards it fails once it is gone.
            thread::spawn(move || while w.write_all(&[0u8; 1024]).is_ok() {});
            let mut got = Vec::new();
            let _ = s.read_to_end(&mut got);
            let _ = got_tx.send(got);
        });
        let relay = Relay::start(
            &[Route {
                listen: "127.0.0.1:0".parse().unwrap(),
                target,
            }],
            DelayModel::default(),
            3,
        )
        .unwrap();
        let mut c = TcpStream::connect(relay.local_addrs()[0]).unwrap();
        let mut first = [0u8; 1024];
        c.read_exact(&mut first).unwrap();
        c.write_all(b"LAST WORDS").unwrap();
        // Unread data in our buffer: closing now sends a reset, not a FIN.
        drop(c);
        let got = got_rx.recv_timeout(Duration::from_secs(5)).unwrap();
        assert_eq!(got, b"LAST WORDS");
    }

    #[test]
    fn routes_parse_and_reject_nonsense() {
        let r: Route = "10.0.1.2:7447=10.0.0.2:7447".parse().unwrap();
        assert_eq!(r.target.port(), 7447);
        assert!("10.0.1.2:7447".parse::<Route>().is_err());
        assert!("a=b".parse::<Route>().is_err());
    }
}
