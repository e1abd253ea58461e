//! The safety filter: the last step before the joints, run on every control tick.
//!
//! Limits come from the embodiment file (state units there, converted to command units here),
//! optionally tightened (never loosened) by the agent config's `[safety]` section. The filter
//! guarantees, for any target and measurement including NaN, infinities and huge values:
//!
//! - every output is finite and inside the joint's command-unit position range (for grippers,
//!   the gripper range);
//! - no output differs from the previous command by more than `velocity_max * dt` (`dt` is the
//!   nominal control period; an overrunning loop is never allowed a bigger step);
//! - while the e-stop is latched the target is the measured position, whatever the caller
//!   asked, until [`SafetyFilter::reset_estop`]; the range and velocity clamps still apply, so
//!   stopping never jumps;
//! - no value is ever replaced by home: a non-finite target holds the previous command, and
//!   without a finite previous command the filter refuses to produce one.
//!
//! Chunks are checked when they are accepted ([`SafetyFilter::check_chunk`]): a chunk with a
//! non-finite value or the wrong shape is rejected whole, so none of its actions ever reach the
//! filter's per-tick path.

use schemas::embodiment::{Embodiment, JointKind};
use schemas::messages::ActionChunk;
use serde::Deserialize;

/// `[safety]` in the agent config: limits tighter than the embodiment's.
#[derive(Debug, Clone, Default, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SafetyOverrides {
    /// Scales every joint's velocity limit; in (0, 1].
    pub velocity_scale: Option<f32>,
    /// Per-joint limits, in the embodiment file's state units.
    #[serde(default)]
    pub joints: Vec<JointOverride>,
}

/// One `[[safety.joints]]` entry.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JointOverride {
    /// Native joint name from the embodiment.
    pub name: String,
    /// `[min, max]` in state units, inside the embodiment's range.
    pub position: Option<[f32; 2]>,
    /// State units per second, at most the embodiment's.
    pub velocity_max: Option<f32>,
}

/// A `[safety]` section that is malformed or would loosen the embodiment's limits.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("field `{field}`: {message}")]
pub struct SafetyConfigError {
    /// Dotted path of the offending field, e.g. `safety.joints[1].velocity_max`.
    pub field: String,
    pub message: String,
}

/// One joint's limits in command units.
#[derive(Debug, Clone, PartialEq)]
pub struct JointLimit {
    pub name: String,
    pub kind: JointKind,
    pub min: f32,
    pub max: f32,
    /// Command units per second.
    pub velocity_max: f32,
    /// Home position in command units; the reference when there is no usable previous command.
    pub home: f32,
}

/// What the filter changed, for counters and events.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum InterventionKind {
    /// The target was NaN or infinite (or missing): the joint holds.
    NonFinite,
    /// Clamped to the joint's position range.
    PositionLimit,
    /// Clamped to the gripper's range.
    GripperRange,
    /// Clamped to `velocity_max * dt` from the previous command.
    VelocityLimit,
}

impl InterventionKind {
    /// Every kind, in the order reports list them.
    pub const ALL: [InterventionKind; 4] = [
        InterventionKind::GripperRange,
        InterventionKind::VelocityLimit,
        InterventionKind::PositionLimit,
        InterventionKind::NonFinite,
    ];

    /// Stable code for counters and `Event::reason`.
    pub fn reason(self) -> &'static str {
        match self {
            InterventionKind::NonFinite => "non_finite",
            InterventionKind::PositionLimit => "position_limit",
            InterventionKind::GripperRange => "gripper_range",
            InterventionKind::VelocityLimit => "velocity_limit",
        }
    }

    /// Its counter, `safety.<reason>`.
    pub fn counter(self) -> &'static str {
        match self {
            InterventionKind::NonFinite => "safety.non_finite",
            InterventionKind::PositionLimit => "safety.position_limit",
            InterventionKind::GripperRange => "safety.gripper_range",
            InterventionKind::VelocityLimit => "safety.velocity_limit",
        }
    }
}

/// One change the filter made to one joint this tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Intervention {
    pub joint: usize,
    pub kind: InterventionKind,
    pub requested: f32,
    pub applied: f32,
}

/// Why a chunk is refused at acceptance time.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ChunkCheckError {
    #[error("chunk has {got} dims; the embodiment has {expected} joints")]
    WrongDims { expected: usize, got: usize },
    #[error("chunk declares {steps}x{dims} but carries {values} values")]
    WrongLength {
        steps: usize,
        dims: usize,
        values: usize,
    },
    #[error("chunk value {index} (step {step}, joint {joint}) is not finite: {value}")]
    NonFinite {
        index: usize,
        step: usize,
        joint: String,
        value: f32,
    },
}

