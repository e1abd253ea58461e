//! The review as text: what `operator-console review FILE` prints.

use std::fmt;

use crate::record::metadata_names;

use super::report::{Review, Spread};

fn spread(s: &Option<Spread>) -> String {
    match s {
        Some(s) => format!(
            "p50 {:.1}  p95 {:.1}  max {:.1} ms (n={})",
            s.p50, s.p95, s.max, s.n
        ),
        None => "-".into(),
    }
}

impl fmt::Display for Review {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(f, "file      {}", self.file.display())?;
        match &self.cut {
            None => writeln!(f, "state     complete")?,
            Some(c) => writeln!(f, "state     CUT {c} (run `operator-console repair`)")?,
        }
        writeln!(
            f,
            "duration  {:.1} s, {} messages",
            self.duration_s, self.messages
        )?;
        for (name, m) in &self.metadata {
            if name == metadata_names::INSTRUCTIONS {
                continue;
            }
            let fields: Vec<String> = m.iter().map(|(k, v)| format!("{k}={v}")).collect();
            writeln!(f, "meta      {name}: {}", fields.join(" "))?;
        }
        writeln!(f)?;
        writeln!(
            f,
            "{:<34} {:<26} {:>8} {:>9} {:>10} {:>6}",
            "topic", "type", "count", "rate Hz", "MB", "gaps"
        )?;
        for t in &self.topics {
            writeln!(
                f,
                "{:<34} {:<26} {:>8} {:>9.2} {:>10.2} {:>6}{}",
                t.topic,
                t.type_name,
                t.count,
                t.rate_hz,
                t.bytes as f64 / 1e6,
                t.sequence_gaps,
                if t.decode_errors > 0 {
                    format!("  {} undecodable", t.decode_errors)
                } else {
                    String::new()
                }
            )?;
        }
        writeln!(f)?;
        writeln!(f, "instructions sent ({})", self.instructions.len())?;
        for i in &self.instructions {
            writeln!(f, "  {:>8.2} s  {} {:?}", i.t_s, i.what, i.detail)?;
        }
        if !self.agent_instructions.is_empty() {
            writeln!(
                f,
                "instructions taken by the agent ({})",
                self.agent_instructions.len()
            )?;
            for i in &self.agent_instructions {
                writeln!(f, "  {:>8.2} s  {} {:?}", i.t_s, i.what, i.detail)?;
            }
        }
        if !self.controls.is_empty() {
            writeln!(f, "controls ({})", self.controls.len())?;
            for c in &self.controls {
                writeln!(f, "  {:>8.2} s  {}", c.t_s, c.what)?;
            }
        }
        writeln!(f)?;
        let c = &self.chunks;
        writeln!(
            f,
            "chunks    {} recorded ({} accepted, {} rejected by the agent)",
            c.count, c.agent_chunks_accepted, c.agent_chunks_rejected
        )?;
        writeln!(
            f,
            "  round trip  {}{}",
            spread(&c.round_trip_ms),
            if c.round_trip_source.is_empty() {
                String::new()
            } else {
                format!(" [{}]", c.round_trip_source.join(", "))
            }
        )?;
        writeln!(f, "  service     {}", spread(&c.service_ms))?;
        writeln!(f, "  transport   {}", spread(&c.transport_ms))?;
        if c.without_round_trip > 0 {
            writeln!(
                f,
                "  {} chunks without a usable round trip",
                c.without_round_trip
            )?;
        }
        if let (Some(p50), Some(p95)) = (c.agent_rtt_p50_ms, c.agent_rtt_p95_ms) {
            writeln!(
                f,
                "  agent's last status: rtt p50 {p50:.1} ms, p95 {p95:.1} ms"
            )?;
        }
        writeln!(
            f,
            "ticks     {} ({} starved)",
            self.ticks, self.starved_ticks
        )?;
        let seams = self.seams.summary();
        let tail = |t: Option<super::seams::Tail>, unit: &str| match t {
            Some(t) => format!(
                "p50 {:.3} p99 {:.3} max {:.3} {unit} (n={})",
                t.p50, t.p99, t.max, t.n
            ),
            None => "-".into(),
        };
        writeln!(
            f,
            "seams     {} chunk switches, +-{} ticks each; jerk p99 seam / inside chunks {}",
            seams.switches,
            self.seams.window_ticks,
            seams
                .jerk_p99_ratio
                .map_or_else(|| "-".into(), |r| format!("{r:.2}"))
        )?;
        writeln!(
            f,
            "  seam jerk      {}",
            tail(seams.seam_jerk_rad_s3, "rad/s^3")
        )?;
        writeln!(
            f,
            "  inside jerk    {}",
            tail(seams.within_jerk_rad_s3, "rad/s^3")
        )?;
        writeln!(f, "  seam step      {}", tail(seams.seam_step_rad, "rad"))?;
        writeln!(f, "  inside step    {}", tail(seams.within_step_rad, "rad"))?;
        let s = &self.safety;
        writeln!(
            f,
            "safety    {} interventions, {} clamped commands, {} safety events",
            s.interventions,
            s.clamped_commands,
            s.safety_events.len()
        )?;
        for e in s.safety_events.iter().take(20) {
            writeln!(f, "  {:>8.2} s  {} {}", e.t_s, e.what, e.detail)?;
        }
        if s.safety_events.len() > 20 {
            writeln!(f, "  ... {} more (see --json)", s.safety_events.len() - 20)?;
        }
        if !s.events_by_kind.is_empty() {
            let kinds: Vec<String> = s
                .events_by_kind
                .iter()
                .map(|(k, n)| format!("{k}={n}"))
                .collect();
            writeln!(f, "events    {}", kinds.join(" "))?;
        }
        let d = &self.dropped;
        writeln!(
            f,
            "dropped   recorder {}, sequence gaps {}{}",
            d.recorder_dropped
                .map(|n| n.to_string())
                .unwrap_or_else(|| "unknown (file not closed)".into()),
            d.sequence_gaps,
            if d.recorder_rejected.is_empty() {
                String::new()
            } else {
                format!(", rejected {:?}", d.recorder_rejected)
            }
        )?;
        for p in &self.plots {
            writeln!(f, "plot      {}", p.display())?;
        }
        Ok(())
    }
}
