//! Demonstrations to a served policy: `collect` records expert episodes, the dataset reader
//! turns them into samples through the service's own preprocessing and encoders, `train` runs
//! the official objective on them, and the checkpoint it writes is loaded by the service's
//! strict loader from the `policy.toml` it writes.
#![cfg(feature = "demo")]

use std::time::Duration;

use operator_console::collect::{self, CollectOptions};
use operator_console::dataset::{Recorded, SampleBuilder, TickSampling, HORIZON};
use operator_console::training::{self, encoder_config, Encoders, TrainCommand};
use policy_service::encoders::designed;
use policy_service::serve::config::{Grounding, ServeConfig};
use policy_service::serve::model::ModelStack;
use policy_service::serve::small;
use policy_service::train::TrainOptions;
use policy_service::weights::save_safetensors;
use schemas::embodiment::Embodiment;

#[test]
fn collected_sessions_train_a_policy_the_service_loads() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("demos");
    let options = CollectOptions {
        driver: collect::Driver::Expert,
        pregrasp_jitter_m: 0.0,
        tasks: collect::parse_tasks("lift_red_left,lift_blue_right").unwrap(),
        episodes_per_task: 1,
        seed_base: 11,
        out: data.clone(),
        width: 160,
        height: 120,
        time_limit: Duration::from_secs(15),
        hold: Duration::from_millis(500),
    };
    let records = collect::run(&options, |_| {}).unwrap();
    assert!(records.iter().all(|r| r.success), "{records:?}");

    // Samples: one per running tick, every other tick counted under a reason.
    let builder = SampleBuilder::new(&encoder_config("small", Encoders::seeded(7))).unwrap();
    let file = data.join(&records[0].file);
    let s = builder.session(&file).unwrap();
    let r = &s.report;
    let skipped: usize = r.skipped.values().sum();
    assert_eq!(r.samples + skipped, r.ticks, "{r:?}");
    assert!(r.samples > 20, "{r:?}");
    assert_eq!(s.samples.len(), r.samples);
    let aloha = Embodiment::builtin("agilex_aloha").unwrap();
    let mask = aloha.unified_mask();
    for (i, sample) in s.samples.iter().enumerate() {
        assert_eq!(sample.actions.len(), HORIZON * 128, "sample {i}");
        assert_eq!(sample.state_mask, mask.to_vec(), "sample {i}");
        assert!(
            sample.lang_len > 0 && sample.ctrl_freq == 25.0,
            "sample {i}"
        );
        // Slots the embodiment does not have stay zero in every action.
        for row in sample.actions.chunks(128) {
            for (v, m) in row.iter().zip(&mask) {
                assert!(
                    *m == 1.0 || *v == 0.0,
                    "sample {i}: action outside the mask"
                );
            }
        }
    }
    // The window of the last sample runs past the segment end: its tail repeats the last action.
    let last = s.samples.last().unwrap();
    let rows: Vec<&[f32]> = last.actions.chunks(128).collect();
    assert_eq!(rows[HORIZON - 1], rows[HORIZON - 2]);
    // The expert moves: consecutive actions of a sample differ somewhere early in the episode.
    let first = &s.samples[0].actions;
    assert!(
        first[..128] != first[(HORIZON - 1) * 128..],
        "a still chunk"
    );
    // The t frame of every camera is at most a camera period older than its tick.
    for (cam, (_, max_ms)) in &r.frame_lag_ms {
        assert!(*max_ms < 80.0, "{cam}: frame lag {max_ms} ms");
    }
    assert_eq!(
        Recorded::read(&file).unwrap().embodiment_name(),
        Some("agilex_aloha")
    );
    assert_eq!(r.embodiment, "agilex_aloha");

    // Train a tiny DiT on both sessions (one held out), on the features of the designed tower
    // and instruction encoder (what `designed-tower` and `designed-language` write), and serve
    // the result.
    let tower = dir.path().join("tower.safetensors");
    let weights = designed::colour_centroid_weights(
        &small::vision_config(),
        small::PIXEL_CELLS,
        designed::CentroidTokens::WithCells,
    )
    .unwrap();
    save_safetensors(&weights, &tower).unwrap();
    let language = dir.path().join("language");
    small::write_instruction_word_encoder(&language).unwrap();
    let out = dir.path().join("run");
    let mut opts = TrainOptions::new(&out, 30, 8);
    opts.val_every = 15;
    opts.checkpoint_every = 15;
    opts.adamw.lr = 1e-3;
    let cmd = TrainCommand {
        data: vec![data.clone()],
        out: out.clone(),
        model: "small".into(),
        hidden: Some(64),
        depth: Some(2),
        heads: Some(4),
        encoder_seed: 7,
        vision_weights: Some(tower.clone()),
        language_t5: Some(language.clone()),
        ground: Grounding::NamedColour,
        init: None,
        val_every_file: 2,
        sampling: TickSampling {
            stride: 2,
            dense_first_s: 0.2,
            only_first_s: None,
        },
        options: opts,
        device: "cpu".into(),
    };
    let summary = training::run(&cmd).unwrap();
    assert!(
        summary.train_samples > 0 && summary.val_samples > 0,
        "{summary:?}"
    );
    assert_eq!(summary.report.end_step, 30);
    let losses = &summary.report.losses;
    let head: f32 = losses[..5].iter().sum::<f32>() / 5.0;
    let tail: f32 = losses[losses.len() - 5..].iter().sum::<f32>() / 5.0;
    // Joint-position targets start far from a random net's output: the loss falls fast.
    assert!(tail < 0.5 * head, "loss {head} -> {tail}");
    assert!(summary.loss_plot.is_file());

    let serve = ServeConfig::load(&summary.policy_config).unwrap();
    assert_eq!(serve.vision.weights.as_deref(), Some(tower.as_path()));
    assert_eq!(serve.vision.seed, None);
    assert_eq!(serve.language.t5.as_deref(), Some(language.as_path()));
    assert_eq!(serve.vision.ground, Grounding::NamedColour);
    let stack = ModelStack::load(&serve).unwrap();
    assert!(stack.trained());
    assert_eq!(stack.runner_config().model.hidden_size, 64);
}

#[test]
fn a_failed_episode_gives_no_samples_and_is_counted() {
    let dir = tempfile::tempdir().unwrap();
    let options = CollectOptions {
        driver: collect::Driver::Expert,
        pregrasp_jitter_m: 0.0,
        tasks: collect::parse_tasks("lift_green_left").unwrap(),
        episodes_per_task: 1,
        seed_base: 5,
        out: dir.path().to_path_buf(),
        width: 160,
        height: 120,
        // The expert needs about 2.5 s: one second makes the episode a timeout.
        time_limit: Duration::from_secs(1),
        hold: Duration::from_millis(200),
    };
    let records = collect::run(&options, |_| {}).unwrap();
    assert!(!records[0].success, "{records:?}");
    let builder = SampleBuilder::new(&encoder_config("small", Encoders::seeded(7))).unwrap();
    let s = builder.session(&dir.path().join(&records[0].file)).unwrap();
    assert!(s.samples.is_empty());
    assert!(s.report.ticks > 10, "{:?}", s.report);
    assert_eq!(
        s.report.skipped.get("failed_episode"),
        Some(&s.report.ticks),
        "{:?}",
        s.report
    );
}
