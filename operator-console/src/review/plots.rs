//! `review --plot DIR`: the session's PNG plots, drawn with [`crate::plot`].

use std::path::{Path, PathBuf};

use crate::plot::{self, Canvas, Rect, Series};

use super::accumulate::{seconds_since, JointSeries, Sample};
use super::seams::{self, Command, SeamReport};
use super::ReviewError;

/// Plot files written by `review --plot`.
pub const JOINTS_PNG: &str = "joints.png";
pub const ROUND_TRIP_PNG: &str = "round_trip.png";
pub const QUEUE_DEPTH_PNG: &str = "queue_depth.png";
pub const SEAMS_PNG: &str = "seams.png";

/// Writes the four plots into `dir` (created if missing); times are seconds since `start_ns`.
pub fn write(
    joints: &[JointSeries],
    queue_depth: &[Sample],
    rtt_ms: &[f64],
    seams: (&[Command], &SeamReport),
    start_ns: u64,
    dir: &Path,
) -> Result<Vec<PathBuf>, ReviewError> {
    std::fs::create_dir_all(dir).map_err(|source| ReviewError::PlotDir {
        path: dir.to_path_buf(),
        source,
    })?;
    let secs = |samples: &[Sample]| -> Vec<(f64, f64)> {
        samples
            .iter()
            .map(|s| ((s.t_ns as f64 - start_ns as f64) * 1e-9, s.value))
            .collect()
    };
    let mut written = Vec::new();

    // Commanded vs measured, one panel per joint, two columns (the two arms of a bimanual robot).
    let cols = if joints.len() > 1 { 2 } else { 1 };
    let rows = joints.len().div_ceil(cols).max(1);
    let (pw, ph) = (560, 170);
    let mut c = Canvas::new((pw * cols) as u32, (ph * rows) as u32, plot::WHITE);
    for (i, joint) in joints.iter().enumerate() {
        let area = Rect {
            x: ((i % cols) * pw) as i32,
            y: ((i / cols) * ph) as i32,
            w: pw as i32,
            h: ph as i32,
        };
        let measured = secs(&joint.measured);
        let commanded = secs(&joint.commanded);
        plot::line_chart(
            &mut c,
            area,
            &joint.name,
            "TIME S",
            &[
                Series {
                    label: "MEASURED",
                    color: plot::BLUE,
                    points: &measured,
                },
                Series {
                    label: "COMMANDED",
                    color: plot::ORANGE,
                    points: &commanded,
                },
            ],
        );
    }
    if joints.is_empty() {
        plot::line_chart(
            &mut c,
            Rect {
                x: 0,
                y: 0,
                w: pw as i32,
                h: ph as i32,
            },
            "JOINTS",
            "TIME S",
            &[],
        );
    }
    let p = dir.join(JOINTS_PNG);
    c.save_png(&p)?;
    written.push(p);

    let mut c = Canvas::new(640, 360, plot::WHITE);
    plot::histogram(
        &mut c,
        Rect {
            x: 0,
            y: 0,
            w: 640,
            h: 360,
        },
        &format!("CHUNK ROUND TRIP ({} CHUNKS)", rtt_ms.len()),
        "MS",
        rtt_ms,
        30,
    );
    let p = dir.join(ROUND_TRIP_PNG);
    c.save_png(&p)?;
    written.push(p);

    let depth: Vec<(f64, f64)> = queue_depth
        .iter()
        .map(|s| (seconds_since(start_ns, s.t_ns), s.value))
        .collect();
    let mut c = Canvas::new(800, 300, plot::WHITE);
    plot::line_chart(
        &mut c,
        Rect {
            x: 0,
            y: 0,
            w: 800,
            h: 300,
        },
        "ACTION QUEUE DEPTH",
        "TIME S",
        &[Series {
            label: "QUEUED ACTIONS",
            color: plot::GREEN,
            points: &depth,
        }],
    );
    let p = dir.join(QUEUE_DEPTH_PNG);
    c.save_png(&p)?;
    written.push(p);

    let p = dir.join(SEAMS_PNG);
    seams_plot(seams.0, seams.1, start_ns).save_png(&p)?;
    written.push(p);
    Ok(written)
}

/// Per tick the largest |jerk| and |step| over the revolute joints, chunk switches in red.
pub fn seams_plot(commands: &[Command], report: &SeamReport, start_ns: u64) -> Canvas {
    let t = |ns: u64| seconds_since(start_ns, ns);
    let jerk: Vec<(f64, f64)> = seams::jerk_series(commands, report.period_s)
        .into_iter()
        .map(|(ns, v)| (t(ns), v))
        .collect();
    let step: Vec<(f64, f64)> = commands
        .windows(2)
        .filter(|w| w[0].chunk != 0 && w[1].chunk != 0)
        .map(|w| {
            let d = w[0]
                .positions
                .iter()
                .zip(&w[1].positions)
                .map(|(a, b)| (b - a).abs())
                .fold(0.0, f64::max);
            (t(w[1].t_ns), d)
        })
        .collect();
    let marks: Vec<f64> = report.seams.iter().map(|s| t(s.t_ns)).collect();
    let summary = report.summary();
    let ratio = summary
        .jerk_p99_ratio
        .map_or_else(|| "-".into(), |r| format!("{r:.2}"));
    let mut c = Canvas::new(900, 520, plot::WHITE);
    plot::marked_line_chart(
        &mut c,
        Rect {
            x: 0,
            y: 0,
            w: 900,
            h: 260,
        },
        &format!(
            "LARGEST ABS JERK RAD PER S CUBED ({} SWITCHES IN RED, SEAM P99 / INSIDE P99 {ratio})",
            summary.switches
        ),
        "TIME S",
        &[Series {
            label: "JERK",
            color: plot::BLUE,
            points: &jerk,
        }],
        &marks,
    );
    plot::marked_line_chart(
        &mut c,
        Rect {
            x: 0,
            y: 260,
            w: 900,
            h: 260,
        },
        "LARGEST ABS STEP RAD PER TICK",
        "TIME S",
        &[Series {
            label: "STEP",
            color: plot::ORANGE,
            points: &step,
        }],
        &marks,
    );
    c
}
