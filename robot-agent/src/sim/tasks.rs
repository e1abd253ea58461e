//! Tasks: how a scene is laid out from a seed, what the instruction says, and how an episode
//! ends (the named cube lifted by the named arm, or a failure the policy caused).
//!
//! The six lift tasks share one scene distribution: the red, green and blue cubes anywhere in a
//! region both arms reach. Only the instruction says which cube and which arm, so a policy that
//! ignores the words cannot do better than chance.

use super::scene::{Appearance, CubeColor, CubePlacement, Side, World, CUBE_SIZE};
use super::SimError;
use crate::robot::TaskOutcome;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Height above its resting place a cube must reach to count as lifted.
pub const LIFT_HEIGHT: f64 = 0.05;
/// Cubes are placed at least this far apart (centre to centre) so fingers fit between them.
pub const MIN_SEPARATION: f64 = 0.09;
/// Where cubes start, world frame (x range, y range): in front of and between the arm bases,
/// where both arms reach every cube with a top-down grasp.
pub const CUBE_REGION: ((f64, f64), (f64, f64)) = ((0.22, 0.40), (-0.15, 0.15));
/// Cube yaw range (rad, either way; about 8 degrees): inside the fingers' grasp tolerance (a
/// span of at most 1.2 cube widths, about 11 degrees off a face), because at the policy's 96 px
/// a cube is 5 px and its yaw cannot be seen. The expert still aligns the wrist.
pub const CUBE_YAW: f64 = 0.14;

/// A simulated task with an outcome predicate.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Task {
    LiftRedLeft,
    LiftRedRight,
    LiftGreenLeft,
    LiftGreenRight,
    LiftBlueLeft,
    LiftBlueRight,
    /// The right gripper picks the red cube and hands it to the left, which holds it in the air.
    HandoverRightToLeft,
}

/// One episode's randomisation: where the cubes start and how the cameras and light deviate
/// from nominal.
#[derive(Debug, Clone, PartialEq)]
pub struct Scene {
    pub placements: Vec<CubePlacement>,
    pub appearance: Appearance,
}

impl Task {
    pub const ALL: [Task; 7] = [
        Task::LiftRedLeft,
        Task::LiftRedRight,
        Task::LiftGreenLeft,
        Task::LiftGreenRight,
        Task::LiftBlueLeft,
        Task::LiftBlueRight,
        Task::HandoverRightToLeft,
    ];

    /// The name used in configs and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Task::LiftRedLeft => "lift_red_left",
            Task::LiftRedRight => "lift_red_right",
            Task::LiftGreenLeft => "lift_green_left",
            Task::LiftGreenRight => "lift_green_right",
            Task::LiftBlueLeft => "lift_blue_left",
            Task::LiftBlueRight => "lift_blue_right",
            Task::HandoverRightToLeft => "handover_right_to_left",
        }
    }

    /// The language instruction given to a policy for this task.
    pub fn instruction(self) -> &'static str {
        match self {
            Task::LiftRedLeft => "lift the red cube with the left arm",
            Task::LiftRedRight => "lift the red cube with the right arm",
            Task::LiftGreenLeft => "lift the green cube with the left arm",
            Task::LiftGreenRight => "lift the green cube with the right arm",
            Task::LiftBlueLeft => "lift the blue cube with the left arm",
            Task::LiftBlueRight => "lift the blue cube with the right arm",
            Task::HandoverRightToLeft => {
                "pick up the red cube with the right arm and hand it to the left arm"
            }
        }
    }

    /// The task an instruction names: one of the tasks' own texts, ignoring case, surrounding
    /// and repeated whitespace and a final full stop (what an operator types by hand).
    pub fn from_instruction(text: &str) -> Option<Task> {
        let words: Vec<&str> = text.split_whitespace().collect();
        let normal = words.join(" ").to_lowercase();
        let normal = normal.strip_suffix('.').unwrap_or(&normal);
        Task::ALL.into_iter().find(|t| t.instruction() == normal)
    }

    /// The cube the task is about.
    pub fn cube(self) -> CubeColor {
        match self {
            Task::LiftRedLeft | Task::LiftRedRight | Task::HandoverRightToLeft => CubeColor::Red,
            Task::LiftGreenLeft | Task::LiftGreenRight => CubeColor::Green,
            Task::LiftBlueLeft | Task::LiftBlueRight => CubeColor::Blue,
        }
    }

    /// The arm that picks the cube from the table.
    pub fn picker(self) -> Side {
        match self {
            Task::LiftRedLeft | Task::LiftGreenLeft | Task::LiftBlueLeft => Side::Left,
            Task::LiftRedRight
            | Task::LiftGreenRight
            | Task::LiftBlueRight
            | Task::HandoverRightToLeft => Side::Right,
        }
    }

    /// Whether the world is in this task's goal state.
    pub fn success(self, world: &World) -> bool {
        self.outcome(world) == TaskOutcome::Success
    }

    /// How the episode stands: a failure (another cube in the air, or a lift task's cube held
    /// up by the other arm) counts before success, so a policy that grabs everything never
    /// scores.
    pub fn outcome(self, world: &World) -> TaskOutcome {
        let lifted = |color: CubeColor| world.cube(color).is_some_and(|c| c.lift() >= LIFT_HEIGHT);
        if CubeColor::ALL
            .into_iter()
            .any(|c| c != self.cube() && lifted(c))
        {
            return TaskOutcome::WrongCube;
        }
        let Some(cube) = world.cube(self.cube()) else {
            return TaskOutcome::Running;
        };
        if cube.lift() < LIFT_HEIGHT {
            return TaskOutcome::Running;
        }
        let (left, right) = (cube.held_by(Side::Left), cube.held_by(Side::Right));
        match self {
            Task::HandoverRightToLeft => {
                let right_open = world.arm(Side::Right).gap() > CUBE_SIZE;
                if left && !right && right_open {
                    TaskOutcome::Success
                } else {
                    TaskOutcome::Running
                }
            }
            _ => {
                let (named, other) = match self.picker() {
                    Side::Left => (left, right),
                    Side::Right => (right, left),
                };
                if other {
                    TaskOutcome::WrongArm
                } else if named {
                    TaskOutcome::Success
                } else {
                    TaskOutcome::Running
                }
            }
        }
    }
}

