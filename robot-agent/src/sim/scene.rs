//! The simulated world: two arms on a table, coloured cubes, grasping and falling.
//!
//! World frame: z up, the table top at z = 0, x pointing away from the robot (the arms face
//! +x), y to the robot's left. Lengths in metres, joint angles in radians; gripper positions in
//! the embodiment's state units (0 = closed, `position_max` = open by [`GRIPPER_MAX_GAP`]).

use super::kinematics::{ArmFrames, ArmJoints, ArmModel, ARM_DOF};
use super::render::{Lighting, Solid};
use super::SimError;
use glam::{Mat4, Vec3};
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use rand::Rng;
use schemas::action_space;
use schemas::embodiment::{Embodiment, JointKind};

/// Edge length of every cube.
pub const CUBE_SIZE: f64 = 0.04;
/// Finger gap of a fully open gripper (AgileX: 80 mm).
pub const GRIPPER_MAX_GAP: f64 = 0.08;
/// Table extent in x and y, and the floor height.
pub const TABLE_X: (f64, f64) = (-0.20, 0.80);
pub const TABLE_Y: (f64, f64) = (-0.60, 0.60);
pub const FLOOR_Z: f64 = -0.75;
/// Where the arm bases stand on the table (left at +y).
pub const LEFT_BASE: [f64; 3] = [0.0, 0.25, 0.0];
pub const RIGHT_BASE: [f64; 3] = [0.0, -0.25, 0.0];

/// Joint servo time constant: how fast a joint closes on its target when not speed-limited.
const SERVO_TAU: f64 = 0.04;
/// Integration step; `World::step` splits longer intervals into steps of at most this.
const SUBSTEP: f64 = 0.005;
const GRAVITY: f64 = 9.81;
/// A cube counts as between the fingers when its centre, in the tool frame, lies within these
/// half-extents across the fingers (x) and along the approach (z).
const GRASP_SLACK_X: f64 = 0.015;
const GRASP_SLACK_Z: f64 = 0.02;
/// The gripper lets go once it opens this much wider than the cube it holds.
const RELEASE_MARGIN: f64 = 0.002;
/// Fingers only hold a cube squarely: a contact span more than this times the edge (a cube
/// gripped across its corners) slips.
const MAX_GRIP_SPAN: f64 = 1.2;

/// One of the two arms. Index 0 is left, 1 is right, matching [`World::arms`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Side {
    Left,
    Right,
}

impl Side {
    pub const BOTH: [Side; 2] = [Side::Left, Side::Right];

    pub fn index(self) -> usize {
        match self {
            Side::Left => 0,
            Side::Right => 1,
        }
    }

    pub fn other(self) -> Side {
        match self {
            Side::Left => Side::Right,
            Side::Right => Side::Left,
        }
    }

    /// Prefix of this arm's unified slot names (`left_arm_joint_0_pos`, ...).
    fn slot_prefix(self) -> &'static str {
        match self {
            Side::Left => "left",
            Side::Right => "right",
        }
    }
}

/// Cube colours the tasks refer to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum CubeColor {
    Red,
    Green,
    Blue,
}

impl CubeColor {
    pub const ALL: [CubeColor; 3] = [CubeColor::Red, CubeColor::Green, CubeColor::Blue];

    /// Albedo, linear 0..1.
    pub fn albedo(self) -> [f32; 3] {
        match self {
            CubeColor::Red => [0.85, 0.08, 0.08],
            CubeColor::Green => [0.10, 0.70, 0.15],
            CubeColor::Blue => [0.10, 0.20, 0.90],
        }
    }
}

/// Where one arm's joints sit in the embodiment's native vector, and their limits.
#[derive(Debug, Clone, PartialEq)]
struct ArmSpec {
    joints: [usize; ARM_DOF],
    gripper: usize,
    limits: [(f64, f64); ARM_DOF],
    velocity_max: [f64; ARM_DOF],
    gripper_max: f64,
    gripper_velocity_max: f64,
}

