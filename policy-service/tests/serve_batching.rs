//! Concurrent requests from different robots share one forward pass, and each gets what it
//! would get alone with the same noise seed (to 1e-5).

mod serve_common;

use policy_service::serve::bench_serve::SimulatedRobot;
use policy_service::serve::client;
use schemas::codec;
use schemas::messages::InferenceRequest;
use serve_common::*;

const PORT: u16 = 27431;

fn send_all(session: &zenoh::Session, requests: &[InferenceRequest]) -> Vec<client::Answer> {
    std::thread::scope(|s| {
        let hs: Vec<_> = requests
            .iter()
            .map(|r| {
                let payload = codec::encode(r);
                s.spawn(move || {
                    client::infer_bytes(session, schemas::keys::ANY_POLICY_INFER, payload, TIMEOUT)
                        .unwrap()
                })
            })
            .collect();
        hs.into_iter().map(|h| h.join().unwrap()).collect()
    })
}

#[test]
fn a_batched_chunk_equals_the_same_request_alone() {
    let mut cfg = small_config("batch-0", PORT);
    cfg.batching.max_batch = 4;
    // Long enough that four concurrent requests always meet in one batch.
    cfg.batching.max_wait_ms = 1000.0;
    cfg.batching.preprocess_workers = 2;
    // No caches: the lone run recomputes every frame and instruction instead of reusing what the
    // batched run stored, so the whole path is compared.
    cfg.caches.frames = 0;
    cfg.caches.instructions = 0;
    let (service, session) = start_with_client(cfg, PORT);

    // Different robots, embodiments, instruction lengths (so padding and masking matter),
    // states, frames and seeds; the second request of each robot has real t-1 frames.
    let specs = [
        ("r0", "agilex_aloha", "pick up the cup", 11u64),
        (
            "r1",
            "agilex_aloha",
            "pour water with the left hand until one-third full",
            22,
        ),
        ("r2", "single_arm_6dof", "open the drawer", 33),
        ("r3", "single_arm_7dof", "wave", 44),
    ];
    let requests: Vec<InferenceRequest> = specs
        .iter()
        .map(|(id, emb, text, seed)| {
            let mut robot =
                SimulatedRobot::new(id, emb, 96 + 16 * (*seed as usize % 3), 72).unwrap();
            robot.next_request(text, 0).unwrap();
            robot.next_request(text, *seed).unwrap()
        })
        .collect();

    let batched = send_all(&session, &requests);
    assert!(
        batched.iter().all(|a| a.chunk.batch_size == 4),
        "batch sizes {:?}",
        batched
            .iter()
            .map(|a| a.chunk.batch_size)
            .collect::<Vec<_>>()
    );
    assert_eq!(service.stats().batches, 1);

    for (req, b) in requests.iter().zip(&batched) {
        let alone = client::infer(&session, schemas::keys::ANY_POLICY_INFER, req, TIMEOUT).unwrap();
        assert_eq!(alone.chunk.batch_size, 1);
        assert_eq!(alone.chunk.dims, b.chunk.dims);
        let worst = alone
            .chunk
            .values
            .iter()
            .zip(&b.chunk.values)
            .map(|(x, y)| (x - y).abs() / (1.0 + x.abs()))
            .fold(0f32, f32::max);
        let robot = &req.header.as_ref().unwrap().robot_id;
        println!("{robot}: max |batched - alone| / (1 + |alone|) = {worst:e}");
        assert!(
            worst <= 1e-5,
            "{robot}: batched differs from alone by {worst}"
        );
    }
    let mut other = requests[0].clone();
    other.noise_seed += 1;
    let reseeded =
        client::infer(&session, schemas::keys::ANY_POLICY_INFER, &other, TIMEOUT).unwrap();
    assert_ne!(
        reseeded.chunk.values, batched[0].chunk.values,
        "another seed gives another chunk"
    );
    service.stop();
}
