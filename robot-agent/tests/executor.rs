//! The chunk executor on a fake clock: alignment under latency, seams within the velocity
//! limit, stale rejection, starvation hold and the watchdog.

mod common;

use common::{aloha, chunk, HZ, T0, TICK};
use robot_agent::clock::{Clock, FakeClock};
use robot_agent::executor::{Blend, ChunkExecutor, ExecutorConfig, HoldReason, Rejection, Tick};
use robot_agent::safety::{SafetyFilter, SafetyOverrides};
use schemas::messages::ActionChunk;
use std::time::Duration;

fn config(blend: Blend) -> ExecutorConfig {
    ExecutorConfig {
        dims: 14,
        rate_hz: HZ,
        blend,
        max_chunk_age_ns: 1_500_000_000,
        watchdog_ns: 3_000_000_000,
    }
}

fn act(tick: Tick) -> (Vec<f32>, u64, u64) {
    match tick {
        Tick::Act {
            values,
            request_id,
            due_ns,
            ..
        } => (values, request_id, due_ns),
        other => panic!("expected an action, got {other:?}"),
    }
}

#[test]
fn replies_are_aligned_to_now_under_0_100_and_400_ms_latency() {
    for latency_ms in [0u64, 100, 400] {
        let clock = FakeClock::new(T0);
        let mut ex = ChunkExecutor::new(config(Blend::Replace));
        ex.start_episode(0, clock.now_ns());
        // Step k carries the value k, so an executed value says which step it was.
        let c = chunk(1, T0, 64, |k| k as f32);
        clock.advance(Duration::from_millis(latency_ms));
        let accepted = ex.accept(&c, clock.now_ns(), &[0.0; 14]).unwrap();
        // Slots that ended before the reply arrived are gone: step k's slot ends at k*40+20 ms.
        let expected_dropped = (0..64).take_while(|&k| k * 40 + 20 <= latency_ms).count();
        assert_eq!(
            accepted.dropped_past, expected_dropped,
            "latency {latency_ms} ms"
        );
        let mut previous: Option<f32> = None;
        for _ in 0..20 {
            let now = clock.now_ns();
            let (values, request_id, due) = act(ex.tick(now));
            assert_eq!(request_id, 1);
            // The action executed is the one due nearest to now.
            assert!(
                due.abs_diff(now) <= TICK.as_nanos() as u64 / 2,
                "latency {latency_ms}: due {due} now {now}"
            );
            let step = values[0];
            assert_eq!((due - T0) as f64, (step as f64 * 1e9 / HZ).round());
            if let Some(p) = previous {
                assert_eq!(step, p + 1.0, "one step per tick, none skipped or repeated");
            }
            previous = Some(step);
            clock.advance(TICK);
        }
        // The first executed step is the first one kept.
        assert_eq!(previous.unwrap(), expected_dropped as f32 + 19.0);
    }
}

#[test]
fn ticks_off_the_chunk_grid_still_pick_the_nearest_step() {
    let clock = FakeClock::new(T0 + 13_000_000);
    let mut ex = ChunkExecutor::new(config(Blend::Replace));
    ex.start_episode(0, clock.now_ns());
    ex.accept(&chunk(1, T0, 64, |k| k as f32), clock.now_ns(), &[0.0; 14])
        .unwrap();
    let (v, _, _) = act(ex.tick(clock.now_ns()));
    assert_eq!(v[0], 0.0);
    // A late tick (loop overrun of 2.5 periods) skips the steps it missed, counted.
    clock.advance(Duration::from_millis(140));
    let t = ex.tick(clock.now_ns());
    match t {
        Tick::Act {
            values, skipped, ..
        } => {
            assert_eq!(values[0], 4.0);
            assert_eq!(skipped, 3);
        }
        other => panic!("{other:?}"),
    }
    assert_eq!(ex.counters().dropped_steps, 3);
}

