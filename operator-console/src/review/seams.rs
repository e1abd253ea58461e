//! Seam metrics: how the commanded trajectory moves where one chunk takes over from another,
//! against how it moves inside chunks.
//!
//! From the commands that reached the joints (`JointCommand`, after the safety filter, revolute
//! joints only, so every value is in rad), finite differences per joint over the nominal control
//! period: the per-tick step (rad), acceleration (rad/s^2) and jerk (rad/s^3). A *switch* is a
//! tick whose command comes from another chunk than the tick before. Its *seam window* is the
//! [`WINDOW_TICKS`] ticks either side; every difference whose stencil touches the window counts
//! for it, and the seam's value is the largest over those differences and the joints. Inside
//! chunks the same is taken over windows of the same length that touch no seam window and
//! whose stencils stay within one chunk, so both sides are maxima over equally many ticks.
//! Holds, homing and gaps in the stream (a late tick) end a run: no difference crosses them.

use schemas::stats::nearest_rank;
use serde::Serialize;

/// Ticks either side of a switch that belong to its seam window (at 25 Hz, 80 ms): every
/// difference whose stencil spans the switch touches it, and chunks that switch every 0.4 s
/// (a 400 ms round trip) still leave inside-chunk windows between their seams.
pub const WINDOW_TICKS: usize = 2;

/// One tick's command as the metrics need it.
#[derive(Debug, Clone, PartialEq)]
pub struct Command {
    pub t_ns: u64,
    /// The chunk (request id) it came from; 0 when it did not come from a chunk (hold, home).
    pub chunk: u64,
    /// Commanded positions of the joints measured, rad.
    pub positions: Vec<f64>,
}

/// The largest motion in one window.
#[derive(Debug, Clone, Copy, Default, Serialize, PartialEq)]
pub struct Motion {
    pub step_rad: f64,
    pub accel_rad_s2: f64,
    pub jerk_rad_s3: f64,
}

/// One chunk switch.
#[derive(Debug, Clone, Copy, Serialize, PartialEq)]
pub struct Seam {
    /// Log time of the first command of the new chunk.
    pub t_ns: u64,
    pub motion: Motion,
}

/// p50 / p99 / max, nearest-rank.
#[derive(Debug, Clone, Copy, Serialize, PartialEq)]
pub struct Tail {
    pub n: usize,
    pub p50: f64,
    pub p99: f64,
    pub max: f64,
}

impl Tail {
    /// `None` for no values.
    pub fn of(values: &[f64]) -> Option<Tail> {
        let mut v: Vec<f64> = values.iter().copied().filter(|x| x.is_finite()).collect();
        v.sort_by(f64::total_cmp);
        Some(Tail {
            n: v.len(),
            p50: nearest_rank(&v, 0.5)?,
            p99: nearest_rank(&v, 0.99)?,
            max: *v.last()?,
        })
    }
}

/// Seams against inside-chunk windows, per-window maxima.
#[derive(Debug, Clone, Default, Serialize, PartialEq)]
pub struct SeamReport {
    pub period_s: f64,
    pub window_ticks: usize,
    pub seams: Vec<Seam>,
    /// Windows of the same length inside chunks.
    pub within: Vec<Motion>,
}

/// The summary of a [`SeamReport`] (or of several pooled).
#[derive(Debug, Clone, Copy, Default, Serialize, PartialEq)]
pub struct SeamSummary {
    pub switches: usize,
    pub seam_step_rad: Option<Tail>,
    pub seam_jerk_rad_s3: Option<Tail>,
    pub within_step_rad: Option<Tail>,
    pub within_jerk_rad_s3: Option<Tail>,
    /// Seam jerk p99 over within-chunk jerk p99 (1 = a seam is as smooth as inside a chunk).
    pub jerk_p99_ratio: Option<f64>,
}

