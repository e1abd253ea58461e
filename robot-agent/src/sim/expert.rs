//! A scripted expert that solves each task from privileged world state, one command per tick.
//!
//! It moves a Cartesian setpoint per arm toward the current phase's goal at a bounded speed,
//! solves damped-least-squares IK from the last command, and limits each joint's change per tick
//! to just under the embodiment's velocity limit, so its commands are smooth demonstrations a
//! policy could imitate and the safety filter would pass unchanged.

use super::kinematics::{ArmJoints, IkOptions, ARM_DOF};
use super::scene::{CubeColor, Side, World, CUBE_SIZE, GRIPPER_MAX_GAP};
use super::tasks::Task;
use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};
use schemas::embodiment::Embodiment;
use std::f64::consts::FRAC_PI_2;

/// Cartesian setpoint speed limits.
const LINEAR_SPEED: f64 = 0.20;
const ANGULAR_SPEED: f64 = 1.5;
/// Fraction of each joint's velocity limit the expert commands at most.
const VELOCITY_MARGIN: f64 = 0.9;
/// A goal counts as reached when the measured tool is this close.
const POSITION_TOLERANCE: f64 = 0.004;
const ORIENTATION_TOLERANCE: f64 = 0.05;
/// Heights above the cube centre of the pre-grasp and of the lift.
const PREGRASP_HEIGHT: f64 = 0.10;
const LIFT_HEIGHT: f64 = 0.12;
/// Ticks to wait for fingers to close on a cube before trying the grasp again.
const GRASP_TIMEOUT_TICKS: usize = 40;
/// Where the right arm presents the cube for the handover, world frame.
const HANDOVER_POINT: [f64; 3] = [0.32, -0.02, 0.22];
/// How far from the cube the left gripper starts its sideways approach.
const SIDE_APPROACH: f64 = 0.10;
/// The left fingers open only this wide for the handover, to stay clear of the right palm.
const HANDOVER_GAP: f64 = 0.055;

/// Stages of the scripts; lift tasks use Approach..Lift then Hold.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Phase {
    Approach,
    Descend,
    Close,
    Lift,
    Present,
    LeftApproach,
    LeftInsert,
    LeftClose,
    RightOpen,
    RightRetreat,
    Hold,
}

/// Where one arm's tool should go and what its gripper should do (state units).
#[derive(Debug, Clone, Copy, PartialEq)]
struct Goal {
    pose: Isometry3<f64>,
    gripper: f64,
}

/// What the expert last commanded for one arm.
#[derive(Debug, Clone, Copy, PartialEq)]
struct ArmPlan {
    joints: ArmJoints,
    gripper: f64,
    /// The Cartesian setpoint (world frame) the joints were solved for.
    setpoint: Isometry3<f64>,
}

/// The scripted expert for one task.
#[derive(Debug, Clone)]
pub struct Expert {
    task: Task,
    embodiment: Embodiment,
    dt: f64,
    phase: Phase,
    phase_ticks: usize,
    plans: Option<[ArmPlan; 2]>,
    goals: [Goal; 2],
    retries: usize,
}

impl Expert {
    pub fn new(task: Task, embodiment: &Embodiment) -> Self {
        Self {
            task,
            embodiment: embodiment.clone(),
            dt: 1.0 / embodiment.control_hz,
            phase: Phase::Approach,
            phase_ticks: 0,
            plans: None,
            goals: [Goal { pose: Isometry3::identity(), gripper: 0.0 }; 2],
            retries: 0,
        }
    }

    /// The stage the script is in (for logs and test messages).
    pub fn phase(&self) -> Phase {
        self.phase
    }

    /// How many grasps had to be tried again.
    pub fn retries(&self) -> usize {
        self.retries
    }

    /// The joint targets for the next control tick, native order, command units.
    pub fn next_command(&mut self, world: &World) -> Vec<f32> {
        let mut plans = match self.plans {
            Some(p) => p,
            None => {
                let plans = Side::BOTH.map(|s| ArmPlan {
                    joints: world.arm(s).q,
                    gripper: world.arm(s).gripper,
                    setpoint: world.tool_pose(s),
                });
                self.plans = Some(plans);
                self.enter(Phase::Approach, world, &plans);
                plans
            }
        };
        for side in Side::BOTH {
            let i = side.index();
            plans[i] = self.track(world, side, plans[i], &self.goals[i]);
        }
        self.plans = Some(plans);
        self.phase_ticks += 1;
        if let Some(next) = self.transition(world, &plans) {
            self.enter(next, world, &plans);
        }
        let state = world.native_vector([&plans[0].joints, &plans[1].joints], [plans[0].gripper, plans[1].gripper]);
        self.embodiment.joints.iter().zip(state).map(|(j, v)| j.state_to_command(v)).collect()
    }

    /// The arm that picks the red cube from the table.
    fn picker(&self) -> Side {
        match self.task {
            Task::LiftRedLeft => Side::Left,
            Task::LiftRedRight | Task::HandoverRightToLeft => Side::Right,
        }
    }

