//! Joint tracking, command handling, grasping and dropping in the simulator.

mod common;

use common::{sim, TICK};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use robot_agent::robot::{Robot, RobotError};
use robot_agent::sim::kinematics::IkOptions;
use robot_agent::sim::scene::{CubeColor, Side, CUBE_SIZE, FLOOR_Z, GRIPPER_MAX_GAP};
use robot_agent::sim::tasks::Task;
use robot_agent::sim::SimRobot;
use std::sync::Arc;

/// The robot's current state as a command that holds it there.
fn holding_command(s: &SimRobot) -> Vec<f32> {
    let state = s.read_state().unwrap().positions;
    s.embodiment()
        .joints
        .iter()
        .zip(state)
        .map(|(j, p)| j.state_to_command(p))
        .collect()
}

fn gripper_index(s: &SimRobot, side: Side) -> usize {
    let name = match side {
        Side::Left => "left_gripper",
        Side::Right => "right_gripper",
    };
    s.embodiment()
        .joints
        .iter()
        .position(|j| j.name == name)
        .unwrap()
}

/// Drives one arm's tool, pointing straight down, to `at` (world frame) by IK with the gripper
/// commanded to `gripper` (state units), and waits until it is there; returns the command.
fn reach_down(s: &SimRobot, side: Side, at: Vector3<f64>, gripper: f64) -> Vec<f32> {
    let joints = s.with_world(|w| {
        let arm = w.arm(side);
        let down = UnitQuaternion::face_towards(&-Vector3::z(), &Vector3::x());
        let target = arm.base.inverse() * Isometry3::from_parts(at.into(), down);
        let seed = [0.0, 1.2, -1.0, 0.0, 0.8, 0.0];
        let solution = w.model().solve_ik(
            &target,
            &seed,
            arm.limits(),
            &IkOptions {
                max_iterations: 500,
                ..IkOptions::default()
            },
        );
        assert!(solution.converged, "{solution:?}");
        w.native_vector([&solution.joints, &solution.joints], [gripper; 2])
    });
    let mut command = holding_command(s);
    let first = match side {
        Side::Left => 0,
        Side::Right => 7,
    };
    for k in first..first + 7 {
        command[k] = s.embodiment().joints[k].state_to_command(joints[k]);
    }
    s.command(&command).unwrap();
    for _ in 0..100 {
        s.advance(TICK);
    }
    let reached = s.with_world(|w| w.tool_pose(side).translation.vector);
    assert!((reached - at).norm() < 1e-4, "tool at {reached}");
    command
}

#[test]
fn joints_track_targets_no_faster_than_their_velocity_limits() {
    let s = sim(Task::LiftRedLeft, 0);
    let joints = s.embodiment().joints.clone();
    let start = s.read_state().unwrap().positions;
    // Far targets inside the limits: a full-range sweep for every joint, grippers closed.
    let target_state: Vec<f32> = joints
        .iter()
        .zip(&start)
        .map(|(j, &p)| {
            if p - j.position_min > j.position_max - p {
                j.position_min
            } else {
                j.position_max
            }
        })
        .collect();
    let command: Vec<f32> = joints
        .iter()
        .zip(&target_state)
        .map(|(j, &t)| j.state_to_command(t))
        .collect();
    s.command(&command).unwrap();
    let dt = TICK.as_secs_f32();
    let mut previous = start;
    let mut fastest = vec![0.0_f32; joints.len()];
    for _ in 0..150 {
        s.advance(TICK);
        let reading = s.read_state().unwrap();
        for (i, j) in joints.iter().enumerate() {
            let step = (reading.positions[i] - previous[i]).abs();
            assert!(
                step <= j.velocity_max * dt * 1.0001,
                "{} moved {step} in one tick",
                j.name
            );
            assert!(
                reading.velocities[i].abs() <= j.velocity_max * 1.0001,
                "{} reads {}",
                j.name,
                reading.velocities[i]
            );
            fastest[i] = fastest[i].max(step / dt);
        }
        previous = reading.positions;
    }
    for (i, j) in joints.iter().enumerate() {
        // The limit is what bounded the motion, not a sluggish servo...
        assert!(
            fastest[i] > 0.95 * j.velocity_max,
            "{} peaked at {} of {}",
            j.name,
            fastest[i],
            j.velocity_max
        );
        // ...and the joint got there.
        assert!(
            (previous[i] - target_state[i]).abs() < 1e-3,
            "{} ended at {}",
            j.name,
            previous[i]
        );
    }
}

