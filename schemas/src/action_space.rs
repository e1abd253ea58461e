//! RDT's physically interpretable unified action space: 128 slots with fixed meanings
//! (the paper's appendix table; `configs/state_vec.py` in the official code).
//!
//! Robots fill the slots they have and mark them in a 0/1 mask; single-arm robots use the
//! right-arm slots. Un-prefixed official names (`arm_joint_0_pos`, `gripper_open`, `eef_pos_x`)
//! alias the right arm.

/// Number of slots in the unified vector.
pub const UNIFIED_DIM: usize = 128;

/// A named, contiguous range of unified slots.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SlotRange {
    /// Range name, e.g. `right_arm_joint_pos`.
    pub name: &'static str,
    /// First slot.
    pub start: usize,
    /// Number of slots.
    pub len: usize,
}

impl SlotRange {
    /// The slot indices of this range.
    pub fn slots(&self) -> std::ops::Range<usize> {
        self.start..self.start + self.len
    }
}

const fn range(name: &'static str, start: usize, len: usize) -> SlotRange {
    SlotRange { name, start, len }
}

/// The whole table, in slot order; the ranges tile 0..128 exactly.
pub const RANGES: &[SlotRange] = &[
    range("right_arm_joint_pos", 0, 10),
    range("right_gripper_joint_pos", 10, 5),
    range("right_arm_joint_vel", 15, 10),
    range("right_gripper_joint_vel", 25, 5),
    range("right_eef_pos", 30, 3),
    range("right_eef_angle_6d", 33, 6),
    range("right_eef_vel", 39, 3),
    range("right_eef_angular_vel", 42, 3),
    range("reserved_right", 45, 5),
    range("left_arm_joint_pos", 50, 10),
    range("left_gripper_joint_pos", 60, 5),
    range("left_arm_joint_vel", 65, 10),
    range("left_gripper_joint_vel", 75, 5),
    range("left_eef_pos", 80, 3),
    range("left_eef_angle_6d", 83, 6),
    range("left_eef_vel", 89, 3),
    range("left_eef_angular_vel", 92, 3),
    range("reserved_left", 95, 5),
    range("base_vel", 100, 2),
    range("base_angular_vel", 102, 1),
    range("reserved_tail", 103, 25),
];

/// The range a slot belongs to.
pub fn range_of(slot: usize) -> Option<&'static SlotRange> {
    RANGES.iter().find(|r| r.slots().contains(&slot))
}

/// An indexed name `<prefix><i><suffix>` with `i < count`, e.g. `arm_joint_3_pos`.
fn indexed(name: &str, prefix: &str, suffix: &str, count: usize) -> Option<usize> {
    let i: usize = name
        .strip_prefix(prefix)?
        .strip_suffix(suffix)?
        .parse()
        .ok()?;
    (i < count && name == format!("{prefix}{i}{suffix}")).then_some(i)
}

/// Slot offsets of one arm's names relative to its first slot (right arm: 0, left arm: 50).
fn arm_slot(name: &str) -> Option<usize> {
    if let Some(i) = indexed(name, "arm_joint_", "_pos", 10) {
        return Some(i);
    }
    if let Some(i) = indexed(name, "gripper_joint_", "_pos", 5) {
        return Some(10 + i);
    }
    if let Some(i) = indexed(name, "arm_joint_", "_vel", 10) {
        return Some(15 + i);
    }
    if let Some(i) = indexed(name, "gripper_joint_", "_vel", 5) {
        return Some(25 + i);
    }
    if let Some(i) = indexed(name, "eef_angle_", "", 6) {
        return Some(33 + i);
    }
    let fixed = match name {
        "gripper_open" => 10,
        "gripper_open_vel" => 25,
        "eef_pos_x" => 30,
        "eef_pos_y" => 31,
        "eef_pos_z" => 32,
        "eef_vel_x" => 39,
        "eef_vel_y" => 40,
        "eef_vel_z" => 41,
        "eef_angular_vel_roll" => 42,
        "eef_angular_vel_pitch" => 43,
        "eef_angular_vel_yaw" => 44,
        _ => return None,
    };
    Some(fixed)
}

