//! Serving action chunks over Zenoh: `policy-service serve` and its in-process API.
//!
//! A service publishes a PolicyStatus on `rdt/policy/<service>/status` every second, holds the
//! liveliness token `rdt/policy/<service>/alive`, and answers inference queries: each carries a
//! self-contained InferenceRequest; the answer is an ActionChunk on `rdt/policy/<service>/infer`,
//! or an ErrorReply (sent with `reply_err`) that says what was wrong.
//!
//! Replicas: by default (`anycast = true`) a service declares one *complete* queryable on the
//! whole inference key space `rdt/policy/*/infer`. Zenoh's default `QueryTarget::BestMatching`
//! sends a query to a single complete queryable that covers its key when there is one, so with N
//! replicas exactly one computes each request; when it dies its declaration goes with it and the
//! next query reaches another (measured: the first query after a SIGKILL gets "no reply" within
//! about a millisecond, the next one is served by the survivor). Had each service declared only
//! `rdt/policy/<service>/infer`, no queryable would cover `rdt/policy/*/infer` and BestMatching
//! would deliver every query to every replica: all compute, and with Zenoh's default reply
//! consolidation the first answer is held back until the slowest replica is done. The price of
//! anycast is that a query addressed to one service's key may be answered by another replica (the
//! chunk's `service_id` says which; the reply comes on the key asked for), so services with
//! *different* models that agents address by name set `anycast = false`. Clients should ask with
//! `ConsolidationMode::None` (see [`client`]).
//!
//! Modules:
//! - [`config`] reads `policy.toml`.
//! - [`request`] decodes, validates and maps one request to model inputs.
//! - [`batcher`] is the queue that groups concurrent requests into one forward pass.
//! - [`deadline`] orders requests by when their robots run dry and refuses hopeless ones.
//! - [`model`] holds RDT + SigLIP + the language path, loaded from the config, run on a batch.
//! - [`small`] is the built-in demo model that needs no downloaded file.
//! - [`status`] keeps counters and latency percentiles and builds PolicyStatus.
//! - [`service`] runs the queryable, the worker threads and the [`ServiceHandle`].
//! - [`client`] is the asking side, with the query settings replicas rely on.
//! - [`bench_serve`] is `policy-service bench-serve`.
//!
//! ```no_run
//! use policy_service::serve::{ServeConfig, Service};
//! let handle = Service::start(ServeConfig::random("demo", "small"))?;
//! println!("serving on {}", handle.infer_key());
//! handle.stop();
//! # Ok::<(), policy_service::serve::ServeError>(())
//! ```

pub mod batcher;
pub mod bench_serve;
pub mod client;
pub mod config;
pub mod deadline;
pub mod model;
pub mod request;
pub mod service;
pub mod small;
pub mod status;

pub use config::ServeConfig;
pub use service::{ServeError, Service, ServiceHandle};
pub use status::StatsSnapshot;