impl ArmSpec {
    /// Finds the arm's joints by their unified slots, so any embodiment file that maps both
    /// Piper-like arms works whatever its native order.
    fn from_embodiment(embodiment: &Embodiment, side: Side) -> Result<Self, SimError> {
        let find = |slot_name: String, kind: JointKind| -> Result<usize, SimError> {
            let slot = action_space::slot(&slot_name).ok_or_else(|| SimError::Embodiment {
                name: embodiment.name.clone(),
                message: format!("unknown slot {slot_name}"),
            })?;
            let index = embodiment
                .joints
                .iter()
                .position(|j| j.slot == slot)
                .ok_or_else(|| SimError::Embodiment {
                    name: embodiment.name.clone(),
                    message: format!("no joint maps to {slot_name}; the simulator needs two 6-DoF arms with grippers"),
                })?;
            if embodiment.joints[index].kind != kind {
                return Err(SimError::Embodiment {
                    name: embodiment.name.clone(),
                    message: format!(
                        "joint {} ({slot_name}) is not a {kind:?} joint",
                        embodiment.joints[index].name
                    ),
                });
            }
            Ok(index)
        };
        let prefix = side.slot_prefix();
        let mut joints = [0; ARM_DOF];
        for (k, j) in joints.iter_mut().enumerate() {
            *j = find(format!("{prefix}_arm_joint_{k}_pos"), JointKind::Revolute)?;
        }
        let gripper = find(format!("{prefix}_gripper_open"), JointKind::Gripper)?;
        let js = &embodiment.joints;
        let g = &js[gripper];
        if g.position_min != 0.0 {
            return Err(SimError::Embodiment {
                name: embodiment.name.clone(),
                message: format!(
                    "gripper {} must close at 0, its range starts at {}",
                    g.name, g.position_min
                ),
            });
        }
        Ok(Self {
            joints,
            gripper,
            limits: joints.map(|i| (js[i].position_min as f64, js[i].position_max as f64)),
            velocity_max: joints.map(|i| js[i].velocity_max as f64),
            gripper_max: g.position_max as f64,
            gripper_velocity_max: g.velocity_max as f64,
        })
    }
}

/// One arm's joints (state units), targets, and where it stands.
#[derive(Debug, Clone, PartialEq)]
pub struct Arm {
    spec: ArmSpec,
    pub base: Isometry3<f64>,
    pub q: ArmJoints,
    pub q_target: ArmJoints,
    pub gripper: f64,
    pub gripper_target: f64,
}

impl Arm {
    /// Finger gap in metres.
    pub fn gap(&self) -> f64 {
        self.gripper / self.spec.gripper_max * GRIPPER_MAX_GAP
    }

    /// Joint limits in radians, from the embodiment.
    pub fn limits(&self) -> &[(f64, f64); ARM_DOF] {
        &self.spec.limits
    }

    /// Gripper position when fully open, state units, from the embodiment.
    pub fn gripper_max(&self) -> f64 {
        self.spec.gripper_max
    }

    /// Gripper speed limit, state units per second, from the embodiment.
    pub fn gripper_velocity_max(&self) -> f64 {
        self.spec.gripper_velocity_max
    }

    /// Joint speed limits in rad/s, from the embodiment.
    pub fn velocity_max(&self) -> &[f64; ARM_DOF] {
        &self.spec.velocity_max
    }
}

/// A cube and who holds it.
#[derive(Debug, Clone, PartialEq)]
pub struct Cube {
    pub color: CubeColor,
    pub pose: Isometry3<f64>,
    fall_speed: f64,
    /// Per arm, the cube's pose in that arm's tool frame while the arm grips it.
    grips: [Option<Isometry3<f64>>; 2],
    /// The arm whose motion the cube follows (the first to grip it).
    carrier: Option<Side>,
}

impl Cube {
    fn resting(color: CubeColor, x: f64, y: f64, yaw: f64) -> Self {
        Self {
            color,
            pose: Isometry3::from_parts(
                Translation3::new(x, y, CUBE_SIZE / 2.0),
                UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw),
            ),
            fall_speed: 0.0,
            grips: [None, None],
            carrier: None,
        }
    }

    /// Whether the given arm's fingers are closed on this cube.
    pub fn held_by(&self, side: Side) -> bool {
        self.grips[side.index()].is_some()
    }

    /// Height of the cube's centre above where it would rest on the table.
    pub fn lift(&self) -> f64 {
        self.pose.translation.z - CUBE_SIZE / 2.0
    }

    /// Contact span of the fingers on this cube when they close along `axis` (world frame).
    fn span_along(&self, axis: &Vector3<f64>) -> f64 {
        let local = self.pose.rotation.inverse() * axis;
        CUBE_SIZE * (local.x.abs() + local.y.abs() + local.z.abs())
    }

    /// The height this cube comes to rest at below its current position.
    fn rest_z(&self) -> f64 {
        let p = self.pose.translation;
        let on_table = p.x >= TABLE_X.0 && p.x <= TABLE_X.1 && p.y >= TABLE_Y.0 && p.y <= TABLE_Y.1;
        if on_table {
            CUBE_SIZE / 2.0
        } else {
            FLOOR_Z + CUBE_SIZE / 2.0
        }
    }
}

