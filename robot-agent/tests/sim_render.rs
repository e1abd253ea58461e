//! Rendering sanity and determinism of the simulated cameras, checked by decoding the JPEG
//! frames with a real decoder.

mod common;

use common::{aloha, decode, mean_rgb, run_expert, sim, sim_sized, TICK};
use glam::Vec3;
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion};
use robot_agent::robot::{Robot, RobotError};
use robot_agent::sim::scene::{CubeColor, Side, CUBE_SIZE};
use robot_agent::sim::tasks::Task;
use robot_agent::sim::{SimConfig, SimError, SimRobot};
use std::sync::Arc;

fn resting_at(x: f64, y: f64) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(x, y, CUBE_SIZE / 2.0),
        UnitQuaternion::identity(),
    )
}

/// Whether a pixel is clearly the cube colour: that channel bright enough and dominant, whatever
/// the face's shading.
fn is_colour(rgb: [f32; 3], color: CubeColor) -> bool {
    let k = match color {
        CubeColor::Red => 0,
        CubeColor::Green => 1,
        CubeColor::Blue => 2,
    };
    rgb[k] > 60.0 && (0..3).all(|i| i == k || rgb[k] > 1.8 * rgb[i])
}

/// The share of a frame's pixels that are clearly `color`.
fn colour_share(frame: &robot_agent::robot::CameraFrame, color: CubeColor) -> f64 {
    let (pixels, _, _) = decode(frame);
    let n = pixels
        .chunks_exact(3)
        .filter(|p| is_colour([p[0] as f32, p[1] as f32, p[2] as f32], color))
        .count();
    n as f64 / (pixels.len() / 3) as f64
}

/// Pixel coordinates of a world point in a camera, as integers.
fn pixel(s: &SimRobot, camera: &str, p: Vec3) -> (usize, usize) {
    let px = s
        .camera_view(camera)
        .unwrap()
        .project(p)
        .expect("point is in view");
    (px.x as usize, px.y as usize)
}

#[test]
fn cubes_placed_at_known_points_appear_at_their_projected_pixels() {
    let s = sim(Task::LiftRedLeft, 0);
    let spots = [
        (CubeColor::Red, 0.40, 0.10),
        (CubeColor::Green, 0.30, -0.12),
        (CubeColor::Blue, 0.50, 0.0),
    ];
    for (color, x, y) in spots {
        s.with_world_mut(|w| w.place_cube(color, resting_at(x, y)))
            .unwrap();
    }
    let frame = s.capture("exterior").unwrap();
    let (pixels, width, _) = decode(&frame);
    for (color, x, y) in spots {
        // The centre of the top face, which the exterior camera looks down on.
        let (px, py) = pixel(
            &s,
            "exterior",
            Vec3::new(x as f32, y as f32, CUBE_SIZE as f32),
        );
        let seen = mean_rgb(&pixels, width, px, py, 1);
        assert!(
            is_colour(seen, color),
            "{color:?} cube at ({x}, {y}) -> pixel ({px}, {py}) shows {seen:?}"
        );
    }
    // A bare patch of table between them is table-coloured, not any cube's.
    let (px, py) = pixel(&s, "exterior", Vec3::new(0.45, -0.20, 0.0));
    let table = mean_rgb(&pixels, width, px, py, 1);
    assert!(
        CubeColor::ALL.iter().all(|&c| !is_colour(table, c)),
        "table patch looks like a cube: {table:?}"
    );
    assert!(
        table[0] > table[1] && table[1] > table[2],
        "table should be brown: {table:?}"
    );
}

#[test]
fn moving_a_cube_moves_its_pixels_and_left_is_left() {
    let s = sim(Task::LiftRedLeft, 0);
    s.with_world_mut(|w| w.place_cube(CubeColor::Red, resting_at(0.40, 0.15)))
        .unwrap();
    let left_of_robot = s.capture("exterior").unwrap();
    let at_left = pixel(&s, "exterior", Vec3::new(0.40, 0.15, 0.04));
    s.with_world_mut(|w| w.place_cube(CubeColor::Red, resting_at(0.40, -0.15)))
        .unwrap();
    let right_of_robot = s.capture("exterior").unwrap();
    let at_right = pixel(&s, "exterior", Vec3::new(0.40, -0.15, 0.04));
    // The camera looks forward over the arms, so the robot's left is the image's left.
    assert!(
        at_left.0 < 320 && at_right.0 > 320,
        "{at_left:?} {at_right:?}"
    );
    let (a, w, _) = decode(&left_of_robot);
    let (b, _, _) = decode(&right_of_robot);
    assert!(is_colour(
        mean_rgb(&a, w, at_left.0, at_left.1, 1),
        CubeColor::Red
    ));
    assert!(!is_colour(
        mean_rgb(&a, w, at_right.0, at_right.1, 1),
        CubeColor::Red
    ));
    assert!(is_colour(
        mean_rgb(&b, w, at_right.0, at_right.1, 1),
        CubeColor::Red
    ));
    assert!(!is_colour(
        mean_rgb(&b, w, at_left.0, at_left.1, 1),
        CubeColor::Red
    ));
}

