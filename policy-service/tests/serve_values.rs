//! The values of the serving path, not only its shapes: a seeded ALOHA request through the real
//! service (real Zenoh, real JPEG frames) gets the chunk computed here independently from the
//! public model API, with the official AgileX mapping written out by hand (slots, gripper scales
//! and camera order from `scripts/agilex_model.py`), so a left/right swap, a missing gripper
//! scale or ignored images in the service fail it.

mod serve_common;

use candle_core::{DType, Device, Tensor};
use policy_service::encoders::{FrameKey, RgbImage};
use policy_service::rdt::{Conditions, ImageInput, InitialNoise, RdtRunner};
use policy_service::serve::bench_serve::SimulatedRobot;
use policy_service::serve::client;
use policy_service::serve::model::ConditionEncoders;
use policy_service::serve::request::{FramePixels, PreparedFrame, PreparedRequest};
use policy_service::serve::{small, ServeConfig};
use schemas::embodiment::Embodiment;
use schemas::messages::InferenceRequest;
use serve_common::*;
use std::sync::Arc;

const PORT: u16 = 27431;

/// AgileX native order `[left j0..j5, left gripper, right j0..j5, right gripper]` -> unified slot.
const SLOTS: [usize; 14] = [50, 51, 52, 53, 54, 55, 60, 0, 1, 2, 3, 4, 5, 10];
/// The state is divided by these (grippers to 0..1) ...
const STATE_SCALE: [f32; 14] = [
    1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 4.7908, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 4.7888,
];
/// ... and the action multiplied by these.
const ACTION_SCALE: [f32; 14] = [
    1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 11.8997, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 13.9231,
];
/// RDT's camera order inside each history slot.
const CAMERAS: [&str; 3] = ["exterior", "right_wrist", "left_wrist"];

/// A state whose every joint differs from its mirror joint, inside the joint limits.
const STATE: [f32; 14] = [
    0.1, 0.5, -0.6, 0.2, -0.3, 0.4, 2.0, -0.2, 0.9, -1.1, -0.15, 0.25, -0.35, 3.1,
];

/// The chunk (steps x 14, native units) for `req`, computed without the service: frames
/// decoded, padded and resized as RDT does, the state mapped with the table above, the model
/// and encoders built from `cfg` as a training script would, the seed drawn by the runner.
fn reference_chunk(cfg: &ServeConfig, req: &InferenceRequest) -> Vec<f32> {
    let encoders = ConditionEncoders::from_config(cfg).unwrap();
    let pre = encoders.image_preprocessor().clone();
    let mut frames = Vec::new();
    for history in 0..2 {
        for cam in CAMERAS {
            let img = req
                .images
                .iter()
                .find(|i| i.history_index == history && i.camera == cam)
                .unwrap();
            frames.push((!img.missing).then(|| {
                PreparedFrame {
                    key: FrameKey::of_jpeg(cam, &img.data),
                    pixels: FramePixels::Resized(
                        RgbImage::from_jpeg(&img.data)
                            .unwrap()
                            .expand_to_square(pre.background)
                            .resize_bicubic(pre.size, pre.size)
                            .unwrap(),
                    ),
                }
            }));
        }
    }
    let mut state = vec![0f32; 128];
    let mut mask = vec![0f32; 128];
    for j in 0..14 {
        state[SLOTS[j]] = req.state[j] / STATE_SCALE[j];
        mask[SLOTS[j]] = 1.0;
    }
    let conditions_of = PreparedRequest {
        request_id: req.request_id,
        robot_id: String::new(),
        embodiment: Arc::new(Embodiment::builtin("agilex_aloha").unwrap()),
        unified_state: state.clone(),
        mask: mask.clone(),
        control_hz: req.control_hz,
        instruction: req.instruction.clone(),
        instruction_id: 0,
        episode_id: 0,
        state_stamp_ns: 0,
        noise_seed: req.noise_seed,
        prefix: None,
        frames,
        decode_ns: 0,
        preprocess_ns: 0,
    };
    let enc = encoders.encode(&[&conditions_of]).unwrap().remove(0);
    let rc = small::runner_config();
    let runner = RdtRunner::random(rc.clone(), cfg.model.seed, &Device::Cpu, DType::F32).unwrap();
    let dev = &Device::Cpu;
    let c = Conditions {
        lang_tokens: Tensor::from_vec(enc.lang_tokens, (1, enc.lang_len, rc.lang_token_dim), dev)
            .unwrap(),
        lang_mask: None,
        images: ImageInput::Tokens(
            Tensor::from_vec(
                enc.img_tokens,
                (1, rc.model.img_cond_len, rc.img_token_dim),
                dev,
            )
            .unwrap(),
        ),
        state: Tensor::from_vec(state, (1, 1, 128), dev).unwrap(),
        action_mask: Tensor::from_vec(mask, (1, 1, 128), dev).unwrap(),
        ctrl_freqs: Tensor::new(&[req.control_hz], dev).unwrap(),
        noise: InitialNoise::Seed(req.noise_seed),
    };
    let unified = runner
        .predict(&c)
        .unwrap()
        .to_vec3::<f32>()
        .unwrap()
        .remove(0);
    unified
        .iter()
        .flat_map(|row| (0..14).map(|j| row[SLOTS[j]] * ACTION_SCALE[j]))
        .collect()
}

/// The largest difference in the model's own output units: each native joint divided by its
/// action scale (a gripper's 1e-6 of float rounding is 1.4e-5 once multiplied by 13.9231).
fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .enumerate()
        .map(|(i, (x, y))| (x - y).abs() / ACTION_SCALE[i % 14])
        .fold(0.0, f32::max)
}

#[test]
fn a_seeded_request_gets_the_chunk_the_model_computes() {
    let cfg = small_config("val-0", PORT);
    let (service, session) = start_with_client(cfg.clone(), PORT);
    let mut robot = SimulatedRobot::new("r1", "agilex_aloha", 160, 120).unwrap();
    // The second request carries all six frames (its t-1 frames are the first one's t frames).
    robot.next_request("pour water", 7).unwrap();
    let mut req = robot
        .next_request("pour water with the left hand", 4242)
        .unwrap();
    req.state = STATE.to_vec();
    assert!(req.images.iter().all(|i| !i.missing));

    let served = client::infer(&session, schemas::keys::ANY_POLICY_INFER, &req, TIMEOUT)
        .unwrap()
        .chunk;
    assert_eq!((served.steps, served.dims), (64, 14));
    let want = reference_chunk(&cfg, &req);
    let diff = max_abs_diff(&served.values, &want);
    eprintln!("served vs reference: max diff {diff:.3e} (unified units)");
    assert!(
        diff <= 1e-5,
        "served chunk differs from the model's by {diff}"
    );
    // The comparison has teeth: the chunk moves well beyond 1e-5 with the seed.
    let mut other = req.clone();
    other.noise_seed = 4243;
    let reseeded = client::infer(&session, schemas::keys::ANY_POLICY_INFER, &other, TIMEOUT)
        .unwrap()
        .chunk;
    assert!(max_abs_diff(&reseeded.values, &want) > 1e-2);
    service.stop();
}
