//! A scripted expert that solves each task from privileged world state, one command per tick.
//!
//! Large moves (to a pre-grasp, to the handover pose) are planned as straight lines in joint
//! space toward an IK solution chosen from several seeds, so the arm never wanders through a
//! wrist singularity; short moves near the cube (descend, lift, insert, retreat) move a Cartesian
//! setpoint at bounded speed and solve damped-least-squares IK each tick from the last command.
//! Every joint's change per tick stays just under the embodiment's velocity limit, so the
//! commands are smooth demonstrations a policy could imitate and the safety filter passes them
//! unchanged.

use super::kinematics::{ArmJoints, IkOptions, ARM_DOF};
use super::scene::{Arm, Side, World, CUBE_SIZE, GRIPPER_MAX_GAP};
use super::tasks::Task;
use nalgebra::{Isometry3, Matrix3, Rotation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use schemas::embodiment::Embodiment;
use std::f64::consts::{FRAC_PI_2, PI};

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
const LIFT_HEIGHT: f64 = 0.08;
/// Ticks to wait for fingers to close on a cube before trying the grasp again.
const GRASP_TIMEOUT_TICKS: usize = 40;
/// Where the right arm presents the cube for the handover, world frame.
const HANDOVER_POINT: [f64; 3] = [0.32, -0.02, 0.22];
/// How far from the cube the left gripper starts its approach in the handover.
const SIDE_APPROACH: f64 = 0.10;
/// The left fingers open only this wide for the handover, to stay clear of the right palm.
const HANDOVER_GAP: f64 = 0.055;
/// Fraction of the gripper's range the expert keeps its commands inside either end. A policy
/// trained on commands exactly at the ends scatters its samples about 4% of the range to both
/// sides of them, so the safety filter clamps about half its gripper commands; 6% keeps nearly
/// all inside. Closed still squeezes any cube (4.8 mm against 40), open still clears one.
const GRIPPER_MARGIN: f64 = 0.06;

/// Random stream of the pre-grasp error (the scene uses 0 and 1).
const PREGRASP_STREAM: u64 = 2;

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
    /// Set for joint-space moves: the IK solution for `pose` the joints move to in a line.
    joints: Option<ArmJoints>,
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
    /// Added to the first pre-grasp only (horizontal, world frame); see
    /// [`Expert::with_pregrasp_offset`].
    pregrasp_offset: Vector3<f64>,
}

