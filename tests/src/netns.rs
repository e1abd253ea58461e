//! Network namespaces for deployment tests: one per host, joined through veth pairs to a
//! bridge that lives in a fourth "wan" namespace, with a one-way delay on every path.
//!
//! ```text
//!   ns robot  10.77.0.2 ─veth─┐
//!   ns gpu    10.77.0.3 ─veth─┼─ br0 (ns wan, 10.77.0.1)
//!   ns console 10.77.0.4 ─veth┘
//! ```
//!
//! Every host also has a *public* address `10.77.1.<n>`, the one other hosts dial. With
//! `tc netem` available the public address sits on the host's own veth and netem delays the
//! veth's egress. Without netem the public addresses sit on the bridge and a `delay-relay`
//! process in the wan namespace forwards each exposed port to the host's private address
//! with the delay, so every cross-host byte pays it. Nothing touches the root namespace
//! besides the `ip netns` entries, and everything is deleted on drop (deleting a namespace
//! deletes its veth ends and the bridge). Namespaces left behind by a killed test run are
//! swept at the next creation.

use std::collections::BTreeMap;
use std::net::{Ipv4Addr, SocketAddrV4};
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Duration;

use crate::Proc;

const NS_PREFIX: &str = "rdtnet-";

/// Why a topology could not be built.
#[derive(Debug, thiserror::Error)]
pub enum NetnsError {
    /// Namespaces cannot be made here (not root, no `ip`, no kernel support): tests skip.
    #[error("network namespaces unavailable: {0}")]
    Unavailable(String),
    #[error("`{command}` failed: {stderr}")]
    Command { command: String, stderr: String },
    #[error("starting the delay relay: {0}")]
    Relay(String),
}

/// How the delay between hosts is made.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DelayMethod {
    /// `tc qdisc ... netem delay D J` on each host's veth.
    Netem,
    /// A delaying TCP relay in the wan namespace, for each exposed port.
    Relay,
}

/// What to build.
#[derive(Debug, Clone)]
pub struct TopologySpec<'a> {
    /// Host names, e.g. `["robot", "gpu", "console"]` (letters and digits, short).
    pub hosts: &'a [&'a str],
    /// Ports that hosts listen on and others dial: `(host, port)`.
    pub exposed: &'a [(&'a str, u16)],
    pub delay_ms: f64,
    pub jitter_ms: f64,
    /// The `delay-relay` program (used when netem is missing).
    pub relay_program: &'a Path,
    /// Where the relay's log goes.
    pub log_dir: &'a Path,
}

/// One host of a topology.
#[derive(Debug, Clone)]
pub struct Host {
    pub name: String,
    /// The namespace the host's processes run in.
    pub ns: String,
    /// Its own address (what it listens on).
    pub private: Ipv4Addr,
    /// The address other hosts dial.
    pub public: Ipv4Addr,
}

/// A built topology; dropping it kills the relay and deletes every namespace it made.
pub struct Topology {
    pub method: DelayMethod,
    pub wan_ns: String,
    /// The wan namespace's own address (the relay's source address towards hosts).
    pub wan_addr: Ipv4Addr,
    hosts: BTreeMap<String, Host>,
    created: Vec<String>,
    relay: Option<Proc>,
}

fn run(args: &[&str]) -> Result<String, NetnsError> {
    let out = Command::new(args[0])
        .args(&args[1..])
        .stdin(Stdio::null())
        .output()
        .map_err(|e| NetnsError::Command {
            command: args.join(" "),
            stderr: e.to_string(),
        })?;
    if out.status.success() {
        Ok(String::from_utf8_lossy(&out.stdout).into_owned())
    } else {
        Err(NetnsError::Command {
            command: args.join(" "),
            stderr: String::from_utf8_lossy(&out.stderr).trim().to_string(),
        })
    }
}

/// Deletes namespaces left by earlier runs whose process is gone.
fn sweep_stale() {
    let Ok(list) = run(&["ip", "netns", "list"]) else {
        return;
    };
    for line in list.lines() {
        let name = line.split_whitespace().next().unwrap_or("");
        let Some(rest) = name.strip_prefix(NS_PREFIX) else {
            continue;
        };
        let pid = rest.split('-').next().and_then(|p| p.parse::<u32>().ok());
        if let Some(pid) = pid {
            if !Path::new(&format!("/proc/{pid}")).exists() {
                let _ = run(&["ip", "netns", "del", name]);
            }
        }
    }
}

