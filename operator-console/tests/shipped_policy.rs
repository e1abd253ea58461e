//! The shipped policy (`policy-service/models/sim-lift`, see its MODEL.md): the README's demo
//! command serves it by default, and it does what the instruction says, closed loop through the
//! real stack, on seeds it was never trained on.
#![cfg(feature = "demo")]

use std::process::Command;
use std::time::Duration;

use operator_console::collect::{self, CollectOptions, Driver, EpisodeOutcome, CAMERA_SIZE};
use operator_console::demo::SHIPPED_POLICY;
use policy_service::serve::ServeConfig;

/// Model id the shipped policy.toml names.
const SHIPPED_MODEL_ID: &str = "sim-lift";

#[test]
fn the_readme_demo_serves_the_shipped_policy() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("demo.mcap");
    let out = Command::new(env!("CARGO_BIN_EXE_operator-console"))
        .args(["demo", "--headless", "--duration", "8"])
        .args(["--task", "lift_green_left", "--seed", "1000003"])
        .arg("--out")
        .arg(&file)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stdout}\n{stderr}");
    assert!(
        stdout.contains(&format!(
            "policy            {SHIPPED_MODEL_ID} (trained weights)"
        )),
        "{stdout}"
    );
    assert!(stdout.contains("task              "), "{stdout}");
    assert!(file.exists());
}

#[test]
fn the_shipped_policy_does_the_instruction_on_held_out_seeds() {
    let dir = tempfile::tempdir().unwrap();
    let serve = ServeConfig::load(std::path::Path::new(SHIPPED_POLICY)).unwrap();
    let episodes = CollectOptions {
        driver: Driver::Expert, // replaced by the started service
        pregrasp_jitter_m: 0.0,
        tasks: collect::parse_tasks(
            "lift_red_left,lift_red_right,lift_green_left,lift_green_right,lift_blue_left,lift_blue_right",
        )
        .unwrap(),
        episodes_per_task: 1,
        // Training used seeds 10000..10040 and 20000..20040; MODEL.md's table 1000000 on.
        seed_base: 3_000_000,
        out: dir.path().to_path_buf(),
        width: CAMERA_SIZE.0,
        height: CAMERA_SIZE.1,
        time_limit: Duration::from_secs(10),
        hold: Duration::from_millis(300),
    };
    let report = operator_console::eval::run(serve, episodes, Default::default(), |_| {}).unwrap();
    assert!(report.settings.trained);
    assert_eq!(report.settings.model_id, SHIPPED_MODEL_ID);
    // MODEL.md: the policy moves the arm the instruction names (an instruction-blind policy
    // scores 50%, random weights about that) and lifts the named cube in about one episode of
    // eight, too few for a bar on six episodes. So the bars are the arm, that another cube or
    // the other arm is rare (2 of 140 in MODEL.md's table: one of six has a 10% chance, two
    // under 1%), and the safety filter's interventions.
    let wrong = report
        .episodes
        .iter()
        .filter(|e| {
            matches!(
                e.outcome,
                EpisodeOutcome::WrongArm | EpisodeOutcome::WrongCube
            )
        })
        .count();
    assert!(
        wrong <= 1,
        "{wrong} of 6 lifted the wrong cube or used the wrong arm\n{report}"
    );
    let all = report.rows.last().unwrap();
    assert_eq!(all.instruction, "all");
    assert!(
        all.safety_interventions_per_min < MAX_INTERVENTIONS_PER_MIN,
        "{:.0} interventions / min\n{report}",
        all.safety_interventions_per_min
    );
    for row in &report.rows {
        let share = row.named_arm_motion_pct.unwrap();
        assert!(
            share >= MIN_NAMED_ARM_PCT,
            "{}: {share:.0}%\n{report}",
            row.instruction
        );
    }
    let successes = report
        .episodes
        .iter()
        .filter(|e| e.outcome == EpisodeOutcome::Success)
        .count();
    eprintln!("{successes} of 6 succeeded\n{report}");
}

/// The most safety interventions per minute the shipped policy may cause over the six episodes
/// (MODEL.md: about 370; random weights about 5200, the checkpoint shipped before this one 2100).
const MAX_INTERVENTIONS_PER_MIN: f64 = 1000.0;

/// Of both arms' commanded motion, the least share the named arm must have in every episode
/// (MODEL.md's table: about 80% on average).
const MIN_NAMED_ARM_PCT: f64 = 65.0;