impl ChunkCheckError {
    /// Stable code for counters.
    pub fn reason(&self) -> &'static str {
        match self {
            ChunkCheckError::WrongDims { .. } => "wrong_dims",
            ChunkCheckError::WrongLength { .. } => "wrong_length",
            ChunkCheckError::NonFinite { .. } => "non_finite",
        }
    }
}

/// The per-tick filter with its e-stop latch.
#[derive(Debug, Clone)]
pub struct SafetyFilter {
    limits: Vec<JointLimit>,
    /// `velocity_max * dt` per joint, command units.
    max_step: Vec<f32>,
    dt_s: f32,
    estop: Option<String>,
}

impl SafetyFilter {
    /// Limits from the embodiment, tightened by `overrides`, for a loop running at `rate_hz`.
    pub fn new(
        embodiment: &Embodiment,
        overrides: &SafetyOverrides,
        rate_hz: f64,
    ) -> Result<Self, SafetyConfigError> {
        let err = |field: String, message: String| SafetyConfigError { field, message };
        if !(rate_hz.is_finite() && rate_hz > 0.0) {
            return Err(err(
                "control.rate_hz".into(),
                format!("{rate_hz} is not a positive rate"),
            ));
        }
        let scale = overrides.velocity_scale.unwrap_or(1.0);
        if !(scale.is_finite() && scale > 0.0 && scale <= 1.0) {
            return Err(err(
                "safety.velocity_scale".into(),
                format!(
                    "{scale} must be in (0, 1]: overrides may only tighten the embodiment's limits"
                ),
            ));
        }
        // Work in state units (as the file and the overrides are written), convert at the end.
        let mut state_limits: Vec<(f32, f32, f32)> = embodiment
            .joints
            .iter()
            .map(|j| (j.position_min, j.position_max, j.velocity_max * scale))
            .collect();
        for (i, o) in overrides.joints.iter().enumerate() {
            let at = |name: &str| format!("safety.joints[{i}].{name}");
            let Some(index) = embodiment.joints.iter().position(|j| j.name == o.name) else {
                return Err(err(
                    at("name"),
                    format!(
                        "no joint {:?} in embodiment {}; joints: {}",
                        o.name,
                        embodiment.name,
                        embodiment.joint_names().join(", ")
                    ),
                ));
            };
            if overrides.joints[..i].iter().any(|p| p.name == o.name) {
                return Err(err(
                    at("name"),
                    format!("joint {:?} is listed twice", o.name),
                ));
            }
            let joint = &embodiment.joints[index];
            if let Some([lo, hi]) = o.position {
                if !(lo.is_finite() && hi.is_finite() && lo < hi) {
                    return Err(err(
                        at("position"),
                        format!("[{lo}, {hi}] is not a finite range with min < max"),
                    ));
                }
                if lo < joint.position_min || hi > joint.position_max {
                    return Err(err(
                        at("position"),
                        format!(
                            "[{lo}, {hi}] loosens the embodiment's range [{}, {}] for {}; overrides may only tighten it",
                            joint.position_min, joint.position_max, joint.name
                        ),
                    ));
                }
                state_limits[index].0 = lo;
                state_limits[index].1 = hi;
            }
            if let Some(v) = o.velocity_max {
                if !(v.is_finite() && v > 0.0) {
                    return Err(err(at("velocity_max"), format!("{v} must be positive")));
                }
                if v > joint.velocity_max {
                    return Err(err(
                        at("velocity_max"),
                        format!(
                            "{v} loosens the embodiment's {} for {}; overrides may only tighten it",
                            joint.velocity_max, joint.name
                        ),
                    ));
                }
                state_limits[index].2 = state_limits[index].2.min(v);
            }
        }
        let dt_s = (1.0 / rate_hz) as f32;
        let limits: Vec<JointLimit> = embodiment
            .joints
            .iter()
            .zip(&state_limits)
            .map(|(j, &(lo, hi, v))| {
                let (min, max) = (j.state_to_command(lo), j.state_to_command(hi));
                JointLimit {
                    name: j.name.clone(),
                    kind: j.kind,
                    min,
                    max,
                    velocity_max: j.state_to_command(v),
                    home: j.state_to_command(j.home).clamp(min, max),
                }
            })
            .collect();
        let max_step = limits.iter().map(|l| l.velocity_max * dt_s).collect();
        Ok(SafetyFilter {
            limits,
            max_step,
            dt_s,
            estop: None,
        })
    }

    /// The limits in force, command units.
    pub fn limits(&self) -> &[JointLimit] {
        &self.limits
    }

    /// Largest change of joint `i` per tick, command units.
    pub fn max_step(&self, i: usize) -> f32 {
        self.max_step.get(i).copied().unwrap_or(0.0)
    }