/// The scene of episode seed `seed`, the same for every task (so the instruction is the only
/// cue): cube positions, headings and camera/light jitter. Each part draws from its own
/// stream, so changing how one is sampled leaves the others' values as they were.
pub fn scene(seed: u64) -> Scene {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let ((x0, x1), (y0, y1)) = CUBE_REGION;
    let mut placed: Vec<CubePlacement> = Vec::with_capacity(3);
    for color in CubeColor::ALL {
        // Rejection sampling; the region holds three cubes this far apart with room to spare,
        // and the bounded loop keeps a pathological seed from hanging.
        let mut candidate = CubePlacement {
            color,
            x: x0,
            y: y0,
            yaw: 0.0,
        };
        for _ in 0..1000 {
            candidate = CubePlacement {
                color,
                x: rng.random_range(x0..x1),
                y: rng.random_range(y0..y1),
                yaw: rng.random_range(-CUBE_YAW..CUBE_YAW),
            };
            let clear = placed
                .iter()
                .all(|p| (p.x - candidate.x).hypot(p.y - candidate.y) >= MIN_SEPARATION);
            if clear {
                break;
            }
        }
        placed.push(candidate);
    }
    let mut jitter = ChaCha8Rng::seed_from_u64(seed);
    jitter.set_stream(1);
    Scene {
        placements: placed,
        appearance: Appearance::sample(&mut jitter),
    }
}

impl std::fmt::Display for Task {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Task {
    type Err = SimError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Task::ALL
            .into_iter()
            .find(|t| t.name() == s)
            .ok_or_else(|| SimError::UnknownTask {
                name: s.to_string(),
                known: Task::ALL.map(Task::name).join(", "),
            })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scenes_are_seeded_separated_and_in_region() {
        let ((x0, x1), (y0, y1)) = CUBE_REGION;
        for seed in 0..200 {
            let a = scene(seed);
            assert_eq!(a, scene(seed));
            assert_ne!(a.placements, scene(seed + 1000).placements);
            assert_ne!(a.appearance, scene(seed + 1000).appearance);
            for (i, p) in a.placements.iter().enumerate() {
                assert!(
                    p.x >= x0 && p.x < x1 && p.y >= y0 && p.y < y1,
                    "seed {seed}"
                );
                for q in &a.placements[i + 1..] {
                    assert!(
                        (p.x - q.x).hypot(p.y - q.y) >= MIN_SEPARATION,
                        "seed {seed}"
                    );
                }
            }
        }
    }

    #[test]
    fn every_cube_lands_on_either_side_over_seeds() {
        // One distribution for all tasks: the side a cube is on says nothing about the arm.
        for color in CubeColor::ALL {
            let ys: Vec<f64> = (0..100)
                .map(|s| {
                    scene(s)
                        .placements
                        .iter()
                        .find(|p| p.color == color)
                        .unwrap()
                        .y
                })
                .collect();
            let left = ys.iter().filter(|&&y| y > 0.0).count();
            assert!(
                (25..=75).contains(&left),
                "{color:?}: {left} of 100 on the left"
            );
        }
    }

    #[test]
    fn names_round_trip_and_unknown_names_list_the_known_ones() {
        for task in Task::ALL {
            assert_eq!(task.name().parse::<Task>().unwrap(), task);
            assert_eq!(Task::from_instruction(task.instruction()), Some(task));
        }
        let err = "lift_purple".parse::<Task>().unwrap_err().to_string();
        assert!(
            err.contains("lift_purple") && err.contains("handover_right_to_left"),
            "{err}"
        );
    }

    #[test]
    fn instructions_parse_as_typed_by_hand() {
        assert_eq!(
            Task::from_instruction("  Lift the GREEN cube   with the left arm. "),
            Some(Task::LiftGreenLeft)
        );
        assert_eq!(Task::from_instruction("lift the green cube"), None);
        assert_eq!(Task::from_instruction(""), None);
        assert_eq!(
            Task::from_instruction("lift the purple cube with the left arm"),
            None
        );
    }
}
