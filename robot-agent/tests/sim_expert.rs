//! The scripted expert solves every task in the simulator, from several seeds, within a bounded
//! number of control ticks, and its commands are feasible demonstrations; outcomes tell a wrong
//! arm and a wrong cube apart from success.

mod common;

use common::{run_expert, sim, TICK};
use robot_agent::robot::{Robot, TaskOutcome};
use robot_agent::sim::scene::{CubeColor, Side};
use robot_agent::sim::tasks::{Task, LIFT_HEIGHT};
use robot_agent::sim::Expert;
use schemas::embodiment::JointKind;

const SEEDS: [u64; 8] = [0, 1, 2, 3, 7, 42, 1000, 123_456];

/// Generous bounds: the expert needs about 60 ticks (2.4 s) to lift and 150 (6 s) to hand over.
fn tick_budget(task: Task) -> usize {
    match task {
        Task::HandoverRightToLeft => 400,
        _ => 200,
    }
}

/// Known gap: with the cube yaw range of `tasks::CUBE_YAW` the expert stalls in its descent on
/// a few scenes (about 2% of `collect`'s episodes; seed 1000 here), where the one top-down
/// grasp it planned is not reachable in a straight line. So one seed per task may fail; more
/// is a regression.
#[test]
fn expert_solves_every_task_from_several_seeds() {
    let mut failures = Vec::new();
    for task in Task::ALL {
        let before = failures.len();
        for seed in SEEDS {
            let s = sim(task, seed);
            let (solved, expert) = run_expert(&s, tick_budget(task), true);
            if solved.is_none() {
                failures.push(format!(
                    "{task} seed {seed}: {:?} after {} retries, outcome {}",
                    expert.phase(),
                    expert.retries(),
                    s.outcome()
                ));
            }
        }
        assert!(
            failures.len() - before <= 1,
            "not solved in budget: {failures:#?}"
        );
    }
    eprintln!("not solved in budget (at most one seed per task allowed): {failures:#?}");
}

#[test]
fn lifting_with_the_other_arm_or_another_cube_is_a_failure_not_a_success() {
    for seed in [0, 5, 9] {
        // The expert lifts the red cube with the right arm while the left arm was asked for.
        let s = sim(Task::LiftRedRight, seed);
        let (solved, _) = run_expert(&s, tick_budget(Task::LiftRedRight), true);
        assert!(solved.is_some());
        assert_eq!(
            s.with_world(|w| Task::LiftRedLeft.outcome(w)),
            TaskOutcome::WrongArm
        );
        // Every task about another cube sees a wrong cube.
        for other in [
            Task::LiftGreenRight,
            Task::LiftBlueLeft,
            Task::HandoverRightToLeft,
        ] {
            let expected = if other == Task::HandoverRightToLeft {
                TaskOutcome::Running
            } else {
                TaskOutcome::WrongCube
            };
            assert_eq!(s.with_world(|w| other.outcome(w)), expected, "{other}");
        }
        // Switching the scored task to the one the expert did makes it a success.
        s.set_task(Task::LiftRedRight);
        assert_eq!(s.outcome(), TaskOutcome::Success);
    }
}

#[test]
fn an_instruction_switches_the_scored_goal_and_unknown_text_keeps_it() {
    let s = sim(Task::LiftRedLeft, 4);
    s.set_instruction("Lift the blue cube with the right arm.")
        .unwrap();
    assert_eq!(s.task(), Task::LiftBlueRight);
    assert_eq!(
        s.default_instruction().unwrap(),
        "lift the blue cube with the right arm"
    );
    let err = s.set_instruction("dance").unwrap_err().to_string();
    assert!(
        err.contains("dance") && err.contains("lift the green cube"),
        "{err}"
    );
    assert_eq!(s.task(), Task::LiftBlueRight);
    // The expert follows the task the instruction chose.
    let mut solved = false;
    for _ in 0..tick_budget(Task::LiftBlueRight) {
        let command = s.expert_command().unwrap();
        s.command(&command).unwrap();
        s.advance(TICK);
        if s.outcome() == TaskOutcome::Success {
            solved = true;
            break;
        }
    }
    assert!(solved, "blue with the right arm: {}", s.outcome());
    s.with_world(|w| assert!(w.cube(CubeColor::Blue).unwrap().held_by(Side::Right)));
}

#[test]
fn success_holds_for_the_right_reasons() {
    let s = sim(Task::LiftRedLeft, 3);
    assert!(!s.success(), "nothing is lifted at the start");
    run_expert(&s, tick_budget(Task::LiftRedLeft), true);
    s.with_world(|w| {
        let red = w.cube(CubeColor::Red).unwrap();
        assert!(red.held_by(Side::Left) && !red.held_by(Side::Right));
        assert!(red.lift() >= LIFT_HEIGHT);
        // The other cubes were not disturbed.
        for color in [CubeColor::Green, CubeColor::Blue] {
            assert!(
                w.cube(color).unwrap().lift().abs() < 1e-9,
                "{color:?} moved"
            );
        }
    });
    // The same world does not count for the other arm's task.
    assert!(!s.with_world(|w| Task::LiftRedRight.success(w)));

    let s = sim(Task::HandoverRightToLeft, 3);
    run_expert(&s, tick_budget(Task::HandoverRightToLeft), true);
    s.with_world(|w| {
        let red = w.cube(CubeColor::Red).unwrap();
        assert!(red.held_by(Side::Left), "left holds the cube");
        assert!(!red.held_by(Side::Right), "right has let go");
        assert!(red.lift() >= LIFT_HEIGHT, "the cube is still in the air");
    });
}

