//! The chunk executor: a queue of actions with absolute due times, fed by policy replies and
//! drained one action per control tick.
//!
//! Step `k` of a chunk is due at `state_stamp_ns + k / control_hz` (the observation's time on the
//! robot's clock, so network and inference latency never shift the schedule). A tick at `now`
//! executes the action due nearest to `now` (due within half a period ahead) and discards the
//! ones before it. A reply is aligned on acceptance: actions whose slot has already passed are
//! dropped, the rest replace the queue, with the overlap blended against the trajectory that was
//! queued ([`Blend`]). The queued trajectory, for blending, is the queue interpolated in time and
//! extended past its end by holding its last action (or the last command when the queue is
//! empty), so a crossfade also starts smoothly from a held position.
//!
//! The executor never decides what reaches the joints: the safety filter does, after it.
//! It takes `now` as an argument everywhere so tests drive it with a fake clock.

use schemas::messages::ActionChunk;
use serde::Deserialize;
use std::collections::VecDeque;

/// How a new chunk is merged with what is queued.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Blend {
    /// The new chunk replaces the queue from its first kept step.
    Replace,
    /// Linear crossfade from the queued trajectory to the new chunk over `steps` steps:
    /// step `i` (0-based) of the overlap gets weight `(i + 1) / (steps + 1)` on the new chunk.
    Crossfade { steps: usize },
    /// ACT temporal ensembling: every step is the weighted mean of all chunks that predicted it,
    /// with weight `exp(-m * i)` for the `i`-th prediction (0 = the oldest). ACT uses m = 0.01.
    Ensemble { m: f32 },
    /// Real-time chunking: requests carry the queue as a committed prefix
    /// ([`ChunkExecutor::prefix_into`]); the reply starts after the committed steps, which play
    /// from the queue untouched, and the new chunk takes over from its first step, unblended.
    Rtc,
}

/// `blend = "..."` in the config.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BlendKind {
    Replace,
    Crossfade,
    Ensemble,
    Rtc,
}

/// Executor settings.
#[derive(Debug, Clone, PartialEq)]
pub struct ExecutorConfig {
    /// Number of joints.
    pub dims: usize,
    /// Control rate in Hz; chunks at another rate are rejected.
    pub rate_hz: f64,
    pub blend: Blend,
    /// A reply whose observation is older than this when it arrives is rejected.
    pub max_chunk_age_ns: u64,
    /// With no chunk accepted for this long while running, the queue is cleared and the robot
    /// holds.
    pub watchdog_ns: u64,
}

impl ExecutorConfig {
    fn period_ns(&self) -> u64 {
        (1e9 / self.rate_hz).round() as u64
    }
}

/// Why a reply was not queued.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Rejection {
    #[error("observation is {age_ms:.0} ms old, limit {limit_ms:.0} ms")]
    TooOld { age_ms: f64, limit_ms: f64 },
    #[error("chunk was made for instruction {got}, the current one is {current}")]
    StaleInstruction { got: u64, current: u64 },
    #[error("chunk was made for episode {got}, the current one is {current}")]
    StaleEpisode { got: u64, current: u64 },
    #[error("chunk is at {got} Hz, the control loop runs at {expected} Hz")]
    RateMismatch { got: f32, expected: f64 },
    #[error("chunk has {got} dims, expected {expected}")]
    WrongDims { got: usize, expected: usize },
    #[error("every one of the chunk's {steps} steps is already in the past")]
    AllPast { steps: usize },
}

impl Rejection {
    /// Stable code for counters and `Event::reason`.
    pub fn reason(&self) -> &'static str {
        match self {
            Rejection::TooOld { .. } => "too_old",
            Rejection::StaleInstruction { .. } => "stale_instruction",
            Rejection::StaleEpisode { .. } => "stale_episode",
            Rejection::RateMismatch { .. } => "rate_mismatch",
            Rejection::WrongDims { .. } => "wrong_dims",
            Rejection::AllPast { .. } => "all_past",
        }
    }
}

/// What accepting a reply did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Accepted {
    /// Leading steps dropped because their time had passed (latency, in steps).
    pub dropped_past: usize,
    /// Steps now queued.
    pub queued: usize,
    /// Steps whose value was blended with the previously queued trajectory.
    pub blended: usize,
}

/// Why a tick holds instead of acting.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum HoldReason {
    /// The queue is empty.
    Starved,
    /// No chunk for longer than the watchdog limit.
    Watchdog,
}

