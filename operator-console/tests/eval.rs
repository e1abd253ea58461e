//! `eval` end to end: a real policy service and a fresh sim agent per episode over loopback
//! Zenoh, the normal requester and chunk executor, each episode recorded and read back.
#![cfg(feature = "demo")]

use std::time::Duration;

use operator_console::collect::{self, CollectOptions, Driver, EpisodeOutcome};
use policy_service::serve::ServeConfig;

#[test]
fn eval_runs_a_policy_closed_loop_and_tabulates_the_episodes() {
    let dir = tempfile::tempdir().unwrap();
    let episodes = CollectOptions {
        driver: Driver::Expert, // replaced by the started service
        pregrasp_jitter_m: 0.0,
        tasks: collect::parse_tasks("lift_green_left").unwrap(),
        episodes_per_task: 1,
        seed_base: 1_000_000,
        out: dir.path().to_path_buf(),
        width: 160,
        height: 120,
        time_limit: Duration::from_secs(6),
        hold: Duration::from_millis(500),
    };
    let mut serve = ServeConfig::random("eval-test", policy_service::serve::small::NAME);
    // Real-time chunking under added latency: the agent sends its queue as a committed prefix.
    serve.batching.added_latency_ms = 150.0;
    let execution = collect::Execution {
        blend: Some(robot_agent::executor::BlendKind::Rtc),
        request_margin_ms: Some(2000),
    };
    let report = operator_console::eval::run(serve, episodes, execution, |_| {}).unwrap();
    assert_eq!(
        (
            report.settings.blend.as_str(),
            report.settings.request_margin_ms,
            report.settings.added_latency_ms
        ),
        ("rtc", Some(2000), 150.0)
    );
    assert!(!report.settings.trained);
    assert_eq!(report.settings.model_id, "small-random");
    assert_eq!(report.episodes.len(), 1);
    let e = &report.episodes[0];
    assert_eq!(
        e.expert, "small-random",
        "the policy played, not the expert"
    );
    // Random weights do not lift the named cube with the named arm.
    assert_ne!(e.outcome, EpisodeOutcome::Success, "{e:?}");
    assert!(e.duration_s >= 5.0, "{e:?}");
    assert_eq!(report.rows.len(), 1);
    assert_eq!(report.rows[0].episodes, 1);
    assert_eq!(report.rows[0].success_pct, 0.0);
    // The episode's commands were read back: both arms' motion is measured.
    let share = report.rows[0].named_arm_motion_pct.unwrap();
    assert!(share > 0.0 && share < 100.0, "{share}");

    // The policy's chunks are in the episode's recording; eval.json lists the episode.
    let bytes = std::fs::read(dir.path().join(&e.file)).unwrap();
    let chunks: Vec<schemas::messages::ActionChunk> = mcap::MessageStream::new(&bytes)
        .unwrap()
        .map(|m| m.unwrap())
        .filter(|m| m.channel.topic.ends_with("/chunk"))
        .map(|m| schemas::codec::decode_bytes(&m.data).unwrap())
        .collect();
    assert!(
        chunks.len() > 1,
        "{} chunks reached the agent",
        chunks.len()
    );
    // The first request had an empty queue; later ones continued a committed prefix, which
    // covers at least the 150 ms the service adds (4 ticks at 25 Hz).
    assert_eq!(chunks[0].first_tick, 0);
    let continued: Vec<_> = chunks[1..].iter().filter(|c| c.guided_steps > 0).collect();
    assert!(!continued.is_empty(), "{chunks:?}");

    // Random weights get clamped. The interventions by kind are the agent's own counters: each
    // is at least what the last status in the recording said, and they add up to the total.
    let last_status: schemas::messages::AgentStatus = mcap::MessageStream::new(&bytes)
        .unwrap()
        .map(|m| m.unwrap())
        .filter(|m| m.channel.topic.ends_with("/status"))
        .last()
        .map(|m| schemas::codec::decode_bytes(&m.data).unwrap())
        .unwrap();
    assert!(last_status.safety_interventions > 0, "{last_status:?}");
    for c in last_status
        .counters
        .iter()
        .filter(|c| c.name.starts_with("safety."))
    {
        let kind = c.name.trim_start_matches("safety.");
        assert!(e.safety_by_kind[kind] >= c.value, "{kind}: {e:?}");
    }
    assert_eq!(
        e.safety_by_kind.values().sum::<u64>(),
        e.safety_interventions
    );
    assert!(e.safety_interventions >= last_status.safety_interventions);
    let row = &report.rows[0];
    let per_min: f64 = row.safety_interventions_per_min_by_kind.values().sum();
    assert!(
        (per_min - row.safety_interventions_per_min).abs() < 1e-9 * per_min.max(1.0),
        "{row:?}"
    );
    assert!(continued
        .iter()
        .all(|c| c.first_tick >= 4 && c.steps == 64 - c.first_tick));

    // eval-open's self-check: every accepted chunk's recorded request, asked again of the same
    // weights with the echoed seed, gives the recorded chunk (prefix guidance included); other
    // weights do not.
    let self_check = |weights_seed: u64| {
        use operator_console::eval_open::{self, OpenLoopOptions};
        let mut serve = ServeConfig::random("self-check", policy_service::serve::small::NAME);
        serve.model.seed = weights_seed;
        let options = OpenLoopOptions {
            key: String::new(),
            every: 1000,
            first_s: None,
            timeout: Duration::from_secs(20),
            out: None,
            self_check: true,
            instruction: None,
        };
        let file = dir.path().join(&e.file);
        let report = eval_open::run_local(serve, &[file], &options, |_, _| {}).unwrap();
        report.self_check.unwrap()
    };
    let same = self_check(0);
    eprintln!("self-check against the recording weights: {same:?}");
    assert!(same.passed, "{same:?}");
    assert!(same.max_abs <= 1e-5, "the same computation: {same:?}");
    // Every accepted chunk was asked again, but the first requests' frames may predate the
    // recorder's subscription; none is missing inside the recording.
    let before = same
        .skipped
        .get("frame_before_recording")
        .copied()
        .unwrap_or(0);
    assert!(before <= 2, "{same:?}");
    assert_eq!(same.chunks + before, chunks.len(), "{same:?}");
    assert!(
        (same.skipped.keys()).all(|k| k == "no_accepted_chunk" || k == "frame_before_recording"),
        "{same:?}"
    );
    let other = self_check(1);
    assert!(!other.passed && other.max_abs > 0.01, "{other:?}");
    // Seams were measured at the switches, and the first episode's plots marked them.
    let seams = &report.rows[0].seams;
    assert!(
        seams.switches > 0 && seams.seam_jerk_rad_s3.is_some(),
        "{seams:?}"
    );
    assert!(dir.path().join("plots").join("seams.png").exists());
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("eval.json")).unwrap()).unwrap();
    assert_eq!(json["episodes"].as_array().unwrap().len(), 1);
    assert_eq!(
        json["rows"][0]["instruction"],
        "lift the green cube with the left arm"
    );
    assert!(report
        .to_string()
        .contains("| lift the green cube with the left arm | 1 | 0 |"));

    // `eval-report` pools folders. The run's own folder alone gives its rows back.
    use operator_console::eval::{self, EvalError};
    let rows = |r: &eval::EvalReport| serde_json::to_value(&r.rows).unwrap();
    let alone = eval::pool(&[dir.path().to_path_buf()], None).unwrap();
    assert_eq!(rows(&alone), rows(&report));
    // A second folder with another episode (the same recording under another seed): the row
    // counts both, and the rates of two identical episodes are the one's.
    let folder = |name: &str, edit: &dyn Fn(&mut serde_json::Value)| {
        let d = dir.path().join(name);
        std::fs::create_dir(&d).unwrap();
        std::fs::copy(dir.path().join(&e.file), d.join("other.mcap")).unwrap();
        let mut j = json.clone();
        j["episodes"][0]["seed"] = 1_000_001.into();
        j["episodes"][0]["file"] = "other.mcap".into();
        edit(&mut j);
        std::fs::write(d.join("eval.json"), j.to_string()).unwrap();
        d
    };
    let second = folder("second", &|_| {});
    let out = dir.path().join("pooled.json");
    let both = eval::pool(&[dir.path().to_path_buf(), second.clone()], Some(&out)).unwrap();
    let (one, two) = (&report.rows[0], &both.rows[0]);
    assert_eq!(two.episodes, 2);
    assert_eq!(two.success_pct, one.success_pct);
    let close = |a: f64, b: f64| (a - b).abs() <= 1e-9 * a.abs().max(1.0);
    assert!(close(
        two.safety_interventions_per_min,
        one.safety_interventions_per_min
    ));
    assert!(close(
        two.named_arm_motion_pct.unwrap(),
        one.named_arm_motion_pct.unwrap()
    ));
    assert_eq!(two.seams.switches, 2 * one.seams.switches);
    assert_eq!(
        both.episodes[1].file,
        second.join("other.mcap").to_string_lossy()
    );
    let written: serde_json::Value = serde_json::from_slice(&std::fs::read(&out).unwrap()).unwrap();
    assert_eq!(written["episodes"].as_array().unwrap().len(), 2);
    assert_eq!(written["model_id"], "small-random");
    // No folder, another policy's folder, or an episode twice, is refused.
    assert!(matches!(eval::pool(&[], None), Err(EvalError::NoFolders)));
    let other = folder("other", &|j| j["model_id"] = "another-model".into());
    let err = eval::pool(&[dir.path().to_path_buf(), other], None).unwrap_err();
    assert!(matches!(err, EvalError::Settings { .. }), "{err}");
    let err = eval::pool(&[second.clone(), second], None).unwrap_err();
    assert!(
        matches!(
            err,
            EvalError::Duplicate {
                seed: 1_000_001,
                ..
            }
        ),
        "{err}"
    );
}