/// Runs two overlapping chunks through executor + safety filter and returns the commands.
fn seam_run(blend: Blend, with_filter: bool) -> (Vec<f32>, f32) {
    let e = aloha();
    let filter = SafetyFilter::new(&e, &SafetyOverrides::default(), HZ).unwrap();
    let max_step = filter.max_step(0);
    let home = filter.home();
    let clock = FakeClock::new(T0);
    let mut ex = ChunkExecutor::new(config(blend));
    ex.start_episode(0, clock.now_ns());
    // Joint 0 follows a slow ramp; the second chunk (a different "mode" of the policy) is
    // 0.25 rad away from the first everywhere: far more than one tick's allowed 0.06 rad.
    let mut first = chunk(1, T0, 64, |k| 0.002 * k as f32);
    let mut second = chunk(2, T0 + 30 * 40_000_000, 64, |k| {
        0.002 * (k + 30) as f32 + 0.25
    });
    for c in [&mut first, &mut second] {
        for (i, v) in c.values.iter_mut().enumerate() {
            if i % 14 != 0 {
                *v = home[i % 14];
            }
        }
    }
    ex.accept(&first, clock.now_ns(), &home).unwrap();
    let mut last = home.clone();
    let (mut out, mut iv) = (Vec::new(), Vec::new());
    let mut trace = Vec::new();
    for tick in 0..70 {
        if tick == 34 {
            // The second chunk's observation was at tick 30; it arrives 160 ms later.
            let a = ex.accept(&second, clock.now_ns(), &last).unwrap();
            assert_eq!(a.dropped_past, 4);
        }
        let target = match ex.tick(clock.now_ns()) {
            Tick::Act { values, .. } => values,
            Tick::Hold { .. } => last.clone(),
        };
        if with_filter {
            filter
                .apply(&target, &last, &last, &mut out, &mut iv)
                .unwrap();
            last.clone_from(&out);
        } else {
            last = target;
        }
        trace.push(last[0]);
        clock.advance(TICK);
    }
    (trace, max_step)
}

fn largest_jump(trace: &[f32]) -> f32 {
    trace
        .windows(2)
        .map(|w| (w[1] - w[0]).abs())
        .fold(0.0, f32::max)
}

#[test]
fn no_jump_at_a_seam_exceeds_the_velocity_limit() {
    // Replace alone jumps 0.25 rad at the seam; the filter caps every tick at velocity * dt.
    let (raw, max_step) = seam_run(Blend::Replace, false);
    assert!(
        largest_jump(&raw) > 0.2,
        "the test needs a real discontinuity: {}",
        largest_jump(&raw)
    );
    for blend in [
        Blend::Replace,
        Blend::Crossfade { steps: 8 },
        Blend::Ensemble { m: 0.01 },
    ] {
        let (filtered, _) = seam_run(blend, true);
        assert!(
            largest_jump(&filtered) <= max_step * (1.0 + 1e-5),
            "{blend:?}: {}",
            largest_jump(&filtered)
        );
    }
    // A crossfade over 8 steps spreads the seam by itself, before any filtering: 0.25 / 9 per
    // step plus the ramp's own slope.
    let (crossfade, _) = seam_run(Blend::Crossfade { steps: 8 }, false);
    assert!(
        largest_jump(&crossfade) < 0.035,
        "{}",
        largest_jump(&crossfade)
    );
    assert!(largest_jump(&crossfade) <= max_step);
    // And the crossfade ends on the new chunk.
    let end = *crossfade.last().unwrap();
    assert!((end - (0.002 * 69.0 + 0.25)).abs() < 1e-5, "{end}");
}

#[test]
fn ensembling_weights_older_predictions_as_act_does() {
    let clock = FakeClock::new(T0);
    let mut ex = ChunkExecutor::new(config(Blend::Ensemble { m: 0.01 }));
    ex.start_episode(0, clock.now_ns());
    ex.accept(&chunk(1, T0, 64, |_| 1.0), clock.now_ns(), &[0.0; 14])
        .unwrap();
    ex.accept(&chunk(2, T0, 64, |_| 2.0), clock.now_ns(), &[0.0; 14])
        .unwrap();
    ex.accept(&chunk(3, T0, 64, |_| 4.0), clock.now_ns(), &[0.0; 14])
        .unwrap();
    let (v, request_id, _) = act(ex.tick(clock.now_ns()));
    let w = |i: f32| (-0.01 * i).exp();
    let expected = (w(0.0) * 1.0 + w(1.0) * 2.0 + w(2.0) * 4.0) / (w(0.0) + w(1.0) + w(2.0));
    assert!((v[3] - expected).abs() < 1e-5, "{} vs {expected}", v[3]);
    assert_eq!(request_id, 3);
}