/// The slot of an official name (`right_arm_joint_0_pos`, `left_gripper_open`, `base_vel_x`,
/// or an un-prefixed right-arm alias), or `None` if there is no such name.
pub fn slot(name: &str) -> Option<usize> {
    match name {
        "base_vel_x" => return Some(100),
        "base_vel_y" => return Some(101),
        "base_angular_vel" => return Some(102),
        _ => {}
    }
    if let Some(rest) = name.strip_prefix("left_") {
        return arm_slot(rest).map(|s| s + 50);
    }
    arm_slot(name.strip_prefix("right_").unwrap_or(name))
}

/// The canonical official name of a slot (right/left prefixed), or `None` for reserved slots.
pub fn slot_name(slot: usize) -> Option<String> {
    let (side, offset) = match slot {
        0..=44 => ("right", slot),
        50..=94 => ("left", slot - 50),
        100 => return Some("base_vel_x".into()),
        101 => return Some("base_vel_y".into()),
        102 => return Some("base_angular_vel".into()),
        _ => return None,
    };
    let xyz = ["x", "y", "z"];
    let rpy = ["roll", "pitch", "yaw"];
    let name = match offset {
        0..=9 => format!("arm_joint_{offset}_pos"),
        10 => "gripper_open".to_string(),
        11..=14 => format!("gripper_joint_{}_pos", offset - 10),
        15..=24 => format!("arm_joint_{}_vel", offset - 15),
        25 => "gripper_open_vel".to_string(),
        26..=29 => format!("gripper_joint_{}_vel", offset - 25),
        30..=32 => format!("eef_pos_{}", xyz[offset - 30]),
        33..=38 => format!("eef_angle_{}", offset - 33),
        39..=41 => format!("eef_vel_{}", xyz[offset - 39]),
        _ => format!("eef_angular_vel_{}", rpy[offset - 42]),
    };
    Some(format!("{side}_{name}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ranges_tile_the_space() {
        let mut next = 0;
        for r in RANGES {
            assert_eq!(r.start, next, "{}", r.name);
            next += r.len;
        }
        assert_eq!(next, UNIFIED_DIM);
    }

    #[test]
    fn official_names_and_aliases() {
        assert_eq!(slot("right_arm_joint_0_pos"), Some(0));
        assert_eq!(slot("arm_joint_5_pos"), Some(5));
        assert_eq!(slot("right_gripper_open"), Some(10));
        assert_eq!(slot("gripper_open"), Some(10));
        assert_eq!(slot("left_arm_joint_0_pos"), Some(50));
        assert_eq!(slot("left_arm_joint_5_pos"), Some(55));
        assert_eq!(slot("left_gripper_open"), Some(60));
        assert_eq!(slot("right_gripper_open_vel"), Some(25));
        assert_eq!(slot("left_gripper_open_vel"), Some(75));
        assert_eq!(slot("right_eef_pos_z"), Some(32));
        assert_eq!(slot("left_eef_angle_5"), Some(88));
        assert_eq!(slot("left_eef_angular_vel_yaw"), Some(94));
        assert_eq!(slot("base_angular_vel"), Some(102));
        for bad in [
            "arm_joint_10_pos",
            "left_arm_joint_01_pos",
            "eef_angle_6",
            "left_base_vel_x",
            "nope",
            "",
        ] {
            assert_eq!(slot(bad), None, "{bad}");
        }
    }

    #[test]
    fn every_named_slot_round_trips() {
        let mut named = 0;
        for s in 0..UNIFIED_DIM {
            match slot_name(s) {
                Some(name) => {
                    assert_eq!(slot(&name), Some(s), "{name}");
                    assert!(!range_of(s).unwrap().name.starts_with("reserved"));
                    named += 1;
                }
                None => assert!(
                    range_of(s).unwrap().name.starts_with("reserved"),
                    "slot {s}"
                ),
            }
        }
        assert_eq!(named, 45 * 2 + 3);
    }
}