/// One tick's decision.
#[derive(Debug, Clone, PartialEq)]
pub enum Tick {
    /// Send `values` (command units, before the safety filter).
    Act {
        values: Vec<f32>,
        request_id: u64,
        due_ns: u64,
        /// Due actions skipped this tick because a later one was also due (loop overrun).
        skipped: usize,
    },
    /// Hold the last command. `first` is true on the tick the hold started (for events).
    Hold { reason: HoldReason, first: bool },
}

/// Running totals.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ExecutorCounters {
    pub accepted: u64,
    pub rejected: u64,
    pub executed: u64,
    /// Steps dropped at acceptance (already due) plus steps skipped by late ticks.
    pub dropped_steps: u64,
    pub starved_ticks: u64,
    pub watchdog_trips: u64,
}

#[derive(Debug, Clone)]
struct Queued {
    due_ns: u64,
    values: Vec<f32>,
    request_id: u64,
    /// Ensemble bookkeeping: sum of weights so far and number of predictions.
    weight: f32,
    count: u32,
}

/// The queue and its policy; see the module docs.
#[derive(Debug)]
pub struct ChunkExecutor {
    cfg: ExecutorConfig,
    queue: VecDeque<Queued>,
    instruction_id: u64,
    episode_id: u64,
    /// When the watchdog was last fed (episode start, resume, accepted chunk).
    fed_ns: u64,
    hold: Option<HoldReason>,
    counters: ExecutorCounters,
    /// Step buffers no longer queued, reused by the next chunk: once the queue has been full,
    /// accepting and executing allocate nothing.
    spare: Vec<Vec<f32>>,
    /// The queue as it was when a chunk arrived (blending reads it), kept for its capacity.
    old: Vec<Queued>,
    /// The old trajectory at one due time, while blending.
    base: Vec<f32>,
}

impl ChunkExecutor {
    pub fn new(cfg: ExecutorConfig) -> Self {
        ChunkExecutor {
            cfg,
            queue: VecDeque::new(),
            spare: Vec::new(),
            old: Vec::new(),
            base: Vec::new(),
            instruction_id: 0,
            episode_id: 0,
            fed_ns: 0,
            hold: None,
            counters: ExecutorCounters::default(),
        }
    }

    pub fn config(&self) -> &ExecutorConfig {
        &self.cfg
    }

    pub fn counters(&self) -> ExecutorCounters {
        self.counters
    }

    /// A new episode: the queue is cleared and only chunks for `episode_id` are accepted.
    pub fn start_episode(&mut self, episode_id: u64, now_ns: u64) {
        self.episode_id = episode_id;
        self.clear();
        self.fed_ns = now_ns;
    }

    /// The current instruction. The queue is kept (the old chunk plays on while the new
    /// instruction reaches the policy); chunks made for other instructions are rejected.
    pub fn set_instruction(&mut self, instruction_id: u64) {
        self.instruction_id = instruction_id;
    }

    /// Drops everything queued (pause, stop, e-stop).
    pub fn clear(&mut self) {
        self.spare.extend(self.queue.drain(..).map(|q| q.values));
        self.hold = None;
    }

    /// Gives back the values of an executed action ([`Tick::Act`]) for reuse.
    pub fn recycle(&mut self, values: Vec<f32>) {
        self.spare.push(values);
    }

    /// Restarts the watchdog, e.g. on resume after a pause.
    pub fn feed_watchdog(&mut self, now_ns: u64) {
        self.fed_ns = now_ns;
    }

    /// Steps queued.
    pub fn depth(&self) -> usize {
        self.queue.len()
    }

    /// How far ahead the queue reaches: until the last queued action is due, 0 if empty.
    pub fn remaining_ns(&self, now_ns: u64) -> u64 {
        self.queue
            .back()
            .map_or(0, |q| q.due_ns.saturating_sub(now_ns))
    }