    /// Moves one arm's setpoint a tick toward its goal and solves IK for it.
    fn track(&self, world: &World, side: Side, plan: ArmPlan, goal: &Goal) -> ArmPlan {
        let arm = world.arm(side);
        let setpoint = step_toward(&plan.setpoint, &goal.pose, LINEAR_SPEED * self.dt, ANGULAR_SPEED * self.dt);
        let local = arm.base.inverse() * setpoint;
        let opts = IkOptions { max_iterations: 30, ..IkOptions::default() };
        let solution = world.model().solve_ik(&local, &plan.joints, arm.limits(), &opts);
        let mut joints = plan.joints;
        for k in 0..ARM_DOF {
            let limit = VELOCITY_MARGIN * arm.velocity_max()[k] * self.dt;
            joints[k] += (solution.joints[k] - plan.joints[k]).clamp(-limit, limit);
        }
        let gripper_limit = VELOCITY_MARGIN * arm.gripper_velocity_max() * self.dt;
        let gripper = plan.gripper + (goal.gripper - plan.gripper).clamp(-gripper_limit, gripper_limit);
        ArmPlan { joints, gripper, setpoint }
    }

    /// Whether both arms' setpoints are at their goals and the measured tools have arrived.
    fn reached(&self, world: &World, plans: &[ArmPlan; 2]) -> bool {
        Side::BOTH.iter().all(|&s| {
            let goal = &self.goals[s.index()];
            let plan = &plans[s.index()];
            let actual = world.tool_pose(s);
            pose_distance(&plan.setpoint, &goal.pose) == (0.0, 0.0)
                && (actual.translation.vector - goal.pose.translation.vector).norm() < POSITION_TOLERANCE
                && actual.rotation.angle_to(&goal.pose.rotation) < ORIENTATION_TOLERANCE
                && (plan.gripper - goal.gripper).abs() < 1e-9
        })
    }

    fn transition(&mut self, world: &World, plans: &[ArmPlan; 2]) -> Option<Phase> {
        let red = world.cube(CubeColor::Red)?;
        let picker = self.picker();
        let reached = self.reached(world, plans);
        match self.phase {
            Phase::Approach if reached => Some(Phase::Descend),
            Phase::Descend if reached => Some(Phase::Close),
            Phase::Close if red.held_by(picker) && self.phase_ticks >= 5 => Some(Phase::Lift),
            Phase::Close if self.phase_ticks > GRASP_TIMEOUT_TICKS => {
                self.retries += 1;
                Some(Phase::Approach)
            }
            Phase::Lift if !red.held_by(picker) => {
                self.retries += 1;
                Some(Phase::Approach)
            }
            Phase::Lift if reached => Some(match self.task {
                Task::HandoverRightToLeft => Phase::Present,
                _ => Phase::Hold,
            }),
            Phase::Present if reached => Some(Phase::LeftApproach),
            Phase::LeftApproach if reached => Some(Phase::LeftInsert),
            Phase::LeftInsert if reached => Some(Phase::LeftClose),
            Phase::LeftClose if red.held_by(Side::Left) && self.phase_ticks >= 5 => Some(Phase::RightOpen),
            Phase::LeftClose if self.phase_ticks > GRASP_TIMEOUT_TICKS => {
                self.retries += 1;
                Some(Phase::LeftApproach)
            }
            Phase::RightOpen if !red.held_by(Side::Right) && world.arm(Side::Right).gap() > 1.5 * CUBE_SIZE => {
                Some(Phase::RightRetreat)
            }
            Phase::RightRetreat if reached => Some(Phase::Hold),
            _ => None,
        }
    }

