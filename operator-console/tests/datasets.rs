//! Datasets in and out: a collected session exported as a LeRobotDataset and as RDT / ALOHA
//! HDF5 reads back into the same samples as the session itself (state and actions exactly,
//! frames within the codecs' tolerance), and independent readers (pyarrow, PyAV, h5py) accept
//! both folders. Python is `python3`; `scripts/setup.sh` installs its modules, and without them
//! this test fails rather than skips.
#![cfg(feature = "demo")]

use std::path::Path;
use std::time::Duration;

use operator_console::collect::{self, CollectOptions};
use operator_console::dataset::{
    session_episodes, sources, RecordedTick, SampleBuilder, SessionReport, Source, TickSampling,
};
use operator_console::formats::{self, lerobot, Format, FormatError};
use operator_console::training::{encoder_config, Encoders};
use policy_service::encoders::image::RgbImage;
use policy_service::serve::request::Embodiments;

/// Mean absolute difference of two JPEG frames' pixels (0..255).
fn pixel_difference(a: &[u8], b: &[u8]) -> f64 {
    let (a, b) = (
        RgbImage::from_jpeg(a).unwrap(),
        RgbImage::from_jpeg(b).unwrap(),
    );
    assert_eq!((a.width(), a.height()), (b.width(), b.height()));
    let sum: u64 = a
        .data()
        .iter()
        .zip(b.data())
        .map(|(&x, &y)| u64::from(x.abs_diff(y)))
        .sum();
    sum as f64 / a.data().len() as f64
}

/// Ticks of a source's episodes, stride 1.
fn ticks_of(episodes: &[operator_console::dataset::Episode]) -> Vec<RecordedTick> {
    let mut kept = 0;
    let mut report = SessionReport::default();
    episodes
        .iter()
        .flat_map(|e| e.ticks(TickSampling::every(1), &mut kept, &mut report))
        .collect()
}

/// The imported ticks carry the session's states, actions and instruction exactly, and frames
/// no further than `max_pixel_diff` from the recorded JPEGs; returns the largest difference.
fn same_ticks(
    what: &str,
    session: &[RecordedTick],
    imported: &[RecordedTick],
    max_pixel_diff: f64,
) -> f64 {
    assert_eq!(session.len(), imported.len(), "{what}: tick count");
    let mut worst: f64 = 0.0;
    for (k, (s, i)) in session.iter().zip(imported).enumerate() {
        assert_eq!(s.request.state, i.request.state, "{what} tick {k}: state");
        assert_eq!(s.executed, i.executed, "{what} tick {k}: actions");
        assert_eq!(
            s.request.instruction, i.request.instruction,
            "{what} tick {k}"
        );
        assert_eq!(
            s.request.embodiment, i.request.embodiment,
            "{what} tick {k}"
        );
        assert_eq!(s.request.images.len(), i.request.images.len());
        for (a, b) in s.request.images.iter().zip(&i.request.images) {
            assert_eq!(
                (&a.camera, a.history_index, a.missing),
                (&b.camera, b.history_index, b.missing)
            );
            if !a.missing {
                worst = worst.max(pixel_difference(&a.data, &b.data));
            }
        }
    }
    assert!(
        worst <= max_pixel_diff,
        "{what}: frames differ by {worst:.2} levels on average"
    );
    worst
}

