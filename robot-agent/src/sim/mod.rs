//! A simulated bimanual robot good enough to run, test and demonstrate the stack: two Piper-like
//! arms on a table with coloured cubes, first-order joint servos under the embodiment's speed
//! limits, grasping by closing a gripper around a cube, and three CPU-rendered JPEG cameras.
//!
//! [`SimRobot`] implements [`Robot`]. Time only moves when [`Robot::advance`] is called, so a
//! run is a pure function of the seed and the commands: same seed, same commands, same frame
//! bytes. Camera rendering takes the world lock only long enough to copy the scene, so a camera
//! thread never holds up the control thread's `command`/`read_state`.

pub mod bench;
pub mod camera;
pub mod expert;
pub mod kinematics;
pub mod mount;
pub mod render;
pub mod scene;
pub mod tasks;

use crate::robot::{CameraFrame, JointReading, Robot, RobotError, TaskOutcome};
use camera::CameraView;
use mount::Mount;
use render::{encode_jpeg, Raster, Solid};
use scene::{CubeColor, World};
use schemas::embodiment::Embodiment;
use std::sync::{Mutex, MutexGuard};
use std::time::{Duration, Instant};
use tasks::Task;

pub use expert::Expert;

/// Problems building or driving the simulator.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SimError {
    #[error("embodiment {name}: {message}")]
    Embodiment { name: String, message: String },
    #[error("unknown sim task {name:?}; known tasks: {known}")]
    UnknownTask { name: String, known: String },
    #[error("no {color:?} cube in the scene")]
    NoSuchCube { color: CubeColor },
    #[error("resolution {width}x{height}: each side must be in 16..=4096")]
    Resolution { width: u32, height: u32 },
    #[error("JPEG quality {0} is outside 1..=100")]
    Quality(u8),
    #[error("camera {camera:?} has no simulated mount; the simulator has {known}")]
    Camera { camera: String, known: String },
}

/// Where frame and joint timestamps come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SimClock {
    /// The agent's monotonic timeline ([`crate::clock::now_ns`]), for a sim driven in real
    /// time by the control loop.
    Agent,
    /// `start_ns` plus simulated time: reproducible stamps for tests and recorded demos.
    Simulated { start_ns: u64 },
}

/// Simulator options (the `sim` section of the agent's config maps onto this).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SimConfig {
    pub task: Task,
    pub seed: u64,
    pub width: u32,
    pub height: u32,
    pub jpeg_quality: u8,
    pub clock: SimClock,
    /// Expert mode only: the radius (m) of the error the scripted expert makes, on purpose, in
    /// its first pre-grasp, drawn per episode seed; it corrects the error on the way down, so
    /// the demonstrations show recoveries from a misplaced approach (0: no error).
    pub pregrasp_jitter: f64,
}

impl Default for SimConfig {
    fn default() -> Self {
        Self {
            task: Task::LiftRedLeft,
            seed: 0,
            width: 640,
            height: 480,
            jpeg_quality: 90,
            clock: SimClock::Agent,
            pregrasp_jitter: 0.0,
        }
    }
}

/// How long each stage of one capture took.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct CaptureTimings {
    /// Copying the scene under the world lock.
    pub snapshot: Duration,
    pub render: Duration,
    pub encode: Duration,
}

struct CameraScratch {
    solids: Vec<Solid>,
    raster: Raster,
    jpeg: Vec<u8>,
}

struct SimCamera {
    name: String,
    mount: Mount,
    /// Per camera, so cameras render in parallel and never contend with the control path.
    scratch: Mutex<CameraScratch>,
}

/// The simulated robot.
pub struct SimRobot {
    embodiment: Embodiment,
    config: SimConfig,
    /// The task being scored: `config.task` until an instruction names another.
    task: Mutex<Task>,
    world: Mutex<World>,
    /// The seed of the episode now running (the scene's, and the expert's pre-grasp error).
    seed: Mutex<u64>,
    /// The scripted expert for expert mode, made on first use and dropped whenever the episode
    /// or the task changes (it plans from the world as it finds it).
    expert: Mutex<Option<Expert>>,
    cameras: Vec<SimCamera>,
}

/// A panicked holder cannot leave the world half-updated in a way that matters more than
/// stopping the whole agent would, so a poisoned lock is used as is.
fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

