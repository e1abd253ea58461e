//! Safety-filter properties: whatever the target (NaN, infinities, huge values, wrong length),
//! no command leaves the position limits or moves faster than the velocity limit allows.

mod common;

use common::aloha;
use proptest::prelude::*;
use robot_agent::safety::{InterventionKind, JointOverride, SafetyFilter, SafetyOverrides};
use schemas::messages::ActionChunk;

/// Any f32 a buggy policy, a bit flip or a bad decoder could produce.
fn wild() -> impl Strategy<Value = f32> {
    prop_oneof![
        4 => -20.0f32..20.0,
        1 => Just(f32::NAN),
        1 => Just(f32::INFINITY),
        1 => Just(f32::NEG_INFINITY),
        1 => Just(f32::MAX),
        1 => Just(f32::MIN),
        1 => Just(-0.0f32),
        1 => any::<f32>(),
    ]
}

fn filter(rate_hz: f64, overrides: &SafetyOverrides) -> SafetyFilter {
    SafetyFilter::new(&aloha(), overrides, rate_hz).unwrap()
}

/// A previous command inside the limits: a fraction of the way across each joint's range.
fn previous_in_limits(f: &SafetyFilter, fractions: &[f32]) -> Vec<f32> {
    f.limits()
        .iter()
        .zip(fractions)
        .map(|(l, &t)| (l.min + t * (l.max - l.min)).clamp(l.min, l.max))
        .collect()
}

fn check(f: &SafetyFilter, previous: &[f32], out: &[f32]) -> Result<(), TestCaseError> {
    prop_assert_eq!(out.len(), f.dims());
    for (i, ((l, &o), &p)) in f.limits().iter().zip(out).zip(previous).enumerate() {
        prop_assert!(o.is_finite(), "joint {i}: {o}");
        prop_assert!(
            o >= l.min && o <= l.max,
            "joint {i}: {o} outside [{}, {}]",
            l.min,
            l.max
        );
        let step = (o - p).abs();
        prop_assert!(
            step <= f.max_step(i) * (1.0 + 1e-5) + 1e-6,
            "joint {i}: moved {step} > {}",
            f.max_step(i)
        );
    }
    Ok(())
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(2000))]

    #[test]
    fn one_tick_never_leaves_the_limits(
        target in proptest::collection::vec(wild(), 0..20),
        fractions in proptest::collection::vec(0.0f32..=1.0, 14),
        measured in proptest::collection::vec(wild(), 14),
        rate in prop_oneof![Just(25.0f64), Just(50.0), Just(200.0)],
    ) {
        let f = filter(rate, &SafetyOverrides::default());
        let previous = previous_in_limits(&f, &fractions);
        let (mut out, mut iv) = (Vec::new(), Vec::new());
        let latched = f.apply(&target, &previous, &measured, &mut out, &mut iv);
        prop_assert!(!latched);
        check(&f, &previous, &out)?;
        // Every joint whose target was unusable holds, and says so.
        for i in 0..14 {
            let t = target.get(i).copied().unwrap_or(f32::NAN);
            if !t.is_finite() {
                prop_assert_eq!(out[i], previous[i]);
                prop_assert!(iv.iter().any(|v| v.joint == i && v.kind == InterventionKind::NonFinite));
            } else if out[i] != t {
                prop_assert!(iv.iter().any(|v| v.joint == i), "joint {i} changed without an intervention");
            }
        }
    }

    #[test]
    fn a_long_run_of_wild_targets_stays_inside(
        targets in proptest::collection::vec(proptest::collection::vec(wild(), 14), 1..60),
    ) {
        let f = filter(25.0, &SafetyOverrides::default());
        let mut previous = f.home();
        let (mut out, mut iv) = (Vec::new(), Vec::new());
        for t in &targets {
            f.apply(t, &previous, &previous, &mut out, &mut iv);
            check(&f, &previous, &out)?;
            previous.clone_from(&out);
        }
    }

    #[test]
    fn tightened_limits_hold_too(
        target in proptest::collection::vec(wild(), 14),
        scale in 0.05f32..=1.0,
        shrink in 0.0f32..0.45,
    ) {
        let e = aloha();
        let j = &e.joints[0];
        let width = j.position_max - j.position_min;
        let overrides = SafetyOverrides {
            velocity_scale: Some(scale),
            joints: vec![JointOverride {
                name: j.name.clone(),
                position: Some([j.position_min + shrink * width, j.position_max - shrink * width]),
                velocity_max: Some(j.velocity_max * 0.5),
            }],
        };
        let f = SafetyFilter::new(&e, &overrides, 25.0).unwrap();
        prop_assert!(f.limits()[0].max - f.limits()[0].min <= width * (1.0 - 2.0 * shrink) + 1e-4);
        prop_assert!(f.max_step(0) <= j.velocity_max * 0.5 / 25.0 + 1e-7);
        let previous = f.home();
        let (mut out, mut iv) = (Vec::new(), Vec::new());
        f.apply(&target, &previous, &previous, &mut out, &mut iv);
        check(&f, &previous, &out)?;
    }

    #[test]
    fn a_latched_estop_holds_the_measured_pose_inside_the_limits(
        target in proptest::collection::vec(wild(), 14),
        measured in proptest::collection::vec(wild(), 0..20),
    ) {
        let mut f = filter(25.0, &SafetyOverrides::default());
        f.latch_estop("test");
        let previous = f.home();
        let (mut out, mut iv) = (Vec::new(), Vec::new());
        prop_assert!(f.apply(&target, &previous, &measured, &mut out, &mut iv));
        for (i, (l, &o)) in f.limits().iter().zip(&out).enumerate() {
            prop_assert!(o.is_finite() && o >= l.min && o <= l.max);
            if let Some(&m) = measured.get(i) {
                if m.is_finite() && m >= l.min && m <= l.max {
                    prop_assert_eq!(o, m, "a reachable measured pose is held exactly");
                }
            }
        }
    }

    #[test]
    fn chunks_with_any_non_finite_value_are_rejected(
        mut values in proptest::collection::vec(-3.0f32..3.0, 14 * 8),
        index in 0usize..(14 * 8),
        bad in prop_oneof![Just(f32::NAN), Just(f32::INFINITY), Just(f32::NEG_INFINITY)],
    ) {
        let f = filter(25.0, &SafetyOverrides::default());
        let good = ActionChunk { steps: 8, dims: 14, values: values.clone(), control_hz: 25.0, ..Default::default() };
        prop_assert!(f.check_chunk(&good).is_ok());
        values[index] = bad;
        let chunk = ActionChunk { values, ..good };
        let err = f.check_chunk(&chunk).unwrap_err();
        prop_assert_eq!(err.reason(), "non_finite");
    }
}