impl SeamReport {
    /// The metrics of a command stream at `period_s` per tick, in time order.
    pub fn of(commands: &[Command], period_s: f64) -> SeamReport {
        let mut out = SeamReport {
            period_s,
            window_ticks: WINDOW_TICKS,
            ..SeamReport::default()
        };
        if period_s.is_nan() || period_s <= 0.0 {
            return out;
        }
        let gap = (1.5 * period_s * 1e9) as u64;
        let mut start = 0;
        while start < commands.len() {
            let mut end = start + 1;
            while end < commands.len() && continues(&commands[end - 1], &commands[end], gap) {
                end += 1;
            }
            if commands[start].chunk != 0 {
                out.run(&commands[start..end]);
            }
            start = end;
        }
        out
    }

    /// A run of consecutive chunk commands.
    fn run(&mut self, run: &[Command]) {
        let dt = self.period_s;
        let w = WINDOW_TICKS;
        let n = run.len();
        let switches: Vec<usize> = (1..n)
            .filter(|&i| run[i].chunk != run[i - 1].chunk)
            .collect();
        // The motion of the differences whose stencils touch ticks [lo, hi], optionally only
        // those that stay within one chunk.
        let window = |lo: usize, hi: usize, one_chunk: bool| -> Motion {
            let mut m = Motion::default();
            for order in 1..=3 {
                if n <= order {
                    break;
                }
                for i in lo.saturating_sub(order)..=hi.min(n - order - 1) {
                    let pts = &run[i..=i + order];
                    if one_chunk && pts.iter().any(|c| c.chunk != pts[0].chunk) {
                        continue;
                    }
                    let d = difference(pts, order);
                    match order {
                        1 => m.step_rad = m.step_rad.max(d),
                        2 => m.accel_rad_s2 = m.accel_rad_s2.max(d / dt.powi(2)),
                        _ => m.jerk_rad_s3 = m.jerk_rad_s3.max(d / dt.powi(3)),
                    }
                }
            }
            m
        };
        let mut taken = vec![false; n];
        for &s in &switches {
            let (lo, hi) = (s.saturating_sub(w), (s + w - 1).min(n - 1));
            taken[lo..=hi].iter_mut().for_each(|t| *t = true);
            self.seams.push(Seam {
                t_ns: run[s].t_ns,
                motion: window(lo, hi, false),
            });
        }
        let mut i = 0;
        while i + 2 * w <= n {
            if taken[i..i + 2 * w].iter().any(|&t| t) {
                i += 1;
                continue;
            }
            self.within.push(window(i, i + 2 * w - 1, true));
            i += 2 * w;
        }
    }

    /// Seam and inside-chunk distributions.
    pub fn summary(&self) -> SeamSummary {
        summarize(&self.seams, &self.within)
    }
}

/// The summary of seams and inside-chunk windows pooled from any number of sessions.
pub fn summarize(seams: &[Seam], within: &[Motion]) -> SeamSummary {
    let seam_step: Vec<f64> = seams.iter().map(|s| s.motion.step_rad).collect();
    let seam_jerk: Vec<f64> = seams.iter().map(|s| s.motion.jerk_rad_s3).collect();
    let within_step: Vec<f64> = within.iter().map(|m| m.step_rad).collect();
    let within_jerk: Vec<f64> = within.iter().map(|m| m.jerk_rad_s3).collect();
    let seam_jerk_rad_s3 = Tail::of(&seam_jerk);
    let within_jerk_rad_s3 = Tail::of(&within_jerk);
    SeamSummary {
        switches: seams.len(),
        seam_step_rad: Tail::of(&seam_step),
        seam_jerk_rad_s3,
        within_step_rad: Tail::of(&within_step),
        within_jerk_rad_s3,
        jerk_p99_ratio: match (seam_jerk_rad_s3, within_jerk_rad_s3) {
            (Some(s), Some(w)) if w.p99 > 0.0 => Some(s.p99 / w.p99),
            _ => None,
        },
    }
}

/// Whether `b` is the tick after `a` in one run: both from chunks, no gap.
fn continues(a: &Command, b: &Command, gap_ns: u64) -> bool {
    a.chunk != 0
        && b.chunk != 0
        && b.t_ns.saturating_sub(a.t_ns) <= gap_ns
        && a.positions.len() == b.positions.len()
}

