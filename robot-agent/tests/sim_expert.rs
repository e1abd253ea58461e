//! The scripted expert solves every task in the simulator, from several seeds, within a bounded
//! number of control ticks, and its commands are feasible demonstrations.

mod common;

use common::{run_expert, sim, TICK};
use robot_agent::robot::Robot;
use robot_agent::sim::scene::{CubeColor, Side};
use robot_agent::sim::tasks::{Task, LIFT_HEIGHT};
use robot_agent::sim::Expert;

const SEEDS: [u64; 5] = [0, 1, 2, 7, 42];

/// Generous bounds: the expert needs about 60 ticks (2.4 s) to lift and 150 (6 s) to hand over.
fn tick_budget(task: Task) -> usize {
    match task {
        Task::LiftRedLeft | Task::LiftRedRight => 200,
        Task::HandoverRightToLeft => 400,
    }
}

#[test]
fn expert_solves_every_task_from_several_seeds() {
    for task in Task::ALL {
        for seed in SEEDS {
            let s = sim(task, seed);
            let (solved, expert) = run_expert(&s, tick_budget(task), true);
            assert!(
                solved.is_some(),
                "{task} seed {seed}: not solved in {} ticks; stuck in {:?} after {} retries",
                tick_budget(task),
                expert.phase(),
                expert.retries()
            );
        }
    }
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