#[test]
fn a_session_round_trips_through_lerobot_and_hdf5_and_python_reads_both() {
    let dir = tempfile::tempdir().unwrap();
    let options = CollectOptions {
        driver: collect::Driver::Expert,
        pregrasp_jitter_m: 0.0,
        tasks: collect::parse_tasks("lift_red_left").unwrap(),
        episodes_per_task: 1,
        seed_base: 21,
        out: dir.path().join("demos"),
        width: 160,
        height: 120,
        time_limit: Duration::from_secs(15),
        hold: Duration::from_millis(300),
    };
    let records = collect::run(&options, |_| {}).unwrap();
    assert!(records[0].success, "{records:?}");
    let session = options.out.join(&records[0].file);
    let embodiments = Embodiments::load(&[]).unwrap();

    // The session's own ticks: the reference both imports must reproduce.
    let (episodes, _) = session_episodes(&session, &embodiments).unwrap();
    let reference = ticks_of(&episodes);
    assert!(reference.len() > 30, "{} ticks", reference.len());

    // A failed episode (the expert needs about 2.5 s: one second times it out) is left out of
    // an export and listed, not dropped silently.
    let failed = collect::run(
        &CollectOptions {
            tasks: collect::parse_tasks("lift_green_left").unwrap(),
            time_limit: Duration::from_secs(1),
            out: dir.path().join("failed"),
            ..options.clone()
        },
        |_| {},
    )
    .unwrap();
    assert!(!failed[0].success, "{failed:?}");
    let failed = dir.path().join("failed").join(&failed[0].file);

    let lerobot_dir = dir.path().join("lerobot");
    let hdf5_dir = dir.path().join("hdf5");
    let files = [session.clone()];
    let lr = formats::export(&files, Format::Lerobot, &lerobot_dir, &embodiments).unwrap();
    let both = [session.clone(), failed.clone()];
    let h5 = formats::export(&both, Format::Hdf5, &hdf5_dir, &embodiments).unwrap();
    assert_eq!(h5.skipped.len(), 1, "{h5}");
    assert_eq!(h5.skipped[0].file, failed);
    assert!(h5.ticks_left_out["failed_episode"] > 10, "{h5}");
    for r in [&lr, &h5] {
        assert_eq!(r.frames, reference.len(), "{r}");
        assert_eq!(
            (r.episodes, r.camera_frames),
            (1, 3 * reference.len()),
            "{r}"
        );
        // Cameras run at the control rate: the nearest earlier frame is under a tick old.
        for (cam, (_, max)) in &r.frame_lag_ms {
            assert!(*max < 80.0, "{cam}: {max} ms");
        }
        eprintln!("{r}");
    }
    let err = formats::export(&files, Format::Hdf5, &hdf5_dir, &embodiments).unwrap_err();
    assert!(matches!(err, FormatError::OutExists(_)), "{err}");

    // Import: the sources `train --data` would read, then their ticks.
    assert_eq!(
        sources(std::slice::from_ref(&lerobot_dir)).unwrap(),
        [Source::LeRobot(lerobot_dir.clone())]
    );
    let hdf5_sources = sources(std::slice::from_ref(&hdf5_dir)).unwrap();
    assert_eq!(hdf5_sources.len(), 1, "{hdf5_sources:?}");
    let units = lerobot::read(&lerobot_dir, &embodiments).unwrap();
    assert_eq!(units.len(), 1);
    // H.264 (then JPEG again for the request) against the recorded JPEG.
    let worst = same_ticks("lerobot", &reference, &ticks_of(&units[0].0), 6.0);
    eprintln!("lerobot frames: mean |difference| at most {worst:.2} of 255");
    let Source::Hdf5(h5_file) = &hdf5_sources[0] else {
        panic!("{hdf5_sources:?}")
    };
    let (h5_episodes, _) = formats::hdf5::read(h5_file, &embodiments).unwrap();
    // HDF5 keeps the recorded JPEG bytes.
    assert_eq!(
        same_ticks("hdf5", &reference, &ticks_of(&h5_episodes), 0.0),
        0.0
    );

    // The samples: exactly the session's for HDF5; state and actions exactly for LeRobot.
    let builder = SampleBuilder::new(&encoder_config("small", Encoders::seeded(7))).unwrap();
    let from_session = builder.session(&session).unwrap().samples;
    let from_h5 = builder.source(&hdf5_sources[0]).unwrap().remove(0).samples;
    let from_lr = builder
        .source(&Source::LeRobot(lerobot_dir.clone()))
        .unwrap()
        .remove(0)
        .samples;
    assert_eq!(from_session.len(), reference.len());
    for (k, s) in from_session.iter().enumerate() {
        for (what, other) in [("hdf5", &from_h5[k]), ("lerobot", &from_lr[k])] {
            assert_eq!(s.state, other.state, "{what} sample {k}");
            assert_eq!(s.state_mask, other.state_mask, "{what} sample {k}");
            assert_eq!(s.actions, other.actions, "{what} sample {k}");
            assert_eq!(s.lang_tokens, other.lang_tokens, "{what} sample {k}");
            assert_eq!(s.ctrl_freq, other.ctrl_freq, "{what} sample {k}");
        }
        assert_eq!(s.img_tokens, from_h5[k].img_tokens, "hdf5 sample {k}");
    }

    // Independent readers.
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/python/read_datasets.py");
    let out = std::process::Command::new("python3")
        .arg(script)
        .arg(&lerobot_dir)
        .arg(&hdf5_dir)
        .output()
        .expect("running python3");
    assert!(
        out.status.success(),
        "python readers failed (scripts/setup.sh installs pyarrow, av, h5py):\n{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let n = reference.len() as u64;
    assert_eq!(v["lerobot"]["frames"], n, "{v}");
    assert_eq!(v["lerobot"]["fps"], 25);
    assert_eq!(v["lerobot"]["tasks"][0], records[0].instruction.as_str());
    let videos = v["lerobot"]["videos"].as_object().unwrap();
    assert_eq!(videos.len(), 3, "{v}");
    for (key, video) in videos {
        assert_eq!(video["frames"], n, "{key}");
        assert_eq!(video["codec"], "h264", "{key}");
    }
    let h5_eps = v["hdf5"]["episodes"].as_array().unwrap();
    assert_eq!(h5_eps.len(), 1);
    assert_eq!(h5_eps[0]["steps"], n);
    assert_eq!(
        h5_eps[0]["image_sizes"]["cam_high"],
        serde_json::json!([160, 120])
    );

    // Mis-shaped input is a typed error naming the file and the field.
    let info = lerobot_dir.join("meta/info.json");
    let text = std::fs::read_to_string(&info).unwrap();
    std::fs::write(&info, text.replace("left_joint1", "joint_a")).unwrap();
    let err = lerobot::read(&lerobot_dir, &embodiments).unwrap_err();
    match &err {
        FormatError::Field { file, field, .. } => {
            assert_eq!(
                (file.as_path(), field.as_str()),
                (info.as_path(), "features.observation.state.names"),
                "{err}"
            )
        }
        other => panic!("{other}"),
    }
    mis_shaped_hdf5(dir.path(), &embodiments);
}

/// An episode whose qpos has 7 columns is refused, naming the file and `observations/qpos`.
fn mis_shaped_hdf5(dir: &Path, embodiments: &Embodiments) {
    let path = dir.join("bad/episode_0.hdf5");
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    let f = hdf5::File::create(&path).unwrap();
    let obs = f.create_group("observations").unwrap();
    let qpos = obs
        .new_dataset::<f32>()
        .shape((4, 7))
        .create("qpos")
        .unwrap();
    qpos.write_raw(&[0f32; 28]).unwrap();
    drop((qpos, obs, f));
    let err = formats::hdf5::read(&path, embodiments).unwrap_err();
    match &err {
        FormatError::Field { file, field, .. } => {
            assert_eq!(
                (file.as_path(), field.as_str()),
                (path.as_path(), "observations/qpos"),
                "{err}"
            )
        }
        other => panic!("{other}"),
    }
}