/// The largest |k-th forward difference| over the joints of `pts` (k + 1 commands), unscaled.
fn difference(pts: &[Command], order: usize) -> f64 {
    let coeffs: &[f64] = match order {
        1 => &[-1.0, 1.0],
        2 => &[1.0, -2.0, 1.0],
        _ => &[-1.0, 3.0, -3.0, 1.0],
    };
    (0..pts[0].positions.len())
        .map(|j| {
            coeffs
                .iter()
                .zip(pts)
                .map(|(c, p)| c * p.positions[j])
                .sum::<f64>()
                .abs()
        })
        .fold(0.0, f64::max)
}

/// Per tick, the largest |jerk| over the joints (rad/s^3) whose stencil starts there, for the
/// plot; runs as in [`SeamReport::of`].
pub fn jerk_series(commands: &[Command], period_s: f64) -> Vec<(u64, f64)> {
    let gap = (1.5 * period_s * 1e9) as u64;
    commands
        .windows(4)
        .filter(|w| w.windows(2).all(|p| continues(&p[0], &p[1], gap)))
        .map(|w| (w[0].t_ns, difference(w, 3) / period_s.powi(3)))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    const DT: f64 = 0.04;

    /// `n` ticks of a slow sine on two joints, chunk ids switching every `every` ticks, with
    /// `jump` rad added from the first switch on (a seam that jumps once).
    fn stream(n: usize, every: usize, jump: f64) -> Vec<Command> {
        (0..n)
            .map(|i| {
                let t = i as f64 * DT;
                let offset = if i >= every { jump } else { 0.0 };
                Command {
                    t_ns: 1_000_000_000 + (t * 1e9) as u64,
                    chunk: 1 + (i / every) as u64,
                    positions: vec![0.3 * t.sin() + offset, 0.1 * t.cos()],
                }
            })
            .collect()
    }

    #[test]
    fn a_known_jump_at_a_switch_is_found_there_and_only_there() {
        let jump = 0.05;
        let r = SeamReport::of(&stream(200, 50, jump), DT);
        assert_eq!(r.seams.len(), 3);
        let first = r.seams[0].motion;
        // A step of 0.05 rad in one tick: step 0.05 plus the sine's own (< 0.012); the largest
        // second difference of a step is the step, the largest third difference twice it.
        assert!((first.step_rad - jump).abs() < 0.013, "{first:?}");
        let expected_accel = jump / DT.powi(2);
        assert!(
            (first.accel_rad_s2 - expected_accel).abs() < 0.02 * expected_accel,
            "{first:?}"
        );
        let expected_jerk = 2.0 * jump / DT.powi(3);
        assert!(
            (first.jerk_rad_s3 - expected_jerk).abs() < 0.02 * expected_jerk,
            "{} vs {expected_jerk}",
            first.jerk_rad_s3
        );
        // The other switches carry no jump: their motion is the sine's, like inside chunks.
        let within = r.summary().within_jerk_rad_s3.unwrap();
        assert!(within.max < 1.0, "{within:?}");
        assert!(r.seams[1].motion.jerk_rad_s3 < 1.0);
        assert!(!r.within.is_empty());
        let s = r.summary();
        assert_eq!(s.switches, 3);
        assert!(s.jerk_p99_ratio.unwrap() > 100.0, "{s:?}");
        // Without the jump, seams are inside-chunk smooth.
        let smooth = SeamReport::of(&stream(200, 50, 0.0), DT).summary();
        assert!(smooth.jerk_p99_ratio.unwrap() < 2.0, "{smooth:?}");
    }

    #[test]
    fn holds_and_gaps_end_a_run() {
        let mut s = stream(60, 30, 0.2);
        // The tick of the switch is a hold: no difference crosses it, no seam is measured.
        s[30].chunk = 0;
        let r = SeamReport::of(&s, DT);
        assert!(r.seams.is_empty(), "{:?}", r.seams);
        let mut s = stream(60, 30, 0.2);
        for c in &mut s[30..] {
            c.t_ns += 1_000_000_000;
        }
        assert!(SeamReport::of(&s, DT).seams.is_empty());
    }
}