#[test]
fn commands_are_converted_from_command_units_and_clamped_to_the_joint_range() {
    let s = sim(Task::LiftRedLeft, 0);
    let mut command = holding_command(&s);
    let g = gripper_index(&s, Side::Left);
    let gripper = s.embodiment().joints[g].clone();
    command[g] = gripper.command_limits().1 / 2.0; // half open, in command units
    command[1] = 100.0; // left J2 far past its end stop
    s.command(&command).unwrap();
    for _ in 0..100 {
        s.advance(TICK);
    }
    let state = s.read_state().unwrap().positions;
    assert!(
        (state[g] - gripper.position_max / 2.0).abs() < 1e-4,
        "gripper at {}",
        state[g]
    );
    assert_eq!(state[1], s.embodiment().joints[1].position_max);
}

#[test]
fn malformed_commands_are_rejected_and_change_nothing() {
    let s = sim(Task::LiftRedLeft, 0);
    let before = s.read_state().unwrap();
    assert_eq!(
        s.command(&[0.0; 13]),
        Err(RobotError::CommandLength {
            expected: 14,
            got: 13
        })
    );
    let mut nan = holding_command(&s);
    nan[0] = 3.0;
    nan[9] = f32::NAN;
    match s.command(&nan) {
        Err(RobotError::NonFinite { joint, .. }) => assert_eq!(joint, "right_joint3"),
        other => panic!("expected NonFinite, got {other:?}"),
    }
    let mut inf = holding_command(&s);
    inf[2] = f32::NEG_INFINITY;
    assert!(matches!(s.command(&inf), Err(RobotError::NonFinite { .. })));
    s.advance(TICK * 10);
    assert_eq!(
        s.read_state().unwrap().positions,
        before.positions,
        "a rejected command must not move the arm"
    );
}

#[test]
fn a_gripper_closed_around_a_cube_carries_it_and_opening_drops_it() {
    let s = sim(Task::LiftRedLeft, 0);
    let g = gripper_index(&s, Side::Left);
    let gripper_max = s.embodiment().joints[g].position_max;
    let open = gripper_max as f64;
    // Bring the open left gripper down over a spot on the table, then put the red cube there,
    // between the fingers with its faces square to them.
    let mut command = reach_down(
        &s,
        Side::Left,
        Vector3::new(0.30, 0.15, CUBE_SIZE / 2.0),
        open,
    );
    let tool = s.with_world(|w| w.tool_pose(Side::Left));
    let resting = Isometry3::from_parts(
        Translation3::new(tool.translation.x, tool.translation.y, CUBE_SIZE / 2.0),
        tool.rotation,
    );
    s.with_world_mut(|w| w.place_cube(CubeColor::Red, resting))
        .unwrap();
    command[g] = 0.0;
    s.command(&command).unwrap();
    for _ in 0..25 {
        s.advance(TICK);
    }
    let red = |s: &SimRobot| s.with_world(|w| w.cube(CubeColor::Red).unwrap().clone());
    assert!(red(&s).held_by(Side::Left));
    assert!(!red(&s).held_by(Side::Right));
    // The fingers stop on the cube instead of closing fully.
    let width_state = (CUBE_SIZE / GRIPPER_MAX_GAP) as f32 * gripper_max;
    let reading = s.read_state().unwrap().positions[g];
    assert!(
        (reading - width_state).abs() < 1e-4,
        "gripper reads {reading}, cube is {width_state}"
    );

    // Move the arm: the cube keeps its place in the gripper.
    let grip = |s: &SimRobot| {
        s.with_world(|w| w.tool_pose(Side::Left).inverse() * w.cube(CubeColor::Red).unwrap().pose)
    };
    let grip_before = grip(&s);
    let z_before = red(&s).pose.translation.z;
    let mut command = reach_down(&s, Side::Left, Vector3::new(0.30, 0.15, 0.10), 0.0);
    assert!(
        red(&s).pose.translation.z - z_before > 0.07,
        "the cube should have been lifted with the arm"
    );
    let drift = grip_before.inverse() * grip(&s);
    assert!(drift.translation.vector.norm() < 1e-9 && drift.rotation.angle() < 1e-9);

    // Open: the cube falls and comes to rest flat on the table below.
    command[g] = s.embodiment().joints[g].command_limits().1;
    s.command(&command).unwrap();
    let above = red(&s).pose.translation;
    for _ in 0..25 {
        s.advance(TICK);
    }
    let cube = red(&s);
    assert!(!cube.held_by(Side::Left));
    assert!(
        (cube.pose.translation.z - CUBE_SIZE / 2.0).abs() < 1e-12,
        "rests at z = {}",
        cube.pose.translation.z
    );
    assert!(
        (cube.pose.translation.x - above.x).abs() < 1e-12
            && (cube.pose.translation.y - above.y).abs() < 1e-12
    );
    assert!(
        (cube.pose.rotation * Vector3::z()).z > 1.0 - 1e-9,
        "lies flat"
    );
    assert!(!s.success(), "a dropped cube is not lifted");
}

