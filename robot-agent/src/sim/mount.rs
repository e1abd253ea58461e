//! Where the three simulated cameras sit: fixed over the table or riding on a gripper, so a
//! mount's view follows the world.

use super::camera::CameraView;
use super::scene::{iso_to_mat4, Side, World};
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

    /// The camera's pose and projection in the current world.
    pub fn view(self, world: &World, width: u32, height: u32) -> CameraView {
        match self {
            Mount::Exterior => CameraView::look_at(
                Vec3::new(-0.30, 0.0, 0.70),
                Vec3::new(0.35, 0.0, 0.0),
                Vec3::Z,
                60.0,
                (width, height),
                0.05,
            ),
            Mount::Wrist(side) => {
                let tool = iso_to_mat4(&world.tool_pose(side));
                let eye = tool.transform_point3(Vec3::new(-0.065, 0.0, -0.07));
                let target = tool.transform_point3(Vec3::new(0.0, 0.0, 0.12));
                let up = tool.transform_vector3(-Vec3::X);
                CameraView::look_at(eye, target, up, 70.0, (width, height), 0.01)
            }
        }
    }
}
