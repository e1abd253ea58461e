//! The simulator's camera model: a pinhole view and how it projects (glam, right-handed, y up,
//! clip depth 0..1 with the near plane at clip z = 0). The renderer and the camera mounts both
//! use it; it depends on neither.

use glam::camera::rh;
use glam::{Mat4, Vec2, Vec3, Vec4Swizzles};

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
