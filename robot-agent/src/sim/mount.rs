//! Where the three simulated cameras sit: fixed over the table or riding on a gripper, so a
//! mount's view follows the world.

use super::camera::CameraView;
use super::scene::{iso_to_mat4, CameraJitter, Side, World};
use glam::Vec3;

/// What a camera is fixed to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mount {
    /// Fixed above and behind the arm bases, looking down over the table (ALOHA's `cam_high`).
    Exterior,
    /// On top of a gripper, looking along its approach axis with the fingers in view.
    Wrist(Side),
}

impl Mount {
    /// The mount for one of the embodiment's camera names.
    pub fn for_name(name: &str) -> Option<Mount> {
        match name {
            "exterior" => Some(Mount::Exterior),
            "left_wrist" => Some(Mount::Wrist(Side::Left)),
            "right_wrist" => Some(Mount::Wrist(Side::Right)),
            _ => None,
        }
    }

    /// The camera's pose and projection in the current world, with the episode's jitter.
    pub fn view(self, world: &World, width: u32, height: u32) -> CameraView {
        let jitter = &world.appearance.cameras;
        match self {
            Mount::Exterior => {
                let (eye, target) = jittered(
                    Vec3::new(-0.30, 0.0, 0.70),
                    Vec3::new(0.31, 0.0, 0.0),
                    Vec3::Z,
                    &jitter[0],
                );
                // 40 degrees frames the cube region with the arm bases in the bottom corners:
                // a cube is then about 35 px wide at 640 x 480 and 5 px at the policy's 96 px.
                CameraView::look_at(eye, target, Vec3::Z, 40.0, (width, height), 0.05)
            }
            Mount::Wrist(side) => {
                let tool = iso_to_mat4(&world.tool_pose(side));
                let (eye, target) = jittered(
                    Vec3::new(-0.065, 0.0, -0.07),
                    Vec3::new(0.0, 0.0, 0.12),
                    -Vec3::X,
                    world.appearance.wrist(side),
                );
                let up = tool.transform_vector3(-Vec3::X);
                CameraView::look_at(
                    tool.transform_point3(eye),
                    tool.transform_point3(target),
                    up,
                    70.0,
                    (width, height),
                    0.01,
                )
            }
        }
    }
}

/// Eye and target moved by a jitter: the eye by its offset, the target with it and then across
/// and up the view by the tilt angles (small angles, so the offset is distance times angle).
fn jittered(eye: Vec3, target: Vec3, up: Vec3, jitter: &CameraJitter) -> (Vec3, Vec3) {
    let forward = target - eye;
    let distance = forward.length();
    let right = forward.cross(up).normalize_or_zero();
    let true_up = right.cross(forward).normalize_or_zero();
    let eye = eye + jitter.eye;
    let target =
        target + jitter.eye + (right * jitter.tilt[0] + true_up * jitter.tilt[1]) * distance;
    (eye, target)
}