impl SimRobot {
    /// Builds the scene of `config.task` from `config.seed`, arms at the embodiment's home pose.
    pub fn new(embodiment: Embodiment, config: SimConfig) -> Result<Self, SimError> {
        let side_ok = |v: u32| (16..=4096).contains(&v);
        if !side_ok(config.width) || !side_ok(config.height) {
            return Err(SimError::Resolution {
                width: config.width,
                height: config.height,
            });
        }
        if !(1..=100).contains(&config.jpeg_quality) {
            return Err(SimError::Quality(config.jpeg_quality));
        }
        let world = build_world(&embodiment, config.seed)?;
        let cameras = embodiment
            .cameras
            .iter()
            .map(|name| {
                let mount = Mount::for_name(name).ok_or_else(|| SimError::Camera {
                    camera: name.clone(),
                    known: "exterior, right_wrist, left_wrist".into(),
                })?;
                Ok(SimCamera {
                    name: name.clone(),
                    mount,
                    scratch: Mutex::new(CameraScratch {
                        solids: Vec::with_capacity(64),
                        // Validated above: both sides fit u16.
                        raster: Raster::new(config.width as u16, config.height as u16),
                        jpeg: Vec::new(),
                    }),
                })
            })
            .collect::<Result<Vec<_>, SimError>>()?;
        Ok(Self {
            embodiment,
            config,
            task: Mutex::new(config.task),
            world: Mutex::new(world),
            seed: Mutex::new(config.seed),
            expert: Mutex::new(None),
            cameras,
        })
    }

    pub fn config(&self) -> &SimConfig {
        &self.config
    }

    /// The task being scored now.
    pub fn task(&self) -> Task {
        *lock(&self.task)
    }

    /// Scores `task` from now on (the scene stays as it is: every lift task shares it).
    pub fn set_task(&self, task: Task) {
        let mut current = lock(&self.task);
        if *current != task {
            *current = task;
            *lock(&self.expert) = None;
        }
    }

    /// Starts a new episode: the scene of `seed`, arms back home, time from zero.
    pub fn reset(&self, seed: u64) -> Result<(), SimError> {
        let world = build_world(&self.embodiment, seed)?;
        *lock(&self.expert) = None;
        *lock(&self.world) = world;
        *lock(&self.seed) = seed;
        Ok(())
    }

    /// Advances simulated time.
    pub fn step(&self, dt: Duration) {
        lock(&self.world).step(dt.as_secs_f64());
    }

    /// Reads the world (privileged state for the scripted expert, tests and success checks).
    pub fn with_world<R>(&self, f: impl FnOnce(&World) -> R) -> R {
        f(&lock(&self.world))
    }

    /// Changes the world directly (tests and scripted scenes).
    pub fn with_world_mut<R>(&self, f: impl FnOnce(&mut World) -> R) -> R {
        f(&mut lock(&self.world))
    }

    /// Whether the task's success predicate holds now.
    pub fn success(&self) -> bool {
        self.outcome() == TaskOutcome::Success
    }

    /// How the current task stands in the world now.
    pub fn outcome(&self) -> TaskOutcome {
        let task = self.task();
        self.with_world(|w| task.outcome(w))
    }

    /// The current view of a camera (for projecting known points into its image).
    pub fn camera_view(&self, camera: &str) -> Result<CameraView, RobotError> {
        let cam = self.camera(camera)?;
        Ok(self.with_world(|w| cam.mount.view(w, self.config.width, self.config.height)))
    }

    fn camera(&self, name: &str) -> Result<&SimCamera, RobotError> {
        self.cameras
            .iter()
            .find(|c| c.name == name)
            .ok_or_else(|| RobotError::UnknownCamera {
                camera: name.to_string(),
                known: self.embodiment.cameras.join(", "),
            })
    }

    fn stamp(&self, elapsed_ns: u64) -> u64 {
        match self.config.clock {
            SimClock::Agent => crate::clock::now_ns(),
            SimClock::Simulated { start_ns } => start_ns + elapsed_ns,
        }
    }