    /// The nominal period the per-tick steps are computed for.
    pub fn dt_s(&self) -> f32 {
        self.dt_s
    }

    /// Number of joints.
    pub fn dims(&self) -> usize {
        self.limits.len()
    }

    /// Home pose in command units.
    pub fn home(&self) -> Vec<f32> {
        self.homes().collect()
    }

    /// Each joint's home, command units, without collecting them.
    pub fn homes(&self) -> impl Iterator<Item = f32> + '_ {
        self.limits.iter().map(|l| l.home)
    }

    /// Rejects a chunk with the wrong shape or any non-finite value, before it is queued.
    pub fn check_chunk(&self, chunk: &ActionChunk) -> Result<(), ChunkCheckError> {
        let dims = chunk.dims as usize;
        if dims != self.dims() {
            return Err(ChunkCheckError::WrongDims {
                expected: self.dims(),
                got: dims,
            });
        }
        let steps = chunk.steps as usize;
        if steps.checked_mul(dims) != Some(chunk.values.len()) || steps == 0 {
            return Err(ChunkCheckError::WrongLength {
                steps,
                dims,
                values: chunk.values.len(),
            });
        }
        match chunk.values.iter().position(|v| !v.is_finite()) {
            Some(index) => Err(ChunkCheckError::NonFinite {
                index,
                step: index / dims,
                joint: self.limits[index % dims].name.clone(),
                value: chunk.values[index],
            }),
            None => Ok(()),
        }
    }

    /// Latches the e-stop; only [`Self::reset_estop`] clears it.
    pub fn latch_estop(&mut self, reason: impl Into<String>) {
        if self.estop.is_none() {
            self.estop = Some(reason.into());
        }
    }

    /// Clears the e-stop latch (an operator's explicit reset).
    pub fn reset_estop(&mut self) {
        self.estop = None;
    }

    /// Why the e-stop is latched, if it is.
    pub fn estop_reason(&self) -> Option<&str> {
        self.estop.as_deref()
    }

    /// Whether the e-stop is latched.
    pub fn estop_latched(&self) -> bool {
        self.estop.is_some()
    }

    /// `pose` made safe to command as a hold: each joint clamped into its range; `None` when
    /// a value is missing or not finite (there is no pose to hold, and home is not one).
    pub fn clamp_pose(&self, pose: &[f32]) -> Option<Vec<f32>> {
        if pose.len() != self.dims() || pose.iter().any(|v| !v.is_finite()) {
            return None;
        }
        Some(
            self.limits
                .iter()
                .zip(pose)
                .map(|(l, &v)| v.clamp(l.min, l.max))
                .collect(),
        )
    }

    /// Filters one tick's target into `out`, appending what it changed to `interventions`.
    ///
    /// `previous` is the command sent last tick, the reference of the velocity clamp, and
    /// `measured` the joints' position in command units. While the e-stop is latched the
    /// target is `measured` whatever `target` says, through the same clamps: the arm stops
    /// where it is, never faster than its velocity limit. Missing target entries count as
    /// non-finite and hold. Returns whether the e-stop is latched, or [`NoReference`] when
    /// `previous` has a missing or non-finite entry: with no last command there is nothing to
    /// limit a step against, and the caller must not command.
    pub fn apply(
        &self,
        target: &[f32],
        previous: &[f32],
        measured: &[f32],
        out: &mut Vec<f32>,
        interventions: &mut Vec<Intervention>,
    ) -> Result<bool, NoReference> {
        out.clear();
        if let Some(joint) =
            (0..self.dims()).find(|&i| !previous.get(i).is_some_and(|p| p.is_finite()))
        {
            return Err(NoReference { joint });
        }
        let latched = self.estop.is_some();
        let target = if latched { measured } else { target };
        for (i, (l, &p)) in self.limits.iter().zip(previous).enumerate() {
            let prev = p.clamp(l.min, l.max);
            let requested = target.get(i).copied().unwrap_or(f32::NAN);
            let mut note = |kind, applied| {
                interventions.push(Intervention {
                    joint: i,
                    kind,
                    requested,
                    applied,
                })
            };
            if !requested.is_finite() {
                note(InterventionKind::NonFinite, prev);
                out.push(prev);
                continue;
            }
            let mut v = requested;
            if v < l.min || v > l.max {
                v = v.clamp(l.min, l.max);
                let kind = match l.kind {
                    JointKind::Gripper => InterventionKind::GripperRange,
                    JointKind::Revolute => InterventionKind::PositionLimit,
                };
                note(kind, v);
            }
            let step = self.max_step[i];
            let (lo, hi) = (prev - step, prev + step);
            if v < lo || v > hi {
                // prev is inside the range, so clamping into [prev-step, prev+step] ∩ range
                // keeps both guarantees.
                v = v.clamp(lo.max(l.min), hi.min(l.max));
                note(InterventionKind::VelocityLimit, v);
            }
            out.push(v);
        }
        Ok(latched)
    }
}

