//! Serving action chunks over Zenoh: `policy-service serve` and its in-process API.
//!
//! A service declares the queryable `rdt/policy/<service>/infer` and the liveliness token
//! `rdt/policy/<service>/alive`, and publishes a PolicyStatus on `rdt/policy/<service>/status`
//! every second. Each query carries a self-contained InferenceRequest; the answer is an
//! ActionChunk, or an ErrorReply (sent with `reply_err`) that says what was wrong.
//!
//! - [`config`]: `policy.toml`.
//! - [`request`]: decode, validate and map one request to model inputs.
//! - [`batcher`]: the queue that groups concurrent requests into one forward pass.
//! - [`model`]: RDT + SigLIP + the language path, loaded from the config, run on a batch.
//! - [`small`]: the built-in demo model that needs no downloaded file.
//! - [`status`]: counters, latency percentiles and the PolicyStatus message.
//! - [`service`]: the queryable, the worker threads and the [`ServiceHandle`].
//! - [`client`]: the asking side, with the query settings replicas rely on.
//! - [`bench_serve`]: `policy-service bench-serve`.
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
pub mod model;
pub mod request;
pub mod service;
pub mod small;
pub mod status;

pub use config::ServeConfig;
pub use service::{ServeError, Service, ServiceHandle};
pub use status::StatsSnapshot;