#[test]
fn wrong_shapes_are_rejected() {
    let f = filter(25.0, &SafetyOverrides::default());
    let c = ActionChunk {
        steps: 2,
        dims: 7,
        values: vec![0.0; 14],
        control_hz: 25.0,
        ..Default::default()
    };
    assert_eq!(f.check_chunk(&c).unwrap_err().reason(), "wrong_dims");
    let c = ActionChunk {
        steps: 2,
        dims: 14,
        values: vec![0.0; 27],
        control_hz: 25.0,
        ..Default::default()
    };
    assert_eq!(f.check_chunk(&c).unwrap_err().reason(), "wrong_length");
    let c = ActionChunk {
        steps: 0,
        dims: 14,
        values: vec![],
        control_hz: 25.0,
        ..Default::default()
    };
    assert!(f.check_chunk(&c).is_err());
}

#[test]
fn gripper_clamps_are_reported_as_gripper_range() {
    let f = filter(25.0, &SafetyOverrides::default());
    let previous = f.home();
    let mut target = previous.clone();
    target[6] = 1e9;
    target[0] = -1e9;
    let (mut out, mut iv) = (Vec::new(), Vec::new());
    f.apply(&target, &previous, &previous, &mut out, &mut iv);
    let kinds: Vec<(usize, InterventionKind)> = iv.iter().map(|v| (v.joint, v.kind)).collect();
    assert!(
        kinds.contains(&(6, InterventionKind::GripperRange)),
        "{kinds:?}"
    );
    assert!(
        kinds.contains(&(0, InterventionKind::PositionLimit)),
        "{kinds:?}"
    );
    assert!(
        kinds.contains(&(0, InterventionKind::VelocityLimit)),
        "{kinds:?}"
    );
    assert_eq!(
        out[6],
        previous[6].min(f.limits()[6].max),
        "the gripper is already at its maximum"
    );
}