impl Topology {
    /// Builds the namespaces, links and delays. Returns [`NetnsError::Unavailable`] where this
    /// machine cannot make namespaces at all.
    pub fn create(spec: &TopologySpec) -> Result<Topology, NetnsError> {
        use std::sync::atomic::{AtomicU32, Ordering};
        static COUNTER: AtomicU32 = AtomicU32::new(0);
        let n = COUNTER.fetch_add(1, Ordering::Relaxed);
        let pid = std::process::id();
        if n == 0 {
            sweep_stale();
        }
        let base = format!("{NS_PREFIX}{pid}-{n}");
        let wan_ns = format!("{base}-wan");
        let mut topo = Topology {
            method: DelayMethod::Relay,
            wan_ns: wan_ns.clone(),
            wan_addr: Ipv4Addr::new(10, 77, 0, 1),
            hosts: BTreeMap::new(),
            created: Vec::new(),
            relay: None,
        };
        // The first namespace tells whether namespaces work here at all.
        run(&["ip", "netns", "add", &wan_ns])
            .map_err(|e| NetnsError::Unavailable(e.to_string()))?;
        topo.created.push(wan_ns.clone());
        let w = wan_ns.as_str();
        run(&["ip", "-n", w, "link", "set", "lo", "up"])?;
        run(&["ip", "-n", w, "link", "add", "br0", "type", "bridge"])?;
        run(&["ip", "-n", w, "addr", "add", "10.77.0.1/16", "dev", "br0"])?;
        run(&["ip", "-n", w, "link", "set", "br0", "up"])?;

        for (i, name) in spec.hosts.iter().enumerate() {
            let ns = format!("{base}-{name}");
            run(&["ip", "netns", "add", &ns])?;
            topo.created.push(ns.clone());
            let host_if = format!("v{pid:x}{n}h{i}");
            let wan_if = format!("v{pid:x}{n}w{i}");
            run(&[
                "ip", "link", "add", &host_if, "netns", &ns, "type", "veth", "peer", "name",
                &wan_if, "netns", w,
            ])?;
            let private = Ipv4Addr::new(10, 77, 0, 2 + i as u8);
            let public = Ipv4Addr::new(10, 77, 1, 2 + i as u8);
            run(&["ip", "-n", &ns, "link", "set", "lo", "up"])?;
            run(&["ip", "-n", &ns, "link", "set", &host_if, "name", "eth0"])?;
            run(&[
                "ip",
                "-n",
                &ns,
                "addr",
                "add",
                &format!("{private}/16"),
                "dev",
                "eth0",
            ])?;
            run(&["ip", "-n", &ns, "link", "set", "eth0", "up"])?;
            run(&["ip", "-n", w, "link", "set", &wan_if, "master", "br0"])?;
            run(&["ip", "-n", w, "link", "set", &wan_if, "up"])?;
            topo.hosts.insert(
                name.to_string(),
                Host {
                    name: name.to_string(),
                    ns,
                    private,
                    public,
                },
            );
        }

        // netem where the kernel has it, else the relay.
        let delay = format!("{}ms", spec.delay_ms);
        let jitter = format!("{}ms", spec.jitter_ms);
        let first = topo.hosts.values().next().map(|h| h.ns.clone());
        let netem = first.is_some_and(|ns| {
            run(&[
                "ip", "netns", "exec", &ns, "tc", "qdisc", "add", "dev", "eth0", "root", "netem",
                "delay", &delay, &jitter,
            ])
            .is_ok()
        });
        if netem {
            topo.method = DelayMethod::Netem;
            for h in topo.hosts.values().skip(1) {
                run(&[
                    "ip", "netns", "exec", &h.ns, "tc", "qdisc", "add", "dev", "eth0", "root",
                    "netem", "delay", &delay, &jitter,
                ])?;
            }
            for h in topo.hosts.values() {
                run(&[
                    "ip",
                    "-n",
                    &h.ns,
                    "addr",
                    "add",
                    &format!("{}/16", h.public),
                    "dev",
                    "eth0",
                ])?;
            }
        } else {
            topo.method = DelayMethod::Relay;
            for h in topo.hosts.values() {
                run(&[
                    "ip",
                    "-n",
                    w,
                    "addr",
                    "add",
                    &format!("{}/16", h.public),
                    "dev",
                    "br0",
                ])?;
            }
            let mut args: Vec<String> = vec![
                "--delay-ms".into(),
                spec.delay_ms.to_string(),
                "--jitter-ms".into(),
                spec.jitter_ms.to_string(),
            ];
            for (host, port) in spec.exposed {
                let h = topo.host(host);
                args.push(format!("{}:{port}={}:{port}", h.public, h.private));
            }
            let mut cmd = topo.command_in(w, spec.relay_program);
            cmd.args(&args);
            let relay = Proc::spawn("delay-relay", cmd, spec.log_dir)
                .map_err(|e| NetnsError::Relay(e.to_string()))?;
            relay
                .wait_for_lines(
                    |l| l.starts_with("listening"),
                    spec.exposed.len(),
                    Duration::from_secs(10),
                )
                .map_err(|e| NetnsError::Relay(e.to_string()))?;
            topo.relay = Some(relay);
        }
        Ok(topo)
    }