/// The filter was given no usable previous command for a joint.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("no finite previous command for joint {joint}: nothing to limit the step against")]
pub struct NoReference {
    pub joint: usize,
}

#[cfg(test)]
mod tests {
    use super::*;

    fn aloha() -> Embodiment {
        Embodiment::builtin("agilex_aloha").unwrap()
    }

    #[test]
    fn overrides_may_only_tighten() {
        let e = aloha();
        let ok = SafetyOverrides {
            velocity_scale: Some(0.5),
            joints: vec![JointOverride {
                name: "left_joint1".into(),
                position: Some([-1.0, 1.0]),
                velocity_max: Some(0.5),
            }],
        };
        let f = SafetyFilter::new(&e, &ok, 25.0).unwrap();
        assert_eq!((f.limits()[0].min, f.limits()[0].max), (-1.0, 1.0));
        assert!((f.max_step(0) - 0.5 / 25.0).abs() < 1e-6);
        assert!((f.max_step(1) - 0.75 / 25.0).abs() < 1e-6);
        let cases = [
            (
                SafetyOverrides {
                    velocity_scale: Some(1.5),
                    joints: vec![],
                },
                "safety.velocity_scale",
            ),
            (
                SafetyOverrides {
                    velocity_scale: None,
                    joints: vec![JointOverride {
                        name: "left_joint1".into(),
                        position: Some([-3.0, 1.0]),
                        velocity_max: None,
                    }],
                },
                "safety.joints[0].position",
            ),
            (
                SafetyOverrides {
                    velocity_scale: None,
                    joints: vec![
                        JointOverride {
                            name: "left_joint2".into(),
                            position: None,
                            velocity_max: Some(1.0),
                        },
                        JointOverride {
                            name: "right_gripper".into(),
                            position: None,
                            velocity_max: Some(100.0),
                        },
                    ],
                },
                "safety.joints[1].velocity_max",
            ),
            (
                SafetyOverrides {
                    velocity_scale: None,
                    joints: vec![JointOverride {
                        name: "elbow".into(),
                        position: None,
                        velocity_max: None,
                    }],
                },
                "safety.joints[0].name",
            ),
        ];
        for (o, field) in cases {
            let e = SafetyFilter::new(&e, &o, 25.0).unwrap_err();
            assert_eq!(e.field, field, "{e}");
        }
    }

    #[test]
    fn gripper_limits_are_in_command_units() {
        let f = SafetyFilter::new(&aloha(), &SafetyOverrides::default(), 25.0).unwrap();
        let g = &f.limits()[13];
        assert_eq!(g.kind, JointKind::Gripper);
        assert!((g.max - 13.9231).abs() < 1e-4, "{}", g.max);
        // 9.5776 state units/s is two full strokes a second: 2 * 13.9231 command units/s.
        assert!((g.velocity_max - 2.0 * 13.9231).abs() < 1e-3);
    }

    #[test]
    fn estop_holds_measured_until_reset() {
        let mut f = SafetyFilter::new(&aloha(), &SafetyOverrides::default(), 25.0).unwrap();
        let home = f.home();
        let mut measured = home.clone();
        measured[0] = 0.3;
        let target = vec![1.0; 14];
        let (mut out, mut iv) = (Vec::new(), Vec::new());
        f.latch_estop("operator");
        // Toward the measured pose at the velocity limit, then exactly on it.
        assert_eq!(
            f.apply(&target, &home, &measured, &mut out, &mut iv),
            Ok(true)
        );
        assert!((out[0] - f.max_step(0)).abs() < 1e-6);
        let mut previous = out.clone();
        for _ in 0..20 {
            f.apply(&target, &previous, &measured, &mut out, &mut iv)
                .unwrap();
            previous.clone_from(&out);
        }
        assert_eq!(out, measured);
        f.latch_estop("second");
        assert_eq!(f.estop_reason(), Some("operator"));
        f.reset_estop();
        assert_eq!(
            f.apply(&target, &measured, &measured, &mut out, &mut iv),
            Ok(false)
        );
        assert!((out[0] - 0.3 - f.max_step(0)).abs() < 1e-6);
        let mut nan = measured.clone();
        nan[3] = f32::NAN;
        assert_eq!(
            f.apply(&target, &nan, &measured, &mut out, &mut iv),
            Err(NoReference { joint: 3 })
        );
    }
}