#[test]
fn a_wrist_camera_sees_what_is_in_front_of_its_gripper() {
    let s = sim(Task::LiftRedLeft, 0);
    for side in Side::BOTH {
        let tool = s.with_world(|w| w.tool_pose(side));
        let ahead = tool * Point3::new(0.0, 0.0, 0.10);
        s.with_world_mut(|w| {
            w.place_cube(
                CubeColor::Blue,
                Isometry3::from_parts(ahead.coords.into(), tool.rotation),
            )
        })
        .unwrap();
        let camera = match side {
            Side::Left => "left_wrist",
            Side::Right => "right_wrist",
        };
        let frame = s.capture(camera).unwrap();
        let (pixels, width, _) = decode(&frame);
        let (px, py) = pixel(
            &s,
            camera,
            Vec3::new(ahead.x as f32, ahead.y as f32, ahead.z as f32),
        );
        let seen = mean_rgb(&pixels, width, px, py, 2);
        assert!(
            is_colour(seen, CubeColor::Blue),
            "{camera}: pixel ({px}, {py}) shows {seen:?}"
        );
        // The cube is in front of this gripper only: it fills a good part of this camera's view
        // and at most a sliver of the other wrist camera's.
        let other = s
            .capture(if camera == "left_wrist" {
                "right_wrist"
            } else {
                "left_wrist"
            })
            .unwrap();
        let here = colour_share(&frame, CubeColor::Blue);
        let there = colour_share(&other, CubeColor::Blue);
        assert!(
            here > 0.01 && there < here / 4.0,
            "{camera}: blue covers {here:.3} of its view and {there:.3} of the other wrist's"
        );
    }
}

#[test]
fn same_seed_and_commands_give_identical_frames() {
    let a = sim(Task::HandoverRightToLeft, 4);
    let b = sim(Task::HandoverRightToLeft, 4);
    for round in 0..3 {
        run_expert(&a, 20, false);
        run_expert(&b, 20, false);
        for camera in &aloha().cameras {
            let fa = a.capture(camera).unwrap();
            let fb = b.capture(camera).unwrap();
            assert_eq!(fa.jpeg, fb.jpeg, "round {round}, {camera}");
            assert_eq!(fa.stamp_ns, fb.stamp_ns);
        }
    }
}

#[test]
fn different_seeds_place_the_cubes_differently() {
    let a = sim(Task::LiftRedRight, 1);
    let b = sim(Task::LiftRedRight, 2);
    let poses = |s: &SimRobot| s.with_world(|w| w.cubes.iter().map(|c| c.pose).collect::<Vec<_>>());
    let (pa, pb) = (poses(&a), poses(&b));
    for (x, y) in pa.iter().zip(&pb) {
        assert!(
            (x.translation.vector - y.translation.vector).norm() > 1e-3,
            "a cube sits at the same place"
        );
    }
    // Each frame shows each cube where that seed put it.
    for s in [&a, &b] {
        let (pixels, width, _) = decode(&s.capture("exterior").unwrap());
        for (color, pose) in s.with_world(|w| {
            w.cubes
                .iter()
                .map(|c| (c.color, c.pose))
                .collect::<Vec<_>>()
        }) {
            let top = pose * Point3::new(0.0, 0.0, CUBE_SIZE / 2.0);
            let (px, py) = pixel(
                s,
                "exterior",
                Vec3::new(top.x as f32, top.y as f32, top.z as f32),
            );
            let seen = mean_rgb(&pixels, width, px, py, 1);
            assert!(
                is_colour(seen, color),
                "{color:?} at ({px}, {py}) shows {seen:?}"
            );
        }
    }
    // Same seed, same placement, even through a reset.
    let c = sim(Task::LiftRedRight, 7);
    c.reset(1).unwrap();
    assert_eq!(poses(&c), pa);
}