    /// Starts a phase: fixes both arms' goals from the world as it is now.
    fn enter(&mut self, phase: Phase, world: &World, plans: &[ArmPlan; 2]) {
        self.phase = phase;
        self.phase_ticks = 0;
        let Some(red) = world.cube(CubeColor::Red) else {
            return;
        };
        let cube = red.pose;
        let open = |s: Side| world.arm(s).gripper_max();
        let hold = |s: Side| Goal { pose: plans[s.index()].setpoint, gripper: plans[s.index()].gripper };
        let picker = self.picker();
        let mut goals = Side::BOTH.map(hold);
        let p = picker.index();
        match phase {
            Phase::Approach | Phase::Descend => {
                let rotation = self.choose_rotation(world, picker, plans, &top_down_grasps(&cube));
                let height = if phase == Phase::Approach { PREGRASP_HEIGHT } else { 0.0 };
                let at = cube.translation.vector + Vector3::new(0.0, 0.0, height);
                goals[p] = Goal { pose: Isometry3::from_parts(at.into(), rotation), gripper: open(picker) };
            }
            Phase::Close => goals[p].gripper = 0.0,
            Phase::Lift => {
                goals[p].pose.translation.vector.z += LIFT_HEIGHT;
                goals[p].gripper = 0.0;
            }
            Phase::Present => {
                let [x, y, z] = HANDOVER_POINT;
                let candidates = [0.0, std::f64::consts::PI].map(|yaw| top_down(yaw));
                let rotation = self.choose_rotation(world, Side::Right, plans, &candidates);
                goals[1] = Goal { pose: Isometry3::from_parts(Translation3::new(x, y, z), rotation), gripper: 0.0 };
            }
            Phase::LeftApproach | Phase::LeftInsert => {
                let offset = if phase == Phase::LeftApproach { SIDE_APPROACH } else { 0.0 };
                let rotation = self.choose_rotation(world, Side::Left, plans, &side_grasps());
                let at = cube.translation.vector + Vector3::new(0.0, offset, 0.0);
                let gap = HANDOVER_GAP / GRIPPER_MAX_GAP * open(Side::Left);
                goals[0] = Goal { pose: Isometry3::from_parts(at.into(), rotation), gripper: gap };
            }
            Phase::LeftClose => goals[0].gripper = 0.0,
            Phase::RightOpen => goals[1].gripper = open(Side::Right),
            Phase::RightRetreat => {
                goals[1].pose.translation.vector += Vector3::new(0.0, -0.05, 0.10);
            }
            Phase::Hold => {}
        }
        self.goals = goals;
    }

    /// Of several acceptable tool orientations at the goal, the one IK reaches best from the
    /// arm's current command; ties go to the one needing the least rotation.
    fn choose_rotation(
        &self,
        world: &World,
        side: Side,
        plans: &[ArmPlan; 2],
        candidates: &[UnitQuaternion<f64>],
    ) -> UnitQuaternion<f64> {
        let arm = world.arm(side);
        let plan = &plans[side.index()];
        let reference = match world.cube(CubeColor::Red) {
            Some(c) => c.pose.translation.vector,
            None => plan.setpoint.translation.vector,
        };
        let opts = IkOptions { max_iterations: 200, ..IkOptions::default() };
        let score = |r: &UnitQuaternion<f64>| {
            let target = arm.base.inverse() * Isometry3::from_parts(reference.into(), *r);
            let s = world.model().solve_ik(&target, &plan.joints, arm.limits(), &opts);
            let reach = s.position_error + opts.orientation_weight * s.orientation_error;
            (reach > 1e-3, plan.setpoint.rotation.angle_to(r))
        };
        candidates
            .iter()
            .copied()
            .min_by(|a, b| score(a).partial_cmp(&score(b)).unwrap_or(std::cmp::Ordering::Equal))
            .unwrap_or(plan.setpoint.rotation)
    }
}

/// Tool pointing straight down with the fingers opening along world heading `yaw`.
fn top_down(yaw: f64) -> UnitQuaternion<f64> {
    let y = Vector3::new(yaw.cos(), yaw.sin(), 0.0);
    let z = -Vector3::z();
    frame(y.cross(&z), y, z)
}

/// Top-down grasps of a cube: fingers across each pair of side faces.
fn top_down_grasps(cube: &Isometry3<f64>) -> Vec<UnitQuaternion<f64>> {
    let x = cube.rotation * Vector3::x();
    let yaw = x.y.atan2(x.x);
    (0..4).map(|k| top_down(yaw + k as f64 * FRAC_PI_2)).collect()
}

/// Sideways grasps from the robot's left (approach toward -y), fingers on the top and bottom.
fn side_grasps() -> Vec<UnitQuaternion<f64>> {
    let z = -Vector3::y();
    [Vector3::z(), -Vector3::z()].into_iter().map(|y| frame(y.cross(&z), y, z)).collect()
}

fn frame(x: Vector3<f64>, y: Vector3<f64>, z: Vector3<f64>) -> UnitQuaternion<f64> {
    let m = Matrix3::from_columns(&[x, y, z]);
    UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(m))
}

/// Moves `from` toward `to` by at most `max_linear` metres and `max_angular` radians.
fn step_toward(from: &Isometry3<f64>, to: &Isometry3<f64>, max_linear: f64, max_angular: f64) -> Isometry3<f64> {
    let d = to.translation.vector - from.translation.vector;
    let dist = d.norm();
    let translation = if dist <= max_linear { to.translation.vector } else { from.translation.vector + d * (max_linear / dist) };
    let angle = from.rotation.angle_to(&to.rotation);
    let rotation = if angle <= max_angular {
        to.rotation
    } else {
        from.rotation.try_slerp(&to.rotation, max_angular / angle, 1e-9).unwrap_or(to.rotation)
    };
    Isometry3::from_parts(translation.into(), rotation)
}

/// (metres, radians) between two poses.
fn pose_distance(a: &Isometry3<f64>, b: &Isometry3<f64>) -> (f64, f64) {
    ((a.translation.vector - b.translation.vector).norm(), a.rotation.angle_to(&b.rotation))
}