#[test]
fn stale_replies_are_rejected_and_counted() {
    let clock = FakeClock::new(T0);
    let mut ex = ChunkExecutor::new(config(Blend::Replace));
    ex.start_episode(2, clock.now_ns());
    ex.set_instruction(5);
    let ok = |c: ActionChunk| ActionChunk {
        episode_id: 2,
        instruction_id: 5,
        ..c
    };
    clock.advance(Duration::from_millis(1600));
    let too_old = ok(chunk(1, T0, 64, |_| 0.0));
    assert!(matches!(
        ex.accept(&too_old, clock.now_ns(), &[0.0; 14]),
        Err(Rejection::TooOld { .. })
    ));
    let now = clock.now_ns();
    let earlier_episode = ActionChunk {
        episode_id: 1,
        ..ok(chunk(2, now, 64, |_| 0.0))
    };
    assert_eq!(
        ex.accept(&earlier_episode, now, &[0.0; 14]).unwrap_err(),
        Rejection::StaleEpisode { got: 1, current: 2 }
    );
    let earlier_instruction = ActionChunk {
        instruction_id: 4,
        ..ok(chunk(3, now, 64, |_| 0.0))
    };
    assert_eq!(
        ex.accept(&earlier_instruction, now, &[0.0; 14])
            .unwrap_err()
            .reason(),
        "stale_instruction"
    );
    let wrong_rate = ActionChunk {
        control_hz: 50.0,
        ..ok(chunk(4, now, 64, |_| 0.0))
    };
    assert_eq!(
        ex.accept(&wrong_rate, now, &[0.0; 14])
            .unwrap_err()
            .reason(),
        "rate_mismatch"
    );
    let all_past = ok(chunk(5, now - 1_000_000_000, 10, |_| 0.0));
    assert_eq!(
        ex.accept(&all_past, now, &[0.0; 14]).unwrap_err().reason(),
        "all_past"
    );
    assert_eq!(ex.counters().rejected, 5);
    assert_eq!(ex.depth(), 0);
    // A fresh chunk for the current context is accepted; a new instruction keeps the queue.
    ex.accept(&ok(chunk(6, now, 64, |_| 0.5)), now, &[0.0; 14])
        .unwrap();
    ex.set_instruction(6);
    assert_eq!(ex.depth(), 64);
    assert_eq!(
        ex.accept(&ok(chunk(7, now, 64, |_| 0.0)), now, &[0.0; 14])
            .unwrap_err()
            .reason(),
        "stale_instruction"
    );
    assert_eq!(
        act(ex.tick(now)).1,
        6,
        "the old chunk plays on while the new instruction propagates"
    );
}

#[test]
fn an_empty_queue_holds_and_counts_starved_ticks() {
    let clock = FakeClock::new(T0);
    let mut ex = ChunkExecutor::new(config(Blend::Replace));
    ex.start_episode(0, clock.now_ns());
    ex.accept(&chunk(1, T0, 5, |k| k as f32), clock.now_ns(), &[0.0; 14])
        .unwrap();
    for _ in 0..5 {
        act(ex.tick(clock.now_ns()));
        clock.advance(TICK);
    }
    assert_eq!(
        ex.tick(clock.now_ns()),
        Tick::Hold {
            reason: HoldReason::Starved,
            first: true
        }
    );
    clock.advance(TICK);
    assert_eq!(
        ex.tick(clock.now_ns()),
        Tick::Hold {
            reason: HoldReason::Starved,
            first: false
        }
    );
    assert_eq!(ex.counters().starved_ticks, 2);
    assert_eq!(ex.remaining_ns(clock.now_ns()), 0);
    // A new chunk ends the starvation.
    ex.accept(
        &chunk(2, clock.now_ns(), 5, |_| 9.0),
        clock.now_ns(),
        &[0.0; 14],
    )
    .unwrap();
    assert_eq!(act(ex.tick(clock.now_ns())).0[0], 9.0);
}

#[test]
fn the_watchdog_holds_and_trips_once_until_a_chunk_arrives() {
    let clock = FakeClock::new(T0);
    let mut ex = ChunkExecutor::new(ExecutorConfig {
        watchdog_ns: 1_000_000_000,
        ..config(Blend::Replace)
    });
    ex.start_episode(0, clock.now_ns());
    // A long chunk would still have actions after the watchdog limit.
    ex.accept(&chunk(1, T0, 64, |k| k as f32), clock.now_ns(), &[0.0; 14])
        .unwrap();
    for _ in 0..25 {
        act(ex.tick(clock.now_ns()));
        clock.advance(TICK);
    }
    clock.advance(TICK);
    assert_eq!(
        ex.tick(clock.now_ns()),
        Tick::Hold {
            reason: HoldReason::Watchdog,
            first: true
        }
    );
    assert_eq!(ex.depth(), 0, "the watchdog drops what was queued");
    clock.advance(TICK);
    assert_eq!(
        ex.tick(clock.now_ns()),
        Tick::Hold {
            reason: HoldReason::Watchdog,
            first: false
        }
    );
    assert_eq!(ex.counters().watchdog_trips, 1);
    ex.accept(
        &chunk(2, clock.now_ns(), 64, |_| 3.0),
        clock.now_ns(),
        &[0.0; 14],
    )
    .unwrap();
    assert_eq!(act(ex.tick(clock.now_ns())).0[0], 3.0);
}