/// Where a cube starts: colour, table position and yaw.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CubePlacement {
    pub color: CubeColor,
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
}

/// How far one camera sits from its nominal mount in this episode: a calibration a policy
/// must not overfit to.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct CameraJitter {
    /// Eye offset in metres (world frame for the exterior camera, tool frame on a wrist).
    pub eye: Vec3,
    /// Look-direction tilt in radians, across and up the image.
    pub tilt: [f32; 2],
}

/// One episode's camera and lighting deviations; the default is the nominal rig.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Appearance {
    /// Exterior, left wrist, right wrist.
    pub cameras: [CameraJitter; 3],
    pub lighting: Lighting,
}

/// Eye offset (m, per axis) and tilt (rad, per axis) bounds: exterior, then wrists.
const EXTERIOR_JITTER: (f32, f32) = (0.004, 0.017);
const WRIST_JITTER: (f32, f32) = (0.002, 0.012);

impl Appearance {
    /// A few millimetres and about a degree per camera; the light's direction, ambient and
    /// brightness a little off nominal.
    pub fn sample(rng: &mut impl Rng) -> Self {
        let mut camera = |(eye, tilt): (f32, f32)| CameraJitter {
            eye: Vec3::new(
                rng.random_range(-eye..eye),
                rng.random_range(-eye..eye),
                rng.random_range(-eye..eye),
            ),
            tilt: [rng.random_range(-tilt..tilt), rng.random_range(-tilt..tilt)],
        };
        let cameras = [
            camera(EXTERIOR_JITTER),
            camera(WRIST_JITTER),
            camera(WRIST_JITTER),
        ];
        let nominal = Lighting::default();
        let lighting = Lighting {
            direction: nominal.direction
                + Vec3::new(
                    rng.random_range(-0.15..0.15),
                    rng.random_range(-0.15..0.15),
                    rng.random_range(-0.1..0.1),
                ),
            ambient: rng.random_range(0.30..0.40),
            gain: rng.random_range(0.85..1.15),
        };
        Self { cameras, lighting }
    }

    /// The jitter of the camera on `side`'s wrist.
    pub fn wrist(&self, side: Side) -> &CameraJitter {
        &self.cameras[1 + side.index()]
    }
}

/// Everything that moves, and the rules that move it.
#[derive(Debug, Clone, PartialEq)]
pub struct World {
    model: ArmModel,
    dims: usize,
    pub arms: [Arm; 2],
    pub cubes: Vec<Cube>,
    /// Joint velocities over the last `step`, native order, state units per second.
    velocities: Vec<f32>,
    /// Simulated time since the world was built.
    pub elapsed_ns: u64,
    /// How the cameras and light deviate from nominal (fixed for an episode).
    pub appearance: Appearance,
}

impl World {
    /// Arms at the embodiment's home pose, cubes where `placements` say.
    pub fn new(embodiment: &Embodiment, placements: &[CubePlacement]) -> Result<Self, SimError> {
        let home = embodiment.home_state();
        let arm = |side: Side, base: [f64; 3]| -> Result<Arm, SimError> {
            let spec = ArmSpec::from_embodiment(embodiment, side)?;
            let q = spec.joints.map(|i| home[i] as f64);
            let gripper = home[spec.gripper] as f64;
            Ok(Arm {
                spec,
                base: Isometry3::translation(base[0], base[1], base[2]),
                q,
                q_target: q,
                gripper,
                gripper_target: gripper,
            })
        };
        Ok(Self {
            model: ArmModel::piper(),
            dims: embodiment.dims(),
            arms: [arm(Side::Left, LEFT_BASE)?, arm(Side::Right, RIGHT_BASE)?],
            cubes: placements
                .iter()
                .map(|p| Cube::resting(p.color, p.x, p.y, p.yaw))
                .collect(),
            velocities: vec![0.0; embodiment.dims()],
            elapsed_ns: 0,
            appearance: Appearance::default(),
        })
    }

