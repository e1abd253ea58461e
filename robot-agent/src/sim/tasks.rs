//! Tasks: how a scene is laid out from a seed, what the instruction says, and when it is done.

use super::scene::{CubeColor, CubePlacement, Side, World, CUBE_SIZE};
use super::SimError;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::f64::consts::FRAC_PI_4;

/// Height above its resting place a cube must reach to count as lifted.
pub const LIFT_HEIGHT: f64 = 0.05;
/// Cubes are placed at least this far apart (centre to centre) so fingers fit between them.
const MIN_SEPARATION: f64 = 0.09;

/// A simulated task with a success predicate.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Task {
    /// The red cube, lifted by the left gripper.
    LiftRedLeft,
    /// The red cube, lifted by the right gripper.
    LiftRedRight,
    /// The right gripper picks the red cube and hands it to the left, which holds it in the air.
    HandoverRightToLeft,
}

impl Task {
    pub const ALL: [Task; 3] = [
        Task::LiftRedLeft,
        Task::LiftRedRight,
        Task::HandoverRightToLeft,
    ];

    /// The name used in configs and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Task::LiftRedLeft => "lift_red_left",
            Task::LiftRedRight => "lift_red_right",
            Task::HandoverRightToLeft => "handover_right_to_left",
        }
    }

    /// The language instruction given to a policy for this task.
    pub fn instruction(self) -> &'static str {
        match self {
            Task::LiftRedLeft => "lift the red cube with the left arm",
            Task::LiftRedRight => "lift the red cube with the right arm",
            Task::HandoverRightToLeft => {
                "pick up the red cube with the right arm and hand it to the left arm"
            }
        }
    }

    /// Where the red cube may start: (x range, y range) on the table, world frame.
    fn red_region(self) -> ((f64, f64), (f64, f64)) {
        match self {
            Task::LiftRedLeft => ((0.24, 0.38), (0.02, 0.16)),
            Task::LiftRedRight | Task::HandoverRightToLeft => ((0.24, 0.38), (-0.16, -0.02)),
        }
    }

    /// The cube layout for a seed: red in the task's region, green and blue elsewhere on the
    /// front of the table, each with a random heading.
    pub fn placements(self, seed: u64) -> Vec<CubePlacement> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut placed: Vec<CubePlacement> = Vec::with_capacity(3);
        for color in CubeColor::ALL {
            let ((x0, x1), (y0, y1)) = match color {
                CubeColor::Red => self.red_region(),
                _ => ((0.20, 0.44), (-0.22, 0.22)),
            };
            // Rejection sampling; the regions are roomy enough that this ends within a few
            // draws, and the bounded loop keeps a pathological seed from hanging.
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
                    yaw: rng.random_range(-FRAC_PI_4..FRAC_PI_4),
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
        placed
    }

    /// Whether the world is in this task's goal state.
    pub fn success(self, world: &World) -> bool {
        let Some(red) = world.cube(CubeColor::Red) else {
            return false;
        };
        let lifted = red.lift() >= LIFT_HEIGHT;
        match self {
            Task::LiftRedLeft => lifted && red.held_by(Side::Left),
            Task::LiftRedRight => lifted && red.held_by(Side::Right),
            Task::HandoverRightToLeft => {
                let right_open = world.arm(Side::Right).gap() > CUBE_SIZE;
                lifted && red.held_by(Side::Left) && !red.held_by(Side::Right) && right_open
            }
        }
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
    fn placements_are_seeded_separated_and_in_region() {
        for task in Task::ALL {
            for seed in 0..50 {
                let a = task.placements(seed);
                assert_eq!(a, task.placements(seed));
                assert_ne!(a, task.placements(seed + 1000));
                let ((x0, x1), (y0, y1)) = task.red_region();
                let red = a.iter().find(|p| p.color == CubeColor::Red).unwrap();
                assert!(red.x >= x0 && red.x < x1 && red.y >= y0 && red.y < y1);
                for (i, p) in a.iter().enumerate() {
                    for q in &a[i + 1..] {
                        assert!(
                            (p.x - q.x).hypot(p.y - q.y) >= MIN_SEPARATION,
                            "{task} seed {seed}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn names_round_trip_and_unknown_names_list_the_known_ones() {
        for task in Task::ALL {
            assert_eq!(task.name().parse::<Task>().unwrap(), task);
            assert!(!task.instruction().is_empty());
        }
        let err = "lift_blue".parse::<Task>().unwrap_err().to_string();
        assert!(
            err.contains("lift_blue") && err.contains("handover_right_to_left"),
            "{err}"
        );
    }
}