#[test]
fn rtc_plays_the_committed_prefix_untouched_then_the_new_chunk_unblended() {
    let clock = FakeClock::new(T0);
    let mut ex = ChunkExecutor::new(config(Blend::Rtc));
    ex.start_episode(0, clock.now_ns());
    // The old chunk: step k is 100 + k.
    ex.accept(&chunk(1, T0, 64, |k| 100.0 + k as f32), T0, &[0.0; 14])
        .unwrap();
    for _ in 0..10 {
        act(ex.tick(clock.now_ns()));
        clock.advance(TICK);
    }
    // A request observed now (tick 10 of the old chunk) carries the queue as its prefix, on its
    // own tick grid: prefix step j is old step 10 + j.
    let stamp = clock.now_ns();
    let mut prefix = Vec::new();
    let steps = ex.prefix_into(stamp, &mut prefix);
    assert_eq!(steps, 54);
    assert_eq!(prefix.len(), 54 * 14);
    assert_eq!((prefix[0], prefix[14 * 53]), (110.0, 163.0));
    // The reply commits 5 ticks and arrives after 3: its step 0 is for tick 5 (value -k marks
    // the new chunk's steps).
    let reply = ActionChunk {
        first_tick: 5,
        ..chunk(2, stamp, 59, |k| -(k as f32))
    };
    clock.advance(TICK * 3);
    let a = ex.accept(&reply, clock.now_ns(), &[0.0; 14]).unwrap();
    assert_eq!((a.dropped_past, a.blended), (0, 0));
    let mut played = Vec::new();
    for _ in 0..6 {
        let (v, request_id, _) = act(ex.tick(clock.now_ns()));
        played.push((v[0], request_id));
        clock.advance(TICK);
    }
    // Ticks 3 and 4 of the request are the old queue (old steps 13, 14), exactly; then the new
    // chunk from its own first step, exactly (no blend).
    assert_eq!(
        played,
        vec![
            (113.0, 1),
            (114.0, 1),
            (0.0, 2),
            (-1.0, 2),
            (-2.0, 2),
            (-3.0, 2)
        ]
    );
}

#[test]
fn rtc_replies_that_arrive_late_switch_at_now_and_stale_ones_are_still_rejected() {
    let clock = FakeClock::new(T0);
    let mut ex = ChunkExecutor::new(config(Blend::Rtc));
    ex.start_episode(0, clock.now_ns());
    ex.set_instruction(2);
    let ok = |c: ActionChunk| ActionChunk {
        instruction_id: 2,
        ..c
    };
    ex.accept(&ok(chunk(1, T0, 64, |k| 100.0 + k as f32)), T0, &[0.0; 14])
        .unwrap();
    // Committed 2 ticks, but the reply comes 6 ticks later: its steps 0..3 (ticks 2..5) have
    // passed and are dropped; tick 6 is its step 4.
    let reply = ActionChunk {
        first_tick: 2,
        ..ok(chunk(2, T0, 62, |k| -(k as f32)))
    };
    clock.advance(TICK * 6);
    let a = ex.accept(&reply, clock.now_ns(), &[0.0; 14]).unwrap();
    assert_eq!(a.dropped_past, 4);
    assert_eq!(act(ex.tick(clock.now_ns())).0[0], -4.0);
    let stale = ActionChunk {
        first_tick: 2,
        instruction_id: 1,
        ..chunk(3, clock.now_ns(), 62, |_| 0.0)
    };
    assert_eq!(
        ex.accept(&stale, clock.now_ns(), &[0.0; 14])
            .unwrap_err()
            .reason(),
        "stale_instruction"
    );
    let misaligned = ActionChunk {
        control_hz: 50.0,
        ..ok(chunk(4, clock.now_ns(), 62, |_| 0.0))
    };
    assert_eq!(
        ex.accept(&misaligned, clock.now_ns(), &[0.0; 14])
            .unwrap_err()
            .reason(),
        "rate_mismatch"
    );
}