/// Sampling factors of each component from a baseline JPEG's SOF0 segment.
fn sampling_factors(jpeg: &[u8]) -> Vec<u8> {
    let at = jpeg
        .windows(2)
        .position(|w| w == [0xFF, 0xC0])
        .expect("baseline SOF0 marker");
    let n = jpeg[at + 9] as usize;
    (0..n).map(|i| jpeg[at + 10 + i * 3 + 1]).collect()
}

#[test]
fn frames_are_jpeg_at_the_configured_size_with_4_2_0_chroma() {
    for (w, h) in [(640, 480), (320, 240), (224, 224)] {
        let s = sim_sized(Task::LiftRedLeft, 0, w, h);
        for camera in &aloha().cameras {
            let frame = s.capture(camera).unwrap();
            assert_eq!(&frame.camera, camera);
            assert_eq!((frame.width, frame.height), (w, h));
            assert_eq!(&frame.jpeg[..2], &[0xFF, 0xD8]);
            let (pixels, dw, dh) = decode(&frame);
            assert_eq!((dw, dh), (w as usize, h as usize));
            assert_eq!(pixels.len(), dw * dh * 3);
            assert_eq!(
                sampling_factors(&frame.jpeg),
                [0x22, 0x11, 0x11],
                "{camera} {w}x{h}"
            );
        }
    }
}

#[test]
fn stamps_follow_simulated_time() {
    let s = sim(Task::LiftRedLeft, 0);
    let t0 = s.capture("exterior").unwrap().stamp_ns;
    assert_eq!(t0, s.read_state().unwrap().stamp_ns);
    s.advance(TICK);
    s.advance(TICK);
    assert_eq!(s.capture("left_wrist").unwrap().stamp_ns - t0, 80_000_000);
}

#[test]
fn bad_camera_names_and_configs_are_typed_errors() {
    let s = sim(Task::LiftRedLeft, 0);
    match s.capture("cam_high") {
        Err(RobotError::UnknownCamera { camera, known }) => {
            assert_eq!(camera, "cam_high");
            assert!(known.contains("exterior") && known.contains("left_wrist"));
        }
        other => panic!("expected UnknownCamera, got {other:?}"),
    }
    let bad = |config: SimConfig| SimRobot::new(aloha(), config).err();
    let base = SimConfig::default();
    assert!(matches!(
        bad(SimConfig { width: 0, ..base }),
        Some(SimError::Resolution { .. })
    ));
    assert!(matches!(
        bad(SimConfig {
            height: 5000,
            ..base
        }),
        Some(SimError::Resolution { .. })
    ));
    assert!(matches!(
        bad(SimConfig {
            jpeg_quality: 0,
            ..base
        }),
        Some(SimError::Quality(0))
    ));
    let mut embodiment = aloha();
    embodiment.cameras[0] = "overhead".into();
    assert!(matches!(
        SimRobot::new(embodiment, base).err(),
        Some(SimError::Camera { .. })
    ));
    let single = schemas::embodiment::Embodiment::builtin("single_arm_6dof").unwrap();
    let err = SimRobot::new(single, base)
        .err()
        .expect("a one-arm embodiment cannot drive two arms");
    assert!(err.to_string().contains("left_arm_joint_0_pos"), "{err}");
}

#[test]
fn cameras_capture_from_other_threads_while_the_control_thread_commands() {
    let s = Arc::new(sim(Task::LiftRedLeft, 0));
    let start = s.with_world(|w| w.positions());
    let cameras: Vec<_> = aloha()
        .cameras
        .into_iter()
        .map(|camera| {
            let s = Arc::clone(&s);
            std::thread::spawn(move || {
                (0..5)
                    .map(|_| decode(&s.capture(&camera).unwrap()).1)
                    .collect::<Vec<_>>()
            })
        })
        .collect();
    run_expert(&s, 40, false);
    for handle in cameras {
        assert_eq!(handle.join().unwrap(), vec![640; 5]);
    }
    // The commands really ran meanwhile: the expert moved the left arm off its start pose.
    let moved = s
        .with_world(|w| w.positions())
        .iter()
        .zip(&start)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    assert!(moved > 0.05, "the arm moved only {moved} rad in 40 ticks");
}
