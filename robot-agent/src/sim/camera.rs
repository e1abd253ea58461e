//! Where the three simulated cameras sit and how they project (glam, right-handed, y up,
//! clip depth 0..1 with the near plane at clip z = 0).

use super::scene::{iso_to_mat4, Side, World};
use glam::camera::rh;
use glam::{Mat4, Vec2, Vec3, Vec4Swizzles};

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

/// A pinhole camera: pose, projection and image size.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraView {
    pub eye: Vec3,
    pub view_proj: Mat4,
    pub width: u32,
    pub height: u32,
}

/// Far clip plane; nothing in the scene is farther.
const FAR: f32 = 20.0;

impl CameraView {
    /// A camera at `eye` looking at `target`, vertical field of view in degrees.
    pub fn look_at(
        eye: Vec3,
        target: Vec3,
        up: Vec3,
        fov_y_deg: f32,
        (width, height): (u32, u32),
        near: f32,
    ) -> Self {
        let view = rh::view::look_at_mat4(eye, target, up);
        let aspect = width as f32 / height.max(1) as f32;
        let proj = rh::proj::directx::perspective(fov_y_deg.to_radians(), aspect, near, FAR);
        Self {
            eye,
            view_proj: proj * view,
            width,
            height,
        }
    }

    /// Pixel coordinates (x right, y down, pixel centres at +0.5) of a world point, or `None`
    /// when it is behind the camera or outside the image.
    pub fn project(&self, world: Vec3) -> Option<Vec2> {
        let clip = self.view_proj * world.extend(1.0);
        if clip.w <= 0.0 || clip.z < 0.0 {
            return None;
        }
        let ndc = clip.xyz() / clip.w;
        let px = Vec2::new(
            (ndc.x * 0.5 + 0.5) * self.width as f32,
            (0.5 - ndc.y * 0.5) * self.height as f32,
        );
        let inside =
            px.x >= 0.0 && px.y >= 0.0 && px.x < self.width as f32 && px.y < self.height as f32;
        inside.then_some(px)
    }
}
