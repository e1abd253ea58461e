//! Crash safety: a file cut in the middle of a chunk reads up to the cut and repairs into a
//! complete file; a recorder killed with SIGKILL leaves its closed chunks readable.

mod record_common;

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use operator_console::record::reader::{read_all, End, FileRecord};
use operator_console::record::{metadata_names, ChunkPolicy, RecordOptions, Recorder};
use operator_console::repair::repair;
use record_common::*;
use schemas::codec;
use schemas::messages::{Header, JointState};
use schemas::transport::free_local_port;

fn messages(records: &[FileRecord]) -> Vec<&mcap::Message<'static>> {
    records
        .iter()
        .filter_map(|r| match r {
            FileRecord::Message(m) => Some(m),
            _ => None,
        })
        .collect()
}

#[test]
fn file_cut_mid_chunk_reads_to_the_cut_and_repairs() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("whole.mcap");
    let mut options = RecordOptions::new(ROBOT, &file);
    // Small chunks so the file has many.
    options.chunks = ChunkPolicy {
        max_bytes: 200_000,
        ..ChunkPolicy::default()
    };
    let recorder = Recorder::start_detached(options).unwrap();
    let samples = session_messages(12);
    for s in &samples {
        recorder
            .record_sent(&s.key, &s.payload, s.attachment.as_deref())
            .unwrap();
    }
    let total = recorder.stop().unwrap().stats.messages;
    assert_eq!(total, samples.len() as u64);
    let bytes = std::fs::read(&file).unwrap();
    let (all, end) = read_all(&file).unwrap();
    assert_eq!(end, End::Complete);
    let all = messages(&all);

    // Cut in the middle of the third-to-last chunk.
    let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
    assert!(
        summary.chunk_indexes.len() >= 4,
        "{} chunks",
        summary.chunk_indexes.len()
    );
    let victim = &summary.chunk_indexes[summary.chunk_indexes.len() - 3];
    let cut_at = (victim.chunk_start_offset + victim.chunk_length / 2) as usize;
    let whole_chunks: u64 = summary
        .chunk_indexes
        .iter()
        .filter(|c| c.chunk_start_offset + c.chunk_length <= cut_at as u64)
        .map(|c| {
            summary
                .read_message_indexes(&bytes, c)
                .unwrap()
                .values()
                .map(|v| v.len() as u64)
                .sum::<u64>()
        })
        .sum();
    let cut = dir.path().join("cut.mcap");
    std::fs::write(&cut, &bytes[..cut_at]).unwrap();

    // The tolerant reader gets everything before the cut, in order, and says where it stopped.
    let (partial, end) = read_all(&cut).unwrap();
    let End::Cut { after_bytes, .. } = end else {
        panic!("a cut file must read as cut, got {end:?}");
    };
    assert_eq!(after_bytes, cut_at as u64);
    let partial = messages(&partial);
    assert!(
        partial.len() as u64 >= whole_chunks && (partial.len() as u64) < total,
        "{} read, {whole_chunks} in whole chunks, {total} in all",
        partial.len()
    );
    for (got, want) in partial.iter().zip(&all) {
        assert_eq!(got.channel.topic, want.channel.topic);
        assert_eq!(got.log_time, want.log_time);
        assert_eq!(got.data, want.data);
    }
    assert!(
        !matches!(mcap::Summary::read(&bytes[..cut_at]), Ok(Some(_))),
        "a cut file has no readable summary"
    );

    // Repaired to a new file: complete, with summary and indexes, same messages.
    let fixed = dir.path().join("fixed.mcap");
    let report = repair(&cut, Some(&fixed)).unwrap();
    assert!(!report.was_complete);
    assert_eq!(report.messages, partial.len() as u64);
    let fixed_bytes = std::fs::read(&fixed).unwrap();
    let fixed_summary = mcap::Summary::read(&fixed_bytes).unwrap().expect("summary");
    assert_eq!(
        fixed_summary.stats.unwrap().message_count,
        partial.len() as u64
    );
    assert!(!fixed_summary.chunk_indexes.is_empty());
    let (again, end) = read_all(&fixed).unwrap();
    assert_eq!(end, End::Complete);
    let again_msgs = messages(&again);
    assert_eq!(again_msgs.len(), partial.len());
    for (got, want) in again_msgs.iter().zip(&partial) {
        assert_eq!(got.channel.topic, want.channel.topic);
        assert_eq!(got.sequence, want.sequence);
        assert_eq!(got.publish_time, want.publish_time);
        assert_eq!(got.data, want.data);
        let schema = got.channel.schema.as_ref().unwrap();
        decode_with_file_schema(schema, &got.data);
    }
    let meta: Vec<&str> = again
        .iter()
        .filter_map(|r| match r {
            FileRecord::Metadata(m) => Some(m.name.as_str()),
            _ => None,
        })
        .collect();
    assert!(meta.contains(&metadata_names::SESSION), "{meta:?}");

    // In place: the cut file itself becomes complete.
    let report = repair(&cut, None).unwrap();
    assert_eq!(report.output, cut);
    assert_eq!(read_all(&cut).unwrap().1, End::Complete);
    // Repairing a complete file changes nothing it holds.
    let report = repair(&cut, None).unwrap();
    assert!(report.was_complete);
    assert_eq!(report.messages, partial.len() as u64);
}

#[test]
fn sigkilled_recorder_leaves_a_readable_file() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("killed.mcap");
    let port = free_local_port().unwrap();
    let mut child = Command::new(env!("CARGO_BIN_EXE_operator-console"))
        .args(["record", "--robot", ROBOT, "--out"])
        .arg(&file)
        .args(["--listen", &format!("tcp/127.0.0.1:{port}")])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let agent = peer(None, &[port]);
    let key = schemas::keys::joint_state(ROBOT).unwrap();
    let template = vec![WireSample {
        key: key.clone(),
        type_name: "rdt.JointState",
        payload: Vec::new(),
        attachment: None,
        seq: 0,
        stamp_ns: 0,
    }];
    let pubs = publishers(&agent, &template);
    // 100 Hz for 2.5 s: chunks close by age every second, so about two are on disk.
    let start = Instant::now();
    let mut sent = 0u64;
    while start.elapsed() < Duration::from_millis(2500) {
        sent += 1;
        let msg = JointState {
            header: Some(Header::new(ROBOT, sent, schemas::time::now_ns())),
            names: vec!["a".into()],
            position: vec![sent as f32],
            velocity: vec![],
        };
        publish(
            &pubs,
            &WireSample {
                payload: codec::encode(&msg),
                ..template[0].clone()
            },
        );
        std::thread::sleep(Duration::from_millis(10));
    }
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();

    let (records, end) = read_all(&file).unwrap();
    assert!(matches!(end, End::Cut { .. }), "{end:?}");
    let got = messages(&records);
    assert!(
        got.len() >= 50,
        "at least the first second survives: {} of {sent}",
        got.len()
    );
    // What survived is the start of what was sent, without holes.
    for (i, m) in got.iter().enumerate() {
        assert_eq!(u64::from(m.sequence), i as u64 + 1);
    }
    let report = repair(&file, None).unwrap();
    assert_eq!(report.messages, got.len() as u64);
    let bytes = std::fs::read(&file).unwrap();
    let summary = mcap::Summary::read(&bytes)
        .unwrap()
        .expect("summary after repair");
    assert_eq!(summary.stats.unwrap().message_count, got.len() as u64);
}
