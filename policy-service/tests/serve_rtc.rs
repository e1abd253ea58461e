//! Real-time chunking over real Zenoh: a request carrying a committed prefix gets a chunk that
//! starts after the committed steps and continues the prefix; the same request without one gets
//! the chunk it always got.

mod serve_common;

use policy_service::serve::bench_serve::SimulatedRobot;
use policy_service::serve::client;
use serve_common::*;

const PORT: u16 = 27431;

#[test]
fn a_prefixed_request_gets_a_chunk_that_starts_after_the_committed_steps_and_continues_it() {
    let (service, session) = start_with_client(small_config("rtc-0", PORT), PORT);
    let mut robot = SimulatedRobot::new("r1", "agilex_aloha", 160, 120).unwrap();
    let embodiment = robot.embodiment.clone();
    let plain_req = robot.next_request("lift the red cube", 11).unwrap();
    let plain = client::infer(
        &session,
        schemas::keys::ANY_POLICY_INFER,
        &plain_req,
        TIMEOUT,
    )
    .unwrap()
    .chunk;
    assert_eq!(
        (plain.steps, plain.first_tick, plain.guided_steps),
        (64, 0, 0)
    );

    // The queue the robot would still execute: 40 ticks of a slow sweep around home, in
    // command units, the first 6 committed.
    let (steps, committed) = (40usize, 6usize);
    let home = embodiment.home_state();
    let native: Vec<f32> = (0..steps)
        .flat_map(|i| {
            home.iter()
                .zip(&embodiment.joints)
                .enumerate()
                .map(move |(j, (&h, joint))| {
                    joint.state_to_command(h) + 0.3 * (0.05 * i as f32 + j as f32).sin()
                })
        })
        .collect();
    let req = schemas::messages::InferenceRequest {
        prefix: embodiment.native_to_unified_chunk(&native).unwrap(),
        prefix_steps: steps as u32,
        committed_steps: committed as u32,
        ..plain_req.clone()
    };
    let guided = client::infer(&session, schemas::keys::ANY_POLICY_INFER, &req, TIMEOUT)
        .unwrap()
        .chunk;
    assert_eq!(guided.first_tick, committed as u32, "step 0 is for tick d");
    assert_eq!(guided.steps as usize, 64 - committed);
    assert_eq!(guided.guided_steps, steps as u32);
    assert_eq!(guided.state_stamp_ns, req.state_stamp_ns);

    // Distance to the prefix over the chunk's first 4 steps (ticks d..d+4), per joint: the
    // guided chunk's first tick d against the unguided chunk's tick d.
    let dims = 14;
    let err = |values: &[f32], first: usize| {
        (0..4)
            .flat_map(|k| (0..dims).map(move |j| (k, j)))
            .map(|(k, j)| {
                (values[(first + k) * dims + j] - native[(committed + k) * dims + j]).abs()
            })
            .sum::<f32>()
            / (4 * dims) as f32
    };
    let guided_err = err(&guided.values, 0);
    let plain_err = err(&plain.values, committed);
    assert!(
        guided_err < 0.3 * plain_err,
        "the seam: {guided_err} rad guided vs {plain_err} rad without the prefix"
    );

    // Requests without a prefix are served as before, the same chunk for the same seed.
    let again = client::infer(
        &session,
        schemas::keys::ANY_POLICY_INFER,
        &plain_req,
        TIMEOUT,
    )
    .unwrap()
    .chunk;
    assert_eq!(again.values, plain.values);
    service.stop();
}

/// `rtc_guidance = "vjp"` on a checkpoint: the service loads the differentiable copy and serves
/// prefixed requests through it, starting after the committed steps.
#[test]
fn the_vjp_form_serves_prefixed_requests_from_a_checkpoint() {
    let weights =
        std::env::temp_dir().join(format!("rdt-rtc-vjp-{}.safetensors", std::process::id()));
    policy_service::rdt::RdtRunner::init_weights(
        policy_service::serve::small::runner_config(),
        3,
        &weights,
    )
    .unwrap();
    let mut cfg = small_config("rtc-vjp", PORT + 1);
    cfg.model.random_weights = false;
    cfg.model.weights = Some(weights.clone());
    cfg.model.rtc_guidance = policy_service::rdt::GuidanceForm::Vjp;
    cfg.vision.seed = Some(1);
    cfg.language.seed = Some(2);
    let (service, session) = start_with_client(cfg, PORT + 1);
    let mut robot = SimulatedRobot::new("r1", "agilex_aloha", 160, 120).unwrap();
    let plain = robot.next_request("lift the red cube", 11).unwrap();
    let prefix = plain_prefix(&robot.embodiment, 30);
    let req = schemas::messages::InferenceRequest {
        prefix,
        prefix_steps: 30,
        committed_steps: 4,
        ..plain
    };
    let c = client::infer(&session, schemas::keys::ANY_POLICY_INFER, &req, TIMEOUT)
        .unwrap()
        .chunk;
    assert_eq!((c.first_tick, c.steps, c.guided_steps), (4, 60, 30));
    assert!(c.values.iter().all(|v| v.is_finite()));
    service.stop();
    std::fs::remove_file(&weights).ok();
}

/// `steps` ticks of the embodiment's home command, in the unified space.
fn plain_prefix(e: &schemas::embodiment::Embodiment, steps: usize) -> Vec<f32> {
    let home: Vec<f32> = e
        .joints
        .iter()
        .zip(e.home_state())
        .map(|(j, h)| j.state_to_command(h))
        .collect();
    let native: Vec<f32> = (0..steps).flat_map(|_| home.iter().copied()).collect();
    e.native_to_unified_chunk(&native).unwrap()
}