    /// The arm geometry shared by both arms.
    pub fn model(&self) -> &ArmModel {
        &self.model
    }

    pub fn arm(&self, side: Side) -> &Arm {
        &self.arms[side.index()]
    }

    /// The first cube of a colour.
    pub fn cube(&self, color: CubeColor) -> Option<&Cube> {
        self.cubes.iter().find(|c| c.color == color)
    }

    /// Puts a cube at a pose, free of any gripper (tests and scripted scenes).
    pub fn place_cube(&mut self, color: CubeColor, pose: Isometry3<f64>) -> Result<(), SimError> {
        let cube = self
            .cubes
            .iter_mut()
            .find(|c| c.color == color)
            .ok_or(SimError::NoSuchCube { color })?;
        cube.pose = pose;
        cube.grips = [None, None];
        cube.carrier = None;
        cube.fall_speed = 0.0;
        Ok(())
    }

    /// Sets joint targets from state-unit values in native order, clamped to the joint ranges
    /// (a real servo cannot be driven past its end stops either).
    pub fn set_targets(&mut self, state_targets: &[f32]) {
        for arm in &mut self.arms {
            for k in 0..ARM_DOF {
                let (lo, hi) = arm.spec.limits[k];
                arm.q_target[k] = (state_targets[arm.spec.joints[k]] as f64).clamp(lo, hi);
            }
            arm.gripper_target =
                (state_targets[arm.spec.gripper] as f64).clamp(0.0, arm.spec.gripper_max);
        }
    }

    /// Joint positions, native order, state units.
    pub fn positions(&self) -> Vec<f32> {
        let mut out = Vec::new();
        self.positions_into(&mut out);
        out
    }

    /// [`Self::positions`] into a reused buffer.
    pub fn positions_into(&self, out: &mut Vec<f32>) {
        self.native_vector_into(
            [&self.arms[0].q, &self.arms[1].q],
            [self.arms[0].gripper, self.arms[1].gripper],
            out,
        );
    }

    /// Per-arm joint angles and gripper positions (state units) laid out in the embodiment's
    /// native order; arms are indexed by [`Side::index`].
    pub fn native_vector(&self, joints: [&ArmJoints; 2], grippers: [f64; 2]) -> Vec<f32> {
        let mut out = Vec::new();
        self.native_vector_into(joints, grippers, &mut out);
        out
    }

    /// [`Self::native_vector`] into a reused buffer.
    pub fn native_vector_into(
        &self,
        joints: [&ArmJoints; 2],
        grippers: [f64; 2],
        out: &mut Vec<f32>,
    ) {
        out.clear();
        out.resize(self.dims, 0.0);
        for (i, arm) in self.arms.iter().enumerate() {
            for k in 0..ARM_DOF {
                out[arm.spec.joints[k]] = joints[i][k] as f32;
            }
            out[arm.spec.gripper] = grippers[i] as f32;
        }
    }

    /// Joint velocities over the last step, native order, state units per second.
    pub fn velocities(&self) -> &[f32] {
        &self.velocities
    }

    /// All joint frames of an arm, in the world frame.
    pub fn arm_frames(&self, side: Side) -> ArmFrames {
        let arm = self.arm(side);
        let mut f = self.model.forward(&arm.q);
        for j in &mut f.joints {
            *j = arm.base * *j;
        }
        f.tool = arm.base * f.tool;
        f
    }

    /// The grasp point frame of an arm, in the world frame.
    pub fn tool_pose(&self, side: Side) -> Isometry3<f64> {
        let arm = self.arm(side);
        arm.base * self.model.forward(&arm.q).tool
    }