    /// [`Robot::capture`] that also reports how long each stage took.
    pub fn capture_timed(&self, camera: &str) -> Result<(CameraFrame, CaptureTimings), RobotError> {
        let cam = self.camera(camera)?;
        let mut scratch = lock(&cam.scratch);
        let CameraScratch {
            solids,
            raster,
            jpeg,
        } = &mut *scratch;
        let t0 = Instant::now();
        let (view, stamp_ns, lighting) = {
            let world = lock(&self.world);
            world.solids(solids);
            (
                cam.mount
                    .view(&world, self.config.width, self.config.height),
                self.stamp(world.elapsed_ns),
                world.appearance.lighting,
            )
        };
        let t1 = Instant::now();
        raster.render(&view, solids, &lighting);
        let t2 = Instant::now();
        encode_jpeg(raster, self.config.jpeg_quality, jpeg).map_err(|e| RobotError::Encode {
            camera: camera.to_string(),
            message: e.to_string(),
        })?;
        let t3 = Instant::now();
        let frame = CameraFrame {
            camera: cam.name.clone(),
            jpeg: jpeg.clone(),
            width: self.config.width,
            height: self.config.height,
            stamp_ns,
        };
        Ok((
            frame,
            CaptureTimings {
                snapshot: t1 - t0,
                render: t2 - t1,
                encode: t3 - t2,
            },
        ))
    }
}

impl Robot for SimRobot {
    fn embodiment(&self) -> &Embodiment {
        &self.embodiment
    }

    fn read_state(&self) -> Result<JointReading, RobotError> {
        let mut out = JointReading {
            positions: Vec::new(),
            velocities: Vec::new(),
            stamp_ns: 0,
        };
        self.read_state_into(&mut out)?;
        Ok(out)
    }

    fn read_state_into(&self, out: &mut JointReading) -> Result<(), RobotError> {
        let world = lock(&self.world);
        world.positions_into(&mut out.positions);
        out.velocities.clear();
        out.velocities.extend_from_slice(world.velocities());
        out.stamp_ns = self.stamp(world.elapsed_ns);
        Ok(())
    }

    fn command(&self, targets: &[f32]) -> Result<(), RobotError> {
        let joints = &self.embodiment.joints;
        if targets.len() != joints.len() {
            return Err(RobotError::CommandLength {
                expected: joints.len(),
                got: targets.len(),
            });
        }
        if let Some((j, &value)) = joints.iter().zip(targets).find(|(_, v)| !v.is_finite()) {
            return Err(RobotError::NonFinite {
                joint: j.name.clone(),
                value,
            });
        }
        let state: Vec<f32> = joints
            .iter()
            .zip(targets)
            .map(|(j, &c)| j.command_to_state(c))
            .collect();
        lock(&self.world).set_targets(&state);
        Ok(())
    }

    fn capture(&self, camera: &str) -> Result<CameraFrame, RobotError> {
        self.capture_timed(camera).map(|(frame, _)| frame)
    }

    fn advance(&self, dt: Duration) {
        self.step(dt);
    }

    /// Lays out a fresh scene from `seed + episode - 1` for every episode after the first (the
    /// first uses the scene the simulator was built with).
    fn new_episode(&self, episode: u64) -> Result<(), RobotError> {
        if episode > 1 {
            self.reset(self.config.seed.wrapping_add(episode - 1))
                .map_err(|e| RobotError::Episode(e.to_string()))?;
        }
        Ok(())
    }

    fn task_outcome(&self) -> Option<TaskOutcome> {
        Some(self.outcome())
    }

    fn default_instruction(&self) -> Option<String> {
        Some(self.task().instruction().to_string())
    }

    /// Scores the task whose instruction `text` is (one of the tasks' own texts, typed loosely);
    /// other text leaves the task as it was.
    fn set_instruction(&self, text: &str) -> Result<(), RobotError> {
        let task = Task::from_instruction(text).ok_or_else(|| RobotError::UnknownInstruction {
            text: text.to_string(),
            known: Task::ALL
                .map(|t| format!("{:?}", t.instruction()))
                .join(", "),
        })?;
        self.set_task(task);
        Ok(())
    }

    fn expert_command(&self) -> Option<Vec<f32>> {
        let task = self.task();
        let mut expert = lock(&self.expert);
        let expert = expert.get_or_insert_with(|| {
            let offset = expert::pregrasp_offset(*lock(&self.seed), self.config.pregrasp_jitter);
            Expert::new(task, &self.embodiment).with_pregrasp_offset(offset)
        });
        Some(self.with_world(|w| expert.next_command(w)))
    }
}

/// The world of episode seed `seed`: arms home, the seed's cubes, cameras and light.
fn build_world(embodiment: &Embodiment, seed: u64) -> Result<World, SimError> {
    let scene = tasks::scene(seed);
    let mut world = World::new(embodiment, &scene.placements)?;
    world.appearance = scene.appearance;
    Ok(world)
}