/// The deliberate pre-grasp error of episode `seed`: uniform over a horizontal disc of radius
/// `radius` m, from its own random stream (so the scene's draws are unchanged).
pub fn pregrasp_offset(seed: u64, radius: f64) -> Vector3<f64> {
    if radius <= 0.0 {
        return Vector3::zeros();
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(PREGRASP_STREAM);
    let r = radius * rng.random_range(0.0..1.0_f64).sqrt();
    let angle = rng.random_range(0.0..2.0 * PI);
    Vector3::new(r * angle.cos(), r * angle.sin(), 0.0)
}

impl Expert {
    pub fn new(task: Task, embodiment: &Embodiment) -> Self {
        let idle = Goal {
            pose: Isometry3::identity(),
            joints: None,
            gripper: 0.0,
        };
        Self {
            task,
            embodiment: embodiment.clone(),
            dt: 1.0 / embodiment.control_hz,
            phase: Phase::Approach,
            phase_ticks: 0,
            plans: None,
            goals: [idle; 2],
            retries: 0,
            pregrasp_offset: Vector3::zeros(),
        }
    }

    /// Aims the first pre-grasp `offset` away from above the cube. The descent then goes to the
    /// cube itself, so the demonstration corrects a misplaced approach the way a policy must
    /// correct its own (DART-style noise: the correction is what the policy learns from).
    /// Retries aim true.
    pub fn with_pregrasp_offset(mut self, offset: Vector3<f64>) -> Self {
        self.pregrasp_offset = offset;
        self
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
        let state = world.native_vector(
            [&plans[0].joints, &plans[1].joints],
            [plans[0].gripper, plans[1].gripper],
        );
        self.embodiment
            .joints
            .iter()
            .zip(state)
            .map(|(j, v)| j.state_to_command(v))
            .collect()
    }

    /// The arm that picks the task's cube from the table.
    fn picker(&self) -> Side {
        self.task.picker()
    }

    /// One tick of motion toward `goal`: a joint-space line, or a Cartesian setpoint step.
    fn track(&self, world: &World, side: Side, plan: ArmPlan, goal: &Goal) -> ArmPlan {
        let arm = world.arm(side);
        let step_limits: [f64; ARM_DOF] =
            std::array::from_fn(|k| VELOCITY_MARGIN * arm.velocity_max()[k] * self.dt);
        let gripper_limit = VELOCITY_MARGIN * arm.gripper_velocity_max() * self.dt;
        let gripper =
            plan.gripper + (goal.gripper - plan.gripper).clamp(-gripper_limit, gripper_limit);
        let joints = match goal.joints {
            Some(target) => {
                // All joints arrive together: scale the step by the joint that needs longest.
                let ticks = (0..ARM_DOF)
                    .map(|k| (target[k] - plan.joints[k]).abs() / step_limits[k])
                    .fold(1.0_f64, f64::max);
                std::array::from_fn(|k| plan.joints[k] + (target[k] - plan.joints[k]) / ticks)
            }
            None => {
                let setpoint = step_toward(
                    &plan.setpoint,
                    &goal.pose,
                    LINEAR_SPEED * self.dt,
                    ANGULAR_SPEED * self.dt,
                );
                let local = arm.base.inverse() * setpoint;
                let opts = IkOptions {
                    max_iterations: 30,
                    ..IkOptions::default()
                };
                let solution = world
                    .model()
                    .solve_ik(&local, &plan.joints, arm.limits(), &opts);
                let mut joints = plan.joints;
                for k in 0..ARM_DOF {
                    joints[k] += (solution.joints[k] - plan.joints[k])
                        .clamp(-step_limits[k], step_limits[k]);
                }
                return ArmPlan {
                    joints,
                    gripper,
                    setpoint,
                };
            }
        };
        let setpoint = arm.base * world.model().forward(&joints).tool;
        ArmPlan {
            joints,
            gripper,
            setpoint,
        }
    }

    /// Whether both arms' commands are at their goals and the measured tools have arrived.
    fn reached(&self, world: &World, plans: &[ArmPlan; 2]) -> bool {
        Side::BOTH.iter().all(|&s| {
            let goal = &self.goals[s.index()];
            let plan = &plans[s.index()];
            let commanded = match goal.joints {
                Some(j) => plan.joints == j,
                None => plan.setpoint == goal.pose,
            };
            let actual = world.tool_pose(s);
            commanded
                && (actual.translation.vector - goal.pose.translation.vector).norm()
                    < POSITION_TOLERANCE
                && actual.rotation.angle_to(&goal.pose.rotation) < ORIENTATION_TOLERANCE
                && plan.gripper == goal.gripper
        })
    }

    fn transition(&mut self, world: &World, plans: &[ArmPlan; 2]) -> Option<Phase> {
        let cube = world.cube(self.task.cube())?;
        let picker = self.picker();
        let reached = self.reached(world, plans);
        match self.phase {
            Phase::Approach if reached => Some(Phase::Descend),
            Phase::Descend if reached => Some(Phase::Close),
            Phase::Close if cube.held_by(picker) && self.phase_ticks >= 5 => Some(Phase::Lift),
            Phase::Close if self.phase_ticks > GRASP_TIMEOUT_TICKS => {
                self.retries += 1;
                Some(Phase::Approach)
            }
            Phase::Lift if !cube.held_by(picker) => {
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
            Phase::LeftClose if cube.held_by(Side::Left) && self.phase_ticks >= 5 => {
                Some(Phase::RightOpen)
            }
            Phase::LeftClose if self.phase_ticks > GRASP_TIMEOUT_TICKS => {
                self.retries += 1;
                Some(Phase::LeftApproach)
            }
            Phase::RightOpen
                if !cube.held_by(Side::Right) && world.arm(Side::Right).gap() > 1.5 * CUBE_SIZE =>
            {
                Some(Phase::RightRetreat)
            }
            Phase::RightRetreat if reached => Some(Phase::Hold),
            _ => None,
        }
    }

    /// Starts a phase: fixes both arms' goals from the world as it is now. Arms a phase does
    /// not move hold their last command.
    fn enter(&mut self, phase: Phase, world: &World, plans: &[ArmPlan; 2]) {
        self.phase = phase;
        self.phase_ticks = 0;
        let Some(target) = world.cube(self.task.cube()) else {
            return;
        };
        let cube = target.pose.translation.vector;
        let open = |s: Side| (1.0 - GRIPPER_MARGIN) * world.arm(s).gripper_max();
        let closed = |s: Side| GRIPPER_MARGIN * world.arm(s).gripper_max();
        // An arm the phase does not move keeps its gripper, brought inside the margin (the arms
        // start fully open).
        let hold = |s: Side| Goal {
            pose: plans[s.index()].setpoint,
            joints: None,
            gripper: plans[s.index()].gripper.clamp(closed(s), open(s)),
        };
        let picker = self.picker();
        let previous = self.goals;
        let mut goals = Side::BOTH.map(hold);
        let (p, l, r) = (picker.index(), Side::Left.index(), Side::Right.index());
        // A Cartesian move from the previous goal's orientation to a new position.
        let linear = |from: &Goal, at: Vector3<f64>, gripper: f64| Goal {
            pose: Isometry3::from_parts(at.into(), from.pose.rotation),
            joints: None,
            gripper,
        };
        match phase {
            Phase::Approach => {
                // The deliberate error applies to the first approach only; retries aim true.
                let error = if self.retries == 0 {
                    self.pregrasp_offset
                } else {
                    Vector3::zeros()
                };
                let pre = cube + Vector3::new(0.0, 0.0, PREGRASP_HEIGHT) + error;
                let candidates: Vec<Candidate> = top_down_grasps(&target.pose)
                    .into_iter()
                    .map(|r| (pre, cube, r))
                    .collect();
                goals[p] = joint_goal(world, picker, &plans[p], &candidates, open(picker));
            }
            Phase::Descend => goals[p] = linear(&previous[p], cube, open(picker)),
            Phase::Close => goals[p].gripper = closed(picker),
            Phase::Lift => {
                let at = previous[p].pose.translation.vector + Vector3::new(0.0, 0.0, LIFT_HEIGHT);
                goals[p] = linear(&previous[p], at, closed(picker));
            }
            Phase::Present => {
                let at = Vector3::from(HANDOVER_POINT);
                let candidates: Vec<Candidate> =
                    presentations().into_iter().map(|r| (at, at, r)).collect();
                goals[r] = joint_goal(
                    world,
                    Side::Right,
                    &plans[r],
                    &candidates,
                    closed(Side::Right),
                );
            }
            Phase::LeftApproach => {
                let gap = HANDOVER_GAP / GRIPPER_MAX_GAP * world.arm(Side::Left).gripper_max();
                let right_tool = world.tool_pose(Side::Right).rotation;
                let candidates: Vec<Candidate> = handover_grasps(&target.pose, &right_tool)
                    .into_iter()
                    .map(|r| (cube - r * Vector3::z() * SIDE_APPROACH, cube, r))
                    .collect();
                goals[l] = joint_goal(world, Side::Left, &plans[l], &candidates, gap);
            }
            Phase::LeftInsert => goals[l] = linear(&previous[l], cube, previous[l].gripper),
            Phase::LeftClose => goals[l].gripper = closed(Side::Left),
            Phase::RightOpen => goals[r].gripper = open(Side::Right),
            Phase::RightRetreat => {
                let at = plans[r].setpoint.translation.vector + Vector3::new(0.0, -0.05, 0.10);
                goals[r] = linear(&hold(Side::Right), at, open(Side::Right));
            }
            Phase::Hold => {}
        }
        self.goals = goals;
    }
}

/// One way to reach a grasp: a pre-pose position, the final position, the tool orientation.
type Candidate = (Vector3<f64>, Vector3<f64>, UnitQuaternion<f64>);

/// A joint-space goal at a candidate's `pre` from which a straight Cartesian move reaches its
/// `at`: over all candidates and several IK seeds, the solution pair (both converged, the one at
/// `pre` seeded from the one at `at` so they lie on one IK branch) whose `pre` configuration is
/// nearest the arm's current command. Falls back to the least-bad solution when none converges,
/// so the arm still moves toward the target.
fn joint_goal(
    world: &World,
    side: Side,
    plan: &ArmPlan,
    candidates: &[Candidate],
    gripper: f64,
) -> Goal {
    let arm = world.arm(side);
    let opts = IkOptions {
        max_iterations: 300,
        ..IkOptions::default()
    };
    let model = world.model();
    let local = |p: &Vector3<f64>, r: &UnitQuaternion<f64>| {
        arm.base.inverse() * Isometry3::from_parts((*p).into(), *r)
    };
    // (both converged, joint distance or miss, joints at `pre`); smaller is better after `true`.
    let mut best: Option<(bool, f64, ArmJoints)> = None;
    for (pre, at, rotation) in candidates {
        let target = local(at, rotation);
        for seed in seeds(arm, &plan.joints, &target) {
            let end = model.solve_ik(&target, &seed, arm.limits(), &opts);
            let start = model.solve_ik(&local(pre, rotation), &end.joints, arm.limits(), &opts);
            let ok = end.converged && start.converged;
            let score = if ok {
                (0..ARM_DOF)
                    .map(|k| (start.joints[k] - plan.joints[k]).powi(2))
                    .sum()
            } else {
                end.position_error
                    + start.position_error
                    + opts.orientation_weight * (end.orientation_error + start.orientation_error)
            };
            let better = match &best {
                None => true,
                Some((b_ok, b_score, _)) => (ok && !b_ok) || (ok == *b_ok && score < *b_score),
            };
            if better {
                best = Some((ok, score, start.joints));
            }
        }
    }
    let joints = best.map_or(plan.joints, |(_, _, j)| j);
    let pose = arm.base * model.forward(&joints).tool;
    Goal {
        pose,
        joints: Some(joints),
        gripper,
    }
}

/// IK starting points: the current command, and "ready" poses facing the target with the
/// wrist bent either way (away from the J5 = 0 singularity).
fn seeds(arm: &Arm, current: &ArmJoints, target: &Isometry3<f64>) -> Vec<ArmJoints> {
    let facing = target.translation.y.atan2(target.translation.x);
    let mut out = vec![*current];
    for j4 in [0.0, 1.0, -1.0] {
        for j5 in [0.8, -0.8] {
            let mut q = [facing, 1.2, -1.0, j4, j5, 0.0];
            for (v, (lo, hi)) in q.iter_mut().zip(arm.limits()) {
                *v = v.clamp(*lo, *hi);
            }
            out.push(q);
        }
    }
    out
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
    (0..4)
        .map(|k| top_down(yaw + k as f64 * FRAC_PI_2))
        .collect()
}

/// Orientations the right arm may hold the cube up in for the handover: fingers roughly along
/// the table's depth (so the cube's faces toward the left arm are free), the tool pointing down
/// and tilted 20 to 70 degrees toward the left arm. Straight down is out of reach that high:
/// J5 bends at most 75 degrees.
fn presentations() -> Vec<UnitQuaternion<f64>> {
    let mut out = Vec::new();
    for yaw in [-0.3, 0.0, 0.3_f64] {
        let f = Vector3::new(yaw.cos(), yaw.sin(), 0.0);
        let toward_left = Vector3::z().cross(&f);
        for tilt in [20.0_f64, 45.0, 70.0] {
            let (s, c) = tilt.to_radians().sin_cos();
            let z = -Vector3::z() * c + toward_left * s;
            for y in [f, -f] {
                out.push(frame(y.cross(&z), y, z));
            }
        }
    }
    out
}

/// Orientations the left gripper may take a cube from the right gripper in: fingers on one of
/// the two face pairs the right fingers leave free, approaching from any direction around that
/// axis that keeps the left palm clear of the right fingers and of the right palm.
fn handover_grasps(
    cube: &Isometry3<f64>,
    right_tool: &UnitQuaternion<f64>,
) -> Vec<UnitQuaternion<f64>> {
    let right_fingers = right_tool * Vector3::y();
    let right_approach = right_tool * Vector3::z();
    let axes = [Vector3::x(), Vector3::y(), Vector3::z()].map(|a| cube.rotation * a);
    let mut out = Vec::new();
    for finger in axes.iter().filter(|a| a.dot(&right_fingers).abs() < 0.5) {
        let (u, v) = (finger.cross(&right_fingers).normalize(), right_fingers);
        for k in 0..12 {
            let angle = k as f64 * PI / 6.0;
            let approach = u * angle.cos() + v * angle.sin();
            if approach.dot(&right_fingers).abs() > 0.5 || approach.dot(&right_approach) > 0.3 {
                continue;
            }
            for y in [*finger, -finger] {
                out.push(frame(y.cross(&approach), y, approach));
            }
        }
    }
    out
}

fn frame(x: Vector3<f64>, y: Vector3<f64>, z: Vector3<f64>) -> UnitQuaternion<f64> {
    let m = Matrix3::from_columns(&[x, y, z]);
    UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(m))
}

/// Moves `from` toward `to` by at most `max_linear` metres and `max_angular` radians.
fn step_toward(
    from: &Isometry3<f64>,
    to: &Isometry3<f64>,
    max_linear: f64,
    max_angular: f64,
) -> Isometry3<f64> {
    let d = to.translation.vector - from.translation.vector;
    let dist = d.norm();
    let translation = if dist <= max_linear {
        to.translation.vector
    } else {
        from.translation.vector + d * (max_linear / dist)
    };
    let angle = from.rotation.angle_to(&to.rotation);
    let rotation = if angle <= max_angular {
        to.rotation
    } else {
        from.rotation
            .try_slerp(&to.rotation, max_angular / angle, 1e-9)
            .unwrap_or(to.rotation)
    };
    Isometry3::from_parts(translation.into(), rotation)
}