    /// The queued trajectory sampled at `stamp_ns + j * period` for j = 0, 1, ... up to the
    /// last queued action, into `out` (`steps x dims`, command units; reused, so the control
    /// loop does not allocate once it has grown); returns the steps. The prefix an `rtc`
    /// request carries, on the request's own tick grid.
    pub fn prefix_into(&mut self, stamp_ns: u64, out: &mut Vec<f32>) -> usize {
        out.clear();
        let Some(end) = self.queue.back().map(|q| q.due_ns) else {
            return 0;
        };
        let period = self.cfg.period_ns();
        // In place, without allocating (and nothing to do when it already is contiguous).
        let contiguous: &[Queued] = self.queue.make_contiguous();
        let hold = &contiguous[contiguous.len() - 1].values;
        let mut steps = 0;
        let mut t = stamp_ns;
        while t <= end.saturating_add(period / 2) {
            trajectory_at(contiguous, t, hold, &mut self.base);
            out.extend_from_slice(&self.base);
            steps += 1;
            t = t.saturating_add(period);
        }
        steps
    }

    /// Checks a reply's context and aligns, blends and queues it. `current` is the last command
    /// sent (command units), the trajectory's continuation when the queue is empty.
    pub fn accept(
        &mut self,
        chunk: &ActionChunk,
        now_ns: u64,
        current: &[f32],
    ) -> Result<Accepted, Rejection> {
        let result = self.try_accept(chunk, now_ns, current);
        match result {
            Ok(a) => {
                self.counters.accepted += 1;
                self.counters.dropped_steps += a.dropped_past as u64;
                self.fed_ns = now_ns;
                self.hold = None;
            }
            Err(_) => self.counters.rejected += 1,
        }
        result
    }

    fn try_accept(
        &mut self,
        chunk: &ActionChunk,
        now_ns: u64,
        current: &[f32],
    ) -> Result<Accepted, Rejection> {
        let dims = self.cfg.dims;
        if chunk.dims as usize != dims || chunk.values.len() != chunk.steps as usize * dims {
            return Err(Rejection::WrongDims {
                got: chunk.dims as usize,
                expected: dims,
            });
        }
        if chunk.episode_id != self.episode_id {
            return Err(Rejection::StaleEpisode {
                got: chunk.episode_id,
                current: self.episode_id,
            });
        }
        if chunk.instruction_id != self.instruction_id {
            return Err(Rejection::StaleInstruction {
                got: chunk.instruction_id,
                current: self.instruction_id,
            });
        }
        let hz = chunk.control_hz as f64;
        if !(hz.is_finite() && ((hz - self.cfg.rate_hz) / self.cfg.rate_hz).abs() < 1e-3) {
            return Err(Rejection::RateMismatch {
                got: chunk.control_hz,
                expected: self.cfg.rate_hz,
            });
        }
        let age = now_ns.saturating_sub(chunk.state_stamp_ns);
        if age > self.cfg.max_chunk_age_ns {
            return Err(Rejection::TooOld {
                age_ms: age as f64 / 1e6,
                limit_ms: self.cfg.max_chunk_age_ns as f64 / 1e6,
            });
        }
        let period = self.cfg.period_ns();
        let half = period / 2;
        // Step k is for tick first_tick + k of the observation (first_tick > 0: it continues
        // a committed prefix, whose ticks play from the queue).
        let tick0 = chunk.first_tick as usize;
        let due = |k: usize| {
            chunk
                .state_stamp_ns
                .saturating_add(((tick0 + k) as f64 * 1e9 / hz).round() as u64)
        };
        let steps = chunk.steps as usize;
        // A step whose slot [due - half, due + half) ended before now has passed.
        let first = (0..steps)
            .find(|&k| due(k).saturating_add(half) > now_ns)
            .ok_or(Rejection::AllPast { steps })?;

        let mut old = std::mem::take(&mut self.old);
        old.clear();
        old.extend(self.queue.drain(..));
        if self.cfg.blend == Blend::Rtc {
            // The committed prefix: what is queued before the new chunk's first step stays.
            let start = due(first);
            let keep = old.partition_point(|q| q.due_ns.saturating_add(half) <= start);
            self.queue.extend(old.drain(..keep));
        }
        let mut base = std::mem::take(&mut self.base);
        let old_end = old.last().map(|q| q.due_ns);
        let mut blended = 0;
        for (i, k) in (first..steps).enumerate() {
            let due_ns = due(k);
            let new = &chunk.values[k * dims..(k + 1) * dims];
            let hold_value: &[f32] = old.last().map_or(current, |q| &q.values);
            let within_old = old_end.is_some_and(|end| due_ns <= end.saturating_add(half));
            let mut values = self.spare.pop().unwrap_or_default();
            values.clear();
            let (weight, count) = match self.cfg.blend {
                Blend::Replace | Blend::Rtc => {
                    values.extend_from_slice(new);
                    (1.0, 1)
                }
                Blend::Crossfade { steps: n } if i < n && hold_value.len() == dims => {
                    let w = (i + 1) as f32 / (n + 1) as f32;
                    trajectory_at(&old, due_ns, hold_value, &mut base);
                    blended += 1;
                    values.extend(base.iter().zip(new).map(|(o, v)| o + w * (v - o)));
                    (1.0, 1)
                }
                Blend::Crossfade { .. } => {
                    values.extend_from_slice(new);
                    (1.0, 1)
                }
                Blend::Ensemble { m } => match nearest(&old, due_ns).filter(|_| within_old) {
                    Some(prior) => {
                        trajectory_at(&old, due_ns, hold_value, &mut base);
                        let w = (-m * prior.count as f32).exp();
                        let sum = prior.weight + w;
                        blended += 1;
                        values.extend(
                            base.iter()
                                .zip(new)
                                .map(|(o, v)| (o * prior.weight + v * w) / sum),
                        );
                        (sum, prior.count + 1)
                    }
                    None => {
                        values.extend_from_slice(new);
                        (1.0, 1)
                    }
                },
            };
            self.queue.push_back(Queued {
                due_ns,
                values,
                request_id: chunk.request_id,
                weight,
                count,
            });
        }
        self.spare.extend(old.drain(..).map(|q| q.values));
        self.old = old;
        self.base = base;
        Ok(Accepted {
            dropped_past: first,
            queued: steps - first,
            blended,
        })
    }