    /// Advances time by `dt` seconds.
    pub fn step(&mut self, dt: f64) {
        if dt <= 0.0 || !dt.is_finite() {
            return;
        }
        let before = self.positions();
        let n = (dt / SUBSTEP).ceil().max(1.0) as usize;
        let h = dt / n as f64;
        for _ in 0..n {
            self.substep(h);
        }
        let after = self.positions();
        for ((v, a), b) in self.velocities.iter_mut().zip(&after).zip(&before) {
            *v = ((a - b) as f64 / dt) as f32;
        }
        self.elapsed_ns += (dt * 1e9).round() as u64;
    }

    fn substep(&mut self, h: f64) {
        for arm in &mut self.arms {
            for k in 0..ARM_DOF {
                arm.q[k] = track(arm.q[k], arm.q_target[k], arm.spec.velocity_max[k], h);
            }
        }
        let tools = Side::BOTH.map(|s| self.tool_pose(s));
        for side in Side::BOTH {
            let i = side.index();
            let arm = &self.arms[i];
            let gap_before = arm.gap();
            let to_gap = GRIPPER_MAX_GAP / arm.spec.gripper_max;
            let mut gripper = track(
                arm.gripper,
                arm.gripper_target,
                arm.spec.gripper_velocity_max,
                h,
            );
            let finger_axis = tools[i].rotation * Vector3::y();
            match self.cubes.iter().position(|c| c.held_by(side)) {
                Some(k) => {
                    let span = self.cubes[k].span_along(&finger_axis);
                    if gripper * to_gap > span + RELEASE_MARGIN {
                        self.release(k, side, &tools);
                    } else {
                        gripper = gripper.max(span / to_gap);
                    }
                }
                None => {
                    let gap_after = gripper * to_gap;
                    let caught = self.cubes.iter().position(|c| {
                        let span = c.span_along(&finger_axis);
                        let local = tools[i]
                            .inverse_transform_point(&Point3::from(c.pose.translation.vector));
                        span <= MAX_GRIP_SPAN * CUBE_SIZE
                            && gap_before > span
                            && gap_after <= span
                            && local.x.abs() < GRASP_SLACK_X
                            && local.z.abs() < GRASP_SLACK_Z
                            && local.y.abs() < gap_before / 2.0
                    });
                    if let Some(k) = caught {
                        let cube = &mut self.cubes[k];
                        gripper = cube.span_along(&finger_axis) / to_gap;
                        cube.grips[i] = Some(tools[i].inverse() * cube.pose);
                        cube.carrier.get_or_insert(side);
                        cube.fall_speed = 0.0;
                    }
                }
            }
            self.arms[i].gripper = gripper;
        }
        for cube in &mut self.cubes {
            match cube.carrier {
                Some(side) => {
                    if let Some(grip) = cube.grips[side.index()] {
                        cube.pose = tools[side.index()] * grip;
                    }
                }
                None => fall(cube, h),
            }
        }
    }

    /// The arm lets go of cube `k`; if the other arm still grips it, that arm carries it on.
    fn release(&mut self, k: usize, side: Side, tools: &[Isometry3<f64>; 2]) {
        let cube = &mut self.cubes[k];
        cube.grips[side.index()] = None;
        if cube.carrier == Some(side) {
            let other = side.other();
            cube.carrier = cube.grips[other.index()].map(|_| other);
            if cube.carrier.is_some() {
                // Re-anchor to where the cube is now, so it does not jump to the older grip.
                cube.grips[other.index()] = Some(tools[other.index()].inverse() * cube.pose);
            }
        }
    }

    /// Boxes to draw: table, floor, arms, grippers, cubes. Appends to `out` (cleared first) so
    /// a renderer can reuse one buffer frame after frame.
    pub fn solids(&self, out: &mut Vec<Solid>) {
        out.clear();
        let (x0, x1) = TABLE_X;
        let (y0, y1) = TABLE_Y;
        out.push(Solid::aabb(
            Vec3::new(x0 as f32, y0 as f32, -0.03),
            Vec3::new(x1 as f32, y1 as f32, 0.0),
            [0.62, 0.47, 0.32],
        ));
        out.push(Solid::aabb(
            Vec3::new(-3.0, -3.0, FLOOR_Z as f32 - 0.01),
            Vec3::new(3.0, 3.0, FLOOR_Z as f32),
            [0.35, 0.35, 0.38],
        ));
        for side in Side::BOTH {
            self.arm_solids(side, out);
        }
        for cube in &self.cubes {
            let size = CUBE_SIZE as f32;
            out.push(Solid {
                transform: iso_to_mat4(&cube.pose) * Mat4::from_scale(Vec3::splat(size)),
                color: cube.color.albedo(),
            });
        }
    }

