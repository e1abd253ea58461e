//! A service started from a `policy.toml` that points at weight files on disk, loaded through
//! the same strict loaders a user's checkpoints go through (RDT safetensors in a model
//! directory, a SigLIP safetensors file, precomputed instruction embeddings), reports itself as
//! trained, and refuses instructions it has no embedding for. The file names its weights
//! relative to itself, so it is loaded from another working directory than its own.

mod serve_common;

use candle_core::{Device, Tensor};
use policy_service::encoders::siglip;
use policy_service::rdt::RdtRunner;
use policy_service::serve::bench_serve::SimulatedRobot;
use policy_service::serve::client::{self, ClientError};
use policy_service::serve::{small, ServeConfig, Service};
use schemas::messages::ErrorKind;
use serve_common::*;
use std::collections::HashMap;
use std::path::PathBuf;

const PORT: u16 = 27451;

fn scratch_dir() -> PathBuf {
    let dir = std::env::temp_dir().join(format!("serve_checkpoint_{}", std::process::id()));
    std::fs::create_dir_all(dir.join("rdt")).unwrap();
    dir
}

#[test]
fn a_service_from_checkpoint_files_is_trained_and_refuses_unknown_instructions() {
    let dir = scratch_dir();
    // RDT weights in the official layout (a model directory).
    RdtRunner::init_weights(
        small::runner_config(),
        7,
        &dir.join("rdt/model.safetensors"),
    )
    .unwrap();
    // A SigLIP tower file with HF names.
    let dev = Device::Cpu;
    let vision: HashMap<String, Tensor> = siglip::expected_weights(&small::vision_config())
        .into_iter()
        .map(|(name, shape)| {
            let t = (Tensor::randn(0f32, 1.0, shape.as_slice(), &dev).unwrap() * 0.05).unwrap();
            (name, t)
        })
        .collect();
    candle_core::safetensors::save(&vision, dir.join("siglip.safetensors")).unwrap();
    // Instruction embeddings precomputed offline, named by their text.
    let width = small::runner_config().lang_token_dim;
    let mut lang = HashMap::new();
    for (text, len) in [("stack the cups", 6), ("open the drawer", 9)] {
        lang.insert(
            text.to_string(),
            Tensor::randn(0f32, 1.0, (len, width), &dev).unwrap(),
        );
    }
    candle_core::safetensors::save(&lang, dir.join("lang.safetensors")).unwrap();

    let toml = format!(
        r#"
service_id = "ckpt-0"
[model]
config = "small"
weights = "rdt"
model_id = "small-ckpt"
[vision]
config = "small"
weights = "siglip.safetensors"
[language]
kind = "precomputed"
embeddings = "lang.safetensors"
[zenoh]
listen = ["tcp/127.0.0.1:{PORT}"]
[batching]
preprocess_workers = 1
"#
    );
    let policy = dir.join("policy.toml");
    std::fs::write(&policy, &toml).unwrap();
    assert_ne!(std::env::current_dir().unwrap(), dir);
    let (service, session) = start_with_client(ServeConfig::load(&policy).unwrap(), PORT);
    assert!(service.info().trained);

    let mut robot = SimulatedRobot::new("r1", "agilex_aloha", 128, 96).unwrap();
    for text in ["stack the cups", "open the drawer"] {
        let req = robot.next_request(text, 3).unwrap();
        let a = client::infer(&session, schemas::keys::ANY_POLICY_INFER, &req, TIMEOUT).unwrap();
        assert!(a.chunk.trained);
        assert_eq!(a.chunk.model_id, "small-ckpt");
        assert_eq!(a.chunk.values.len(), 64 * 14);
    }
    let req = robot.next_request("dance", 3).unwrap();
    let err = client::infer(&session, schemas::keys::ANY_POLICY_INFER, &req, TIMEOUT).unwrap_err();
    let ClientError::Refused { reply } = err else {
        panic!("{err}")
    };
    assert!(reply.message.contains("dance"), "{}", reply.message);
    assert_eq!(reply.kind(), ErrorKind::BadInstruction);
    let req = robot.next_request("stack the cups", 3).unwrap();
    client::infer(&session, schemas::keys::ANY_POLICY_INFER, &req, TIMEOUT).expect("still serving");
    assert!(service.status().trained);
    service.stop();

    // A checkpoint that does not match the model is refused at start, naming the problem.
    let bad = toml
        .replace(
            "config = \"small\"\nweights",
            "config = \"rdt-170m\"\nweights",
        )
        .replace(&format!("{PORT}"), &format!("{}", PORT + 1));
    let bad_policy = dir.join("bad.toml");
    std::fs::write(&bad_policy, bad).unwrap();
    let err = Service::start(ServeConfig::load(&bad_policy).unwrap())
        .err()
        .expect("mismatch refused");
    assert!(err.to_string().contains("RDT"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}