    /// The action for the tick at `now`, or a hold. Call only while the robot runs a policy.
    pub fn tick(&mut self, now_ns: u64) -> Tick {
        if now_ns.saturating_sub(self.fed_ns) > self.cfg.watchdog_ns {
            let first = self.hold != Some(HoldReason::Watchdog);
            if first {
                self.counters.watchdog_trips += 1;
                self.spare.extend(self.queue.drain(..).map(|q| q.values));
            }
            return self.hold_tick(HoldReason::Watchdog);
        }
        let horizon = now_ns.saturating_add(self.cfg.period_ns() / 2);
        let mut taken: Option<Queued> = None;
        let mut skipped = 0;
        while self.queue.front().is_some_and(|q| q.due_ns <= horizon) {
            if let Some(passed) = taken.take() {
                skipped += 1;
                self.spare.push(passed.values);
            }
            taken = self.queue.pop_front();
        }
        match taken {
            Some(q) => {
                self.hold = None;
                self.counters.executed += 1;
                self.counters.dropped_steps += skipped as u64;
                Tick::Act {
                    values: q.values,
                    request_id: q.request_id,
                    due_ns: q.due_ns,
                    skipped,
                }
            }
            // Queued actions not yet due (a reply stamped slightly ahead of this clock) hold
            // like an empty queue: nothing is due now.
            None => self.hold_tick(HoldReason::Starved),
        }
    }

    fn hold_tick(&mut self, reason: HoldReason) -> Tick {
        if reason == HoldReason::Starved {
            self.counters.starved_ticks += 1;
        }
        let first = self.hold != Some(reason);
        self.hold = Some(reason);
        Tick::Hold { reason, first }
    }
}

/// The queued trajectory at time `t`, into `out`: linear interpolation between queued actions,
/// the first action before the queue starts, and `hold` after it ends (or when it is empty).
fn trajectory_at(old: &[Queued], t: u64, hold: &[f32], out: &mut Vec<f32>) {
    out.clear();
    let Some(last) = old.last() else {
        out.extend_from_slice(hold);
        return;
    };
    if t >= last.due_ns {
        out.extend_from_slice(hold);
        return;
    }
    let after = old.partition_point(|q| q.due_ns <= t);
    if after == 0 {
        out.extend_from_slice(&old[0].values);
        return;
    }
    let (a, b) = (&old[after - 1], &old[after]);
    let span = (b.due_ns - a.due_ns).max(1) as f32;
    let w = (t - a.due_ns) as f32 / span;
    out.extend(a.values.iter().zip(&b.values).map(|(x, y)| x + w * (y - x)));
}

/// The queued entry due nearest to `t`.
fn nearest(old: &[Queued], t: u64) -> Option<&Queued> {
    old.iter().min_by_key(|q| q.due_ns.abs_diff(t))
}
