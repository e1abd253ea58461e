//! Forward kinematics, Jacobian and damped-least-squares inverse kinematics of one 6-DoF arm.
//!
//! The geometry is AgileX Piper's published modified-DH table (as in `piper_sdk`), so the
//! simulated joints mean what the real ones mean: at all-zero the arm is folded in its rest pose,
//! J2 lifts the upper arm forward, negative J3 unfolds the elbow. Joint *limits* are not here:
//! they come from the embodiment file and are passed in by the caller.

use nalgebra::{Isometry3, Matrix6, Translation3, UnitQuaternion, Vector3, Vector6};

/// Number of revolute joints of one arm.
pub const ARM_DOF: usize = 6;

/// Joint angles of one arm, radians.
pub type ArmJoints = [f64; ARM_DOF];

/// One row of a modified (Craig) DH table:
/// `T = RotX(alpha) * TransX(a) * RotZ(theta + theta_offset) * TransZ(d)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DhLink {
    pub a: f64,
    pub alpha: f64,
    pub d: f64,
    pub theta_offset: f64,
}

impl DhLink {
    fn transform(&self, theta: f64) -> Isometry3<f64> {
        let rot_x = Isometry3::from_parts(
            Translation3::identity(),
            UnitQuaternion::from_axis_angle(&Vector3::x_axis(), self.alpha),
        );
        let trans_x = Isometry3::translation(self.a, 0.0, 0.0);
        let rot_z = Isometry3::from_parts(
            Translation3::identity(),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), theta + self.theta_offset),
        );
        let trans_z = Isometry3::translation(0.0, 0.0, self.d);
        rot_x * trans_x * rot_z * trans_z
    }
}

/// The kinematic model of one arm: six DH links and the offset from the flange to the grasp
/// point (the centre between the finger pads), along the flange's z axis.
#[derive(Debug, Clone, PartialEq)]
pub struct ArmModel {
    pub links: [DhLink; ARM_DOF],
    pub tool_offset: f64,
}

/// Frames of one arm in its base frame, for a given joint vector.
#[derive(Debug, Clone, PartialEq)]
pub struct ArmFrames {
    /// Frame `i` is the frame joint `i` rotates about (its z axis is the joint axis).
    pub joints: [Isometry3<f64>; ARM_DOF],
    /// The grasp point: z is the approach direction, y the axis the fingers open along.
    pub tool: Isometry3<f64>,
}

/// Options for [`ArmModel::solve_ik`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IkOptions {
    /// Damping of the least-squares step; larger is steadier near singularities, slower elsewhere.
    pub damping: f64,
    pub max_iterations: usize,
    /// Largest change of any joint in one iteration, radians.
    pub max_step: f64,
    /// How many metres one radian of orientation error counts as.
    pub orientation_weight: f64,
    /// Converged when the position error (m) and weighted orientation error fall below this.
    pub tolerance: f64,
}

impl Default for IkOptions {
    fn default() -> Self {
        Self {
            damping: 0.03,
            max_iterations: 100,
            max_step: 0.2,
            orientation_weight: 0.2,
            tolerance: 1e-4,
        }
    }
}

/// Result of an IK solve: the best joints found (always within the limits) and how far the tool
/// ends from the target.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IkSolution {
    pub joints: ArmJoints,
    pub position_error: f64,
    pub orientation_error: f64,
    pub converged: bool,
}

impl ArmModel {
    /// AgileX Piper (firmware >= S-V1.6-3 DH table) with a parallel gripper whose grasp point
    /// sits 12 cm beyond the flange.
    pub fn piper() -> Self {
        use std::f64::consts::FRAC_PI_2;
        let link = |a: f64, alpha: f64, d: f64, theta_offset: f64| DhLink {
            a,
            alpha,
            d,
            theta_offset,
        };
        Self {
            links: [
                link(0.0, 0.0, 0.123, 0.0),
                link(0.0, -FRAC_PI_2, 0.0, -172.22_f64.to_radians()),
                link(0.285_03, 0.0, 0.0, -102.78_f64.to_radians()),
                link(-0.021_98, FRAC_PI_2, 0.250_75, 0.0),
                link(0.0, -FRAC_PI_2, 0.0, 0.0),
                link(0.0, FRAC_PI_2, 0.091, 0.0),
            ],
            tool_offset: 0.12,
        }
    }

    /// All joint frames and the tool frame, in the arm's base frame.
    pub fn forward(&self, q: &ArmJoints) -> ArmFrames {
        let mut joints = [Isometry3::identity(); ARM_DOF];
        let mut t = Isometry3::identity();
        for (i, link) in self.links.iter().enumerate() {
            t *= link.transform(q[i]);
            joints[i] = t;
        }
        let tool = t * Isometry3::translation(0.0, 0.0, self.tool_offset);
        ArmFrames { joints, tool }
    }

    /// Geometric Jacobian of the tool frame in the base frame: rows are (linear; angular)
    /// velocity, columns are joints.
    pub fn jacobian(&self, frames: &ArmFrames) -> Matrix6<f64> {
        let p_tool = frames.tool.translation.vector;
        let mut j = Matrix6::zeros();
        for (i, frame) in frames.joints.iter().enumerate() {
            let axis = frame.rotation * Vector3::z();
            let linear = axis.cross(&(p_tool - frame.translation.vector));
            j.fixed_view_mut::<3, 1>(0, i).copy_from(&linear);
            j.fixed_view_mut::<3, 1>(3, i).copy_from(&axis);
        }
        j
    }