    fn arm_solids(&self, side: Side, out: &mut Vec<Solid>) {
        const LINK: [f32; 3] = [0.55, 0.56, 0.60];
        const BODY: [f32; 3] = [0.12, 0.12, 0.14];
        const FINGER: [f32; 3] = [0.30, 0.30, 0.32];
        let arm = self.arm(side);
        let base = arm.base;
        let f = self.model.forward(&arm.q);
        let shoulder = self.model.links[0].d as f32;
        out.push(Solid {
            transform: iso_to_mat4(&base)
                * Mat4::from_translation(Vec3::new(0.0, 0.0, shoulder / 2.0))
                * Mat4::from_scale(Vec3::new(0.09, 0.09, shoulder)),
            color: BODY,
        });
        // Links as beams from the base through each distinct joint origin to the flange,
        // thinner toward the wrist.
        let mut from = Point3::origin();
        let mut link = 0;
        for frame in &f.joints {
            let to = Point3::from(frame.translation.vector);
            if (to - from).norm() > 1e-4 {
                let thickness = [0.07, 0.065, 0.055, 0.05, 0.045][link.min(4)];
                out.push(Solid::beam(
                    to_vec3(&(base * from)),
                    to_vec3(&(base * to)),
                    thickness,
                    LINK,
                ));
                link += 1;
                from = to;
            }
        }
        // Gripper in the tool frame: the flange sits at z = -tool_offset, the palm face at
        // z = -0.035, finger pads span z in [-0.035, 0.02] either side of the gap.
        let tool = iso_to_mat4(&(base * f.tool));
        let flange = -self.model.tool_offset as f32;
        let palm = -0.035_f32;
        out.push(Solid {
            transform: tool
                * Mat4::from_translation(Vec3::new(0.0, 0.0, (flange + palm) / 2.0))
                * Mat4::from_scale(Vec3::new(0.05, 0.1, palm - flange)),
            color: BODY,
        });
        let half_gap = (arm.gap() / 2.0) as f32;
        for sign in [-1.0_f32, 1.0] {
            out.push(Solid {
                transform: tool
                    * Mat4::from_translation(Vec3::new(
                        0.0,
                        sign * (half_gap + 0.005),
                        (palm + 0.02) / 2.0,
                    ))
                    * Mat4::from_scale(Vec3::new(0.018, 0.01, 0.02 - palm)),
                color: FINGER,
            });
        }
    }
}

/// First-order approach of `target` with time constant [`SERVO_TAU`], at most `v_max` fast.
fn track(q: f64, target: f64, v_max: f64, h: f64) -> f64 {
    let step = (target - q) * (1.0 - (-h / SERVO_TAU).exp());
    let limit = v_max * h;
    q + step.clamp(-limit, limit)
}

/// A free cube falls until it rests, then settles flat keeping its heading. One let go of
/// inside the table (fingers do not collide with it) comes to rest on top of it.
fn fall(cube: &mut Cube, h: f64) {
    let rest = cube.rest_z();
    let z = cube.pose.translation.z;
    if (z - rest).abs() <= 1e-9 && cube.fall_speed == 0.0 {
        return;
    }
    cube.fall_speed += GRAVITY * h;
    let new_z = z - cube.fall_speed * h;
    if new_z <= rest {
        cube.pose.translation.z = rest;
        cube.fall_speed = 0.0;
        let heading = cube.pose.rotation * Vector3::x();
        let yaw = heading.y.atan2(heading.x);
        cube.pose.rotation = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw);
    } else {
        cube.pose.translation.z = new_z;
    }
}

/// nalgebra (f64 kinematics) to glam (f32 rendering).
pub fn iso_to_mat4(iso: &Isometry3<f64>) -> Mat4 {
    let m = iso.to_homogeneous().cast::<f32>();
    Mat4::from_cols_slice(m.as_slice())
}

fn to_vec3(p: &Point3<f64>) -> Vec3 {
    Vec3::new(p.x as f32, p.y as f32, p.z as f32)
}