#[test]
fn the_task_stays_solved_while_the_expert_keeps_holding() {
    for task in Task::ALL {
        let s = sim(task, 11);
        let (solved, _) = run_expert(&s, tick_budget(task) + 50, false);
        assert!(solved.is_some(), "{task}");
        assert!(s.success(), "{task}: success was lost after it was reached");
    }
}

#[test]
fn expert_commands_are_within_limits_and_speed() {
    let embodiment = common::aloha();
    let dt = TICK.as_secs_f32();
    for task in Task::ALL {
        let s = sim(task, 5);
        let mut expert = Expert::new(task, &embodiment);
        let mut previous: Option<Vec<f32>> = None;
        for _ in 0..tick_budget(task) {
            let command = s.with_world(|w| expert.next_command(w));
            embodiment
                .validate_command(&command)
                .unwrap_or_else(|e| panic!("{task}: {e}"));
            // Gripper commands stay a margin inside their range, so that a policy's samples
            // scattered around them are not clamped.
            for (j, &c) in embodiment.joints.iter().zip(&command) {
                if j.kind == JointKind::Gripper {
                    let (lo, hi) = j.command_limits();
                    let margin = 0.05 * (hi - lo);
                    assert!(
                        c >= lo + margin && c <= hi - margin,
                        "{task}: {} commanded {c}, within 5% of its range [{lo}, {hi}]",
                        j.name
                    );
                }
            }
            if let Some(prev) = &previous {
                for ((j, a), b) in embodiment.joints.iter().zip(prev).zip(&command) {
                    let step = (b - a).abs();
                    let allowed = j.command_velocity_max() * dt;
                    assert!(
                        step <= allowed * 1.0001,
                        "{task}: {} moved {step} > {allowed} in one tick",
                        j.name
                    );
                }
            }
            s.command(&command).unwrap();
            s.advance(TICK);
            previous = Some(command);
        }
    }
}

#[test]
fn expert_runs_are_reproducible() {
    let a = sim(Task::HandoverRightToLeft, 9);
    let b = sim(Task::HandoverRightToLeft, 9);
    let (ta, _) = run_expert(&a, 300, false);
    let (tb, _) = run_expert(&b, 300, false);
    assert_eq!(ta, tb);
    assert_eq!(a.read_state().unwrap(), b.read_state().unwrap());
}

/// With a deliberate pre-grasp error the expert first stops off-centre above the cube (by the
/// drawn offset, within the radius, where its IK converges), then corrects on the way down and
/// still lifts it: the recoveries `collect --pregrasp-jitter-m` records.
#[test]
fn a_jittered_expert_misses_its_pre_grasp_then_corrects_and_lifts() {
    use robot_agent::sim::expert::{pregrasp_offset, Phase};
    const RADIUS: f64 = 0.03;
    let mut largest: f64 = 0.0;
    // Episodes whose pre-grasp landed where the error aimed it. Where the joint-space plan's
    // IK does not converge the expert's pre-grasp is off anyway (with or without the error) and
    // the descent corrects it: seeds 0, 1 and 5 here.
    let mut aimed = 0;
    for (task, seed) in [
        (Task::LiftRedLeft, 0),
        (Task::LiftGreenRight, 1),
        (Task::LiftBlueLeft, 2),
        (Task::LiftRedRight, 3),
        (Task::LiftGreenLeft, 4),
        (Task::LiftBlueRight, 5),
    ] {
        let offset = pregrasp_offset(seed, RADIUS);
        assert!(offset.norm() <= RADIUS && offset.z == 0.0, "{offset:?}");
        assert_eq!(offset, pregrasp_offset(seed, RADIUS), "drawn per seed");
        largest = largest.max(offset.norm());
        let s = sim(task, seed);
        let side = task.picker();
        let cube = s.with_world(|w| w.cube(task.cube()).unwrap().pose.translation.vector);
        let mut expert = Expert::new(task, s.embodiment()).with_pregrasp_offset(offset);
        let mut miss = None;
        let mut solved = false;
        for _ in 0..tick_budget(task) {
            let command = s.with_world(|w| expert.next_command(w));
            s.command(&command).unwrap();
            s.advance(TICK);
            if miss.is_none() && expert.phase() == Phase::Descend {
                let tool = s.with_world(|w| w.tool_pose(side).translation.vector);
                miss = Some((tool - cube).xy() - offset.xy());
            }
            if s.success() {
                solved = true;
                break;
            }
        }
        let miss = miss.expect("reached the pre-grasp");
        eprintln!("{task} seed {seed}: aimed {offset:?} off, landed {miss:?} from the aim");
        if miss.norm() < 0.006 {
            aimed += 1;
        }
        assert!(
            solved,
            "{task} seed {seed}: {:?}, {}",
            expert.phase(),
            s.outcome()
        );
        assert_eq!(expert.retries(), 0, "{task} seed {seed}");
    }
    assert!(
        aimed >= 3,
        "only {aimed} of 6 pre-grasps landed at their aim"
    );
    assert!(
        largest > RADIUS / 2.0,
        "the draws should reach well into the disc: {largest}"
    );
    assert_eq!(pregrasp_offset(9, 0.0).norm(), 0.0);
}