    /// Damped least squares from `seed` toward `target` (tool pose in the base frame), every
    /// iterate clamped to `limits`. Returns the best iterate even when it does not converge, so
    /// a caller tracking a moving target always gets the nearest reachable pose.
    pub fn solve_ik(
        &self,
        target: &Isometry3<f64>,
        seed: &ArmJoints,
        limits: &[(f64, f64); ARM_DOF],
        opts: &IkOptions,
    ) -> IkSolution {
        let clamp = |q: &mut ArmJoints| {
            for (v, (lo, hi)) in q.iter_mut().zip(limits) {
                *v = v.clamp(*lo, *hi);
            }
        };
        let mut q = *seed;
        clamp(&mut q);
        let mut best = self.evaluate(target, &q, opts);
        let damping2 = opts.damping * opts.damping;
        for _ in 0..opts.max_iterations {
            if best.converged {
                break;
            }
            let frames = self.forward(&q);
            let e = pose_error(target, &frames.tool, opts.orientation_weight);
            let mut jac = self.jacobian(&frames);
            for r in 3..6 {
                for c in 0..ARM_DOF {
                    jac[(r, c)] *= opts.orientation_weight;
                }
            }
            let jjt = jac * jac.transpose() + Matrix6::identity() * damping2;
            let Some(y) = jjt.cholesky().map(|ch| ch.solve(&e)) else {
                break;
            };
            let mut dq = jac.transpose() * y;
            let largest = dq.amax();
            if largest > opts.max_step {
                dq *= opts.max_step / largest;
            }
            for (v, d) in q.iter_mut().zip(dq.iter()) {
                *v += d;
            }
            clamp(&mut q);
            let candidate = self.evaluate(target, &q, opts);
            if candidate.position_error + opts.orientation_weight * candidate.orientation_error
                < best.position_error + opts.orientation_weight * best.orientation_error
            {
                best = candidate;
            }
        }
        best
    }

    fn evaluate(&self, target: &Isometry3<f64>, q: &ArmJoints, opts: &IkOptions) -> IkSolution {
        let tool = self.forward(q).tool;
        let position_error = (target.translation.vector - tool.translation.vector).norm();
        let orientation_error = (target.rotation * tool.rotation.inverse()).angle();
        IkSolution {
            joints: *q,
            position_error,
            orientation_error,
            converged: position_error < opts.tolerance
                && opts.orientation_weight * orientation_error < opts.tolerance,
        }
    }
}

/// (position error; weighted rotation vector) taking `current` to `target`, both in one frame.
fn pose_error(target: &Isometry3<f64>, current: &Isometry3<f64>, weight: f64) -> Vector6<f64> {
    let dp = target.translation.vector - current.translation.vector;
    let dr = (target.rotation * current.rotation.inverse()).scaled_axis() * weight;
    Vector6::new(dp.x, dp.y, dp.z, dr.x, dr.y, dr.z)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn limits() -> [(f64, f64); ARM_DOF] {
        [
            (-2.68, 2.68),
            (0.0, 2.88),
            (-3.05, 0.0),
            (-1.85, 1.85),
            (-1.31, 1.31),
            (-1.75, 1.75),
        ]
    }

    #[test]
    fn rest_pose_matches_piper_sdk() {
        // piper_sdk reports the flange at (56.128, 0, 213.266) mm, pitch 85 deg, at all-zero.
        let m = ArmModel::piper();
        let f = m.forward(&[0.0; 6]);
        let flange = f.joints[5].translation.vector;
        assert!(
            (flange - Vector3::new(0.056_128, 0.0, 0.213_266)).norm() < 1e-3,
            "{flange}"
        );
        let approach = f.joints[5].rotation * Vector3::z();
        assert!(
            (approach.z.asin().to_degrees() - 5.0).abs() < 0.5,
            "{approach}"
        );
    }

    #[test]
    fn jacobian_matches_finite_differences() {
        let m = ArmModel::piper();
        let q = [0.3, 1.2, -0.8, 0.4, 0.5, -0.2];
        let f = m.forward(&q);
        let j = m.jacobian(&f);
        let h = 1e-6;
        for c in 0..6 {
            let mut qp = q;
            qp[c] += h;
            let fp = m.forward(&qp);
            let dp = (fp.tool.translation.vector - f.tool.translation.vector) / h;
            let dr = (fp.tool.rotation * f.tool.rotation.inverse()).scaled_axis() / h;
            for r in 0..3 {
                assert!((j[(r, c)] - dp[r]).abs() < 1e-4, "linear {r},{c}");
                assert!((j[(r + 3, c)] - dr[r]).abs() < 1e-4, "angular {r},{c}");
            }
        }
    }

    #[test]
    fn ik_reaches_a_top_down_grasp_within_limits() {
        let m = ArmModel::piper();
        let down = UnitQuaternion::face_towards(&-Vector3::z(), &Vector3::x());
        let target = Isometry3::from_parts(Translation3::new(0.3, -0.1, 0.03), down);
        let seed = [0.0, 1.0, -1.0, 0.0, 0.5, 0.0];
        let sol = m.solve_ik(&target, &seed, &limits(), &IkOptions::default());
        assert!(sol.converged, "{sol:?}");
        for (v, (lo, hi)) in sol.joints.iter().zip(limits()) {
            assert!(*v >= lo && *v <= hi);
        }
        let reached = m.forward(&sol.joints).tool;
        assert!((reached.translation.vector - target.translation.vector).norm() < 1e-3);
    }

    #[test]
    fn ik_out_of_reach_returns_nearest_without_converging() {
        let m = ArmModel::piper();
        let target = Isometry3::translation(2.0, 0.0, 0.2);
        let sol = m.solve_ik(
            &target,
            &[0.0, 1.0, -1.0, 0.0, 0.5, 0.0],
            &limits(),
            &IkOptions::default(),
        );
        assert!(!sol.converged);
        assert!(
            sol.position_error > 1.0 && sol.position_error < 1.6,
            "{sol:?}"
        );
    }
}