#[test]
fn eval_open_scores_every_chosen_tick_against_the_executed_commands() {
    use operator_console::dataset::{Recorded, SessionReport, TickSampling};
    use operator_console::eval_open::{self, OpenLoopOptions};

    let dir = tempfile::tempdir().unwrap();
    let demos = dir.path().join("demos");
    let records = collect::run(
        &CollectOptions {
            driver: Driver::Expert,
            pregrasp_jitter_m: 0.0,
            tasks: collect::parse_tasks("lift_red_right").unwrap(),
            episodes_per_task: 1,
            seed_base: 3,
            out: demos.clone(),
            width: 160,
            height: 120,
            time_limit: Duration::from_secs(15),
            hold: Duration::from_millis(500),
        },
        |_| {},
    )
    .unwrap();
    let file = demos.join(&records[0].file);
    let out = dir.path().join("open");
    let options = OpenLoopOptions {
        key: String::new(), // run_local asks the service it starts
        every: 16,
        first_s: None,
        timeout: Duration::from_secs(20),
        out: Some(out.clone()),
        self_check: false,
        instruction: None,
    };
    let serve = || ServeConfig::random("open-test", policy_service::serve::small::NAME);
    let files = [file.clone()];
    let report = eval_open::run_local(serve(), &files, &options, |_, _| {}).unwrap();

    // Every 16th running tick was asked about and scored; none failed.
    let rec = Recorded::read(&file).unwrap();
    let aloha = schemas::embodiment::Embodiment::builtin("agilex_aloha").unwrap();
    let ticks = rec.ticks(
        &aloha,
        25.0,
        TickSampling::every(16),
        &mut SessionReport::default(),
    );
    assert!(ticks.len() >= 4, "{}", ticks.len());
    assert_eq!(report.chunks, ticks.len(), "{report:?}");
    assert!(report.failed.is_empty(), "{:?}", report.failed);
    assert!(!report.trained);
    assert_eq!(report.joints.len(), 14);
    assert_eq!(report.horizon_mse.len(), 64);
    assert!(report.horizon_mse.iter().all(|v| v.is_finite() && *v > 0.0));
    assert!(report.mse > 0.0 && report.joints.iter().all(|j| j.max_abs > 0.0));
    let agreement = report.gripper_agreement.unwrap();
    assert!((0.0..=1.0).contains(&agreement), "{agreement}");

    // Each tick's noise seed is fixed, so a rerun scores exactly the same.
    let again = eval_open::run_local(serve(), &files, &options, |_, _| {}).unwrap();
    assert_eq!(again.mse, report.mse);
    // Told its own instruction, the policy scores exactly the same; told another, the chunks
    // change with the words (these random weights embed any text differently).
    let told = |text: &str| {
        let options = OpenLoopOptions {
            out: None,
            instruction: Some(text.into()),
            ..options.clone()
        };
        eval_open::run_local(serve(), &files, &options, |_, _| {}).unwrap()
    };
    let recorded = ticks[0].request.instruction.clone();
    let own = told(&recorded);
    assert_eq!(own.mse, report.mse);
    assert_eq!(own.instruction.as_deref(), Some(recorded.as_str()));
    let other = told("lift the blue cube with the left arm");
    assert_ne!(other.mse, report.mse);
    assert!(other
        .to_string()
        .contains("instead of its recorded instruction"));

    // Only the first second: the ticks of that window at the same stride, and the report says so.
    let head = eval_open::run_local(
        serve(),
        &files,
        &OpenLoopOptions {
            out: None,
            first_s: Some(1.0),
            ..options.clone()
        },
        |_, _| {},
    )
    .unwrap();
    let window = TickSampling {
        only_first_s: Some(1.0),
        ..TickSampling::every(16)
    };
    let in_window = rec.ticks(&aloha, 25.0, window, &mut SessionReport::default());
    assert!(!in_window.is_empty() && in_window.len() < ticks.len());
    assert!(in_window.iter().all(|t| t.index < ticks[0].index + 25));
    assert_eq!(head.chunks, in_window.len());
    assert!(head.to_string().contains("first 1 s"), "{head}");

    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("eval_open.json")).unwrap()).unwrap();
    assert_eq!(json["chunks"], ticks.len());
    for png in ["horizon.png", "joints.png"] {
        let bytes = std::fs::read(out.join(png)).unwrap();
        assert_eq!(&bytes[1..4], b"PNG", "{png}");
    }
    assert!(report.to_string().contains("| right_gripper |"), "{report}");
}