    /// A host by name. Panics on a name not in the spec (a test bug).
    pub fn host(&self, name: &str) -> &Host {
        self.hosts
            .get(name)
            .unwrap_or_else(|| panic!("no host {name:?} in this topology"))
    }

    /// A command that runs `program` inside host `name`'s namespace. `ip netns exec` execs the
    /// program, so the child's pid is the program's and killing it kills the program.
    pub fn command(&self, name: &str, program: impl AsRef<std::ffi::OsStr>) -> Command {
        self.command_in(&self.host(name).ns, program)
    }

    fn command_in(&self, ns: &str, program: impl AsRef<std::ffi::OsStr>) -> Command {
        let mut c = Command::new("ip");
        c.args(["netns", "exec", ns]).arg(program);
        c
    }

    /// `proto/<public address of host>:<port>`, what other hosts dial.
    pub fn endpoint(&self, proto: &str, name: &str, port: u16) -> String {
        format!("{proto}/{}:{port}", self.host(name).public)
    }

    /// `proto/<private address of host>:<port>`, what the host itself listens on.
    pub fn listen_endpoint(&self, proto: &str, name: &str, port: u16) -> String {
        let h = self.host(name);
        let addr = match self.method {
            DelayMethod::Netem => h.public,
            DelayMethod::Relay => h.private,
        };
        format!("{proto}/{addr}:{port}")
    }

    /// Established TCP connections inside a host's namespace, as (local, remote).
    pub fn established_tcp(
        &self,
        name: &str,
    ) -> Result<Vec<(SocketAddrV4, SocketAddrV4)>, NetnsError> {
        let text = run(&[
            "ip",
            "netns",
            "exec",
            &self.host(name).ns,
            "cat",
            "/proc/net/tcp",
        ])?;
        Ok(parse_proc_net_tcp(&text))
    }

    /// Addresses whose use from host `name` would bypass the delay: in relay mode, the
    /// other hosts' private addresses (the relay only listens on public ones). With netem
    /// every path is delayed, so there are none.
    pub fn bypass_addresses(&self, name: &str) -> Vec<Ipv4Addr> {
        match self.method {
            DelayMethod::Netem => Vec::new(),
            DelayMethod::Relay => self
                .hosts
                .values()
                .filter(|h| h.name != name)
                .map(|h| h.private)
                .collect(),
        }
    }

    /// The relay process (relay mode only), e.g. to read its log.
    pub fn relay(&self) -> Option<&Proc> {
        self.relay.as_ref()
    }
}

impl Drop for Topology {
    fn drop(&mut self) {
        // Kill the relay before its namespace goes.
        self.relay.take();
        for ns in self.created.iter().rev() {
            if let Err(e) = run(&["ip", "netns", "del", ns]) {
                eprintln!("netns cleanup: {e}");
            }
        }
    }
}

/// Parses `/proc/net/tcp` (IPv4) into (local, remote) pairs of ESTABLISHED sockets.
pub fn parse_proc_net_tcp(text: &str) -> Vec<(SocketAddrV4, SocketAddrV4)> {
    fn addr(s: &str) -> Option<SocketAddrV4> {
        let (ip, port) = s.split_once(':')?;
        let ip = u32::from_str_radix(ip, 16).ok()?;
        let port = u16::from_str_radix(port, 16).ok()?;
        // The kernel prints the address in host byte order of a network-order u32.
        Some(SocketAddrV4::new(Ipv4Addr::from(u32::from_be(ip)), port))
    }
    text.lines()
        .skip(1)
        .filter_map(|l| {
            let f: Vec<&str> = l.split_whitespace().collect();
            if f.len() < 4 || f[3] != "01" {
                return None;
            }
            Some((addr(f[1])?, addr(f[2])?))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn proc_net_tcp_lines_parse() {
        let text = "  sl  local_address rem_address   st tx_queue rx_queue\n\
   0: 0200004D:1D17 0100004D:A1B2 01 00000000:00000000 00:00000000 00000000     0\n\
   1: 0100007F:1F90 00000000:0000 0A 00000000:00000000 00:00000000 00000000     0\n";
        let v = parse_proc_net_tcp(text);
        assert_eq!(v.len(), 1);
        assert_eq!(v[0].0, "77.0.0.2:7447".parse().unwrap());
        assert_eq!(v[0].1, "77.0.0.1:41394".parse().unwrap());
    }
}