#[test]
fn closing_next_to_a_cube_grasps_nothing() {
    let s = sim(Task::LiftRedLeft, 0);
    let g = gripper_index(&s, Side::Left);
    let open = s.embodiment().joints[g].position_max as f64;
    let mut command = reach_down(
        &s,
        Side::Left,
        Vector3::new(0.30, 0.15, CUBE_SIZE / 2.0),
        open,
    );
    let tool = s.with_world(|w| w.tool_pose(Side::Left));
    // 5 cm off the grasp point, across the fingers' width: not between the pads.
    let beside = tool * Isometry3::translation(0.05, 0.0, 0.0);
    s.with_world_mut(|w| w.place_cube(CubeColor::Red, beside))
        .unwrap();
    command[g] = 0.0;
    s.command(&command).unwrap();
    for _ in 0..25 {
        s.advance(TICK);
    }
    assert!(!s.with_world(|w| w.cube(CubeColor::Red).unwrap().held_by(Side::Left)));
    assert!(
        s.read_state().unwrap().positions[g] < 1e-6,
        "the gripper closes fully on air"
    );
    // Fingers already closed do not grab a cube put between them afterwards.
    s.with_world_mut(|w| w.place_cube(CubeColor::Red, tool))
        .unwrap();
    s.advance(TICK);
    assert!(!s.with_world(|w| w.cube(CubeColor::Red).unwrap().held_by(Side::Left)));
}

#[test]
fn free_cubes_come_to_rest_on_the_table_or_the_floor() {
    let s = sim(Task::LiftRedLeft, 0);
    let off_table =
        Isometry3::from_parts(Translation3::new(1.2, 0.0, 0.3), UnitQuaternion::identity());
    s.with_world_mut(|w| w.place_cube(CubeColor::Green, off_table))
        .unwrap();
    for _ in 0..30 {
        s.advance(TICK);
    }
    let z = s.with_world(|w| w.cube(CubeColor::Green).unwrap().pose.translation.z);
    assert!((z - (FLOOR_Z + CUBE_SIZE / 2.0)).abs() < 1e-12, "z = {z}");
    // One left inside the table top (a gripper pushed it there) ends up resting on it.
    let sunk = Isometry3::from_parts(
        Translation3::new(0.3, 0.0, -0.01),
        UnitQuaternion::identity(),
    );
    s.with_world_mut(|w| w.place_cube(CubeColor::Blue, sunk))
        .unwrap();
    s.advance(TICK);
    let z = s.with_world(|w| w.cube(CubeColor::Blue).unwrap().pose.translation.z);
    assert!((z - CUBE_SIZE / 2.0).abs() < 1e-12, "z = {z}");
}

#[test]
fn the_sim_is_a_shareable_robot() {
    let robot: Arc<dyn Robot> = Arc::new(sim(Task::LiftRedRight, 0));
    assert_eq!(robot.embodiment().name, "agilex_aloha");
    let reading = robot.read_state().unwrap();
    assert_eq!(reading.positions, robot.embodiment().home_state());
    assert_eq!(reading.velocities, vec![0.0; 14]);
}
