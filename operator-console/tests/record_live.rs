//! A live session over real Zenoh recorded and read back: one channel per key with the key's
//! schema, every message byte-identical and decodable from the file's own schema, indexes and
//! summary present, session metadata filled from the messages, bad samples counted.

mod record_common;

use std::collections::{BTreeMap, HashMap};

use operator_console::record::reader::{read_all, End, FileRecord};
use operator_console::record::{metadata_names, RecordOptions, Recorder};
use prost_reflect::ReflectMessage;
use record_common::*;
use schemas::transport::free_local_port;
use zenoh::Wait;

#[test]
fn live_session_is_recorded_and_reads_back() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("session.mcap");
    let port = free_local_port().unwrap();
    let agent = peer(Some(port), &[]);
    let console = peer(None, &[port]);

    let mut options = RecordOptions::new(ROBOT, &file);
    options.metadata.insert("config".into(), "test".into());
    let recorder = Recorder::start(&console, options).unwrap();

    let samples = session_messages(3);
    let pubs = publishers(&agent, &samples);
    let before = schemas::time::now_ns();
    for s in &samples {
        publish(&pubs, s);
    }
    // Bad input is counted, never written: a wrong encoding and a key outside the system.
    agent
        .put(keys_joint_state(), b"not protobuf".to_vec())
        .encoding(zenoh::bytes::Encoding::TEXT_PLAIN)
        .wait()
        .unwrap();
    agent
        .put(format!("rdt/{ROBOT}/no_such_topic"), vec![1, 2, 3])
        .wait()
        .unwrap();
    let n = samples.len() as u64;
    assert!(
        wait_until(10, || recorder.stats().messages >= n),
        "{:?}",
        recorder.stats()
    );
    // A message the console sent on another path, recorded through the API (after the
    // published ones, so the order on its topic is known).
    let sent = samples
        .iter()
        .find(|s| s.type_name == "rdt.Instruction")
        .unwrap();
    recorder
        .record_sent(&sent.key, &sent.payload, None)
        .unwrap();
    let expected = samples.len() as u64 + 1;
    assert!(
        wait_until(10, || recorder.stats().messages >= expected
            && recorder.stats().rejected_total() >= 2),
        "recorder stats: {:?}",
        recorder.stats()
    );
    let summary = recorder.stop().unwrap();
    let after = schemas::time::now_ns();
    assert_eq!(summary.stats.messages, expected);
    assert_eq!(summary.stats.dropped, 0);
    assert_eq!(summary.stats.rejected.get("wrong_encoding"), Some(&1));
    assert_eq!(summary.stats.rejected.get("unknown_key"), Some(&1));
    assert_eq!(summary.written.messages, expected);

    // Read back with the tolerant reader: complete, every message as it was published.
    let (records, end) = read_all(&file).unwrap();
    assert_eq!(end, End::Complete);
    let mut by_topic: HashMap<String, Vec<mcap::Message<'static>>> = HashMap::new();
    let mut metadata = BTreeMap::new();
    for r in records {
        match r {
            FileRecord::Message(m) => by_topic.entry(m.channel.topic.clone()).or_default().push(m),
            FileRecord::Metadata(md) => {
                metadata.insert(md.name, md.metadata);
            }
        }
    }
    let mut expected_by_topic: HashMap<String, Vec<&WireSample>> = HashMap::new();
    for s in &samples {
        expected_by_topic.entry(s.key.clone()).or_default().push(s);
    }
    expected_by_topic.get_mut(&sent.key).unwrap().push(sent);
    assert_eq!(
        by_topic.len(),
        expected_by_topic.len(),
        "one channel per key"
    );
    for (topic, want) in &expected_by_topic {
        let got = &by_topic[topic];
        assert_eq!(got.len(), want.len(), "{topic}");
        for (m, s) in got.iter().zip(want) {
            let schema = m
                .channel
                .schema
                .as_ref()
                .expect("every channel has a schema");
            assert_eq!(schema.name, s.type_name, "{topic}");
            assert_eq!(m.channel.message_encoding, "protobuf");
            assert_eq!(m.data.as_ref(), s.payload.as_slice(), "{topic} bytes");
            assert!(
                before <= m.log_time && m.log_time <= after,
                "log time is receive time"
            );
            assert_eq!(
                m.publish_time, s.stamp_ns,
                "{topic}: publish time is the header stamp"
            );
            assert_eq!(
                u64::from(m.sequence),
                s.seq,
                "{topic}: sequence is the header's"
            );
            let decoded = decode_with_file_schema(schema, &m.data);
            assert_eq!(decoded.descriptor().full_name(), s.type_name);
        }
    }

    // Summary section and indexes, as a seeking reader sees them.
    let bytes = std::fs::read(&file).unwrap();
    let mcap_summary = mcap::Summary::read(&bytes)
        .unwrap()
        .expect("summary section");
    let stats = mcap_summary.stats.as_ref().unwrap();
    assert_eq!(stats.message_count, expected);
    assert_eq!(stats.channel_count as usize, expected_by_topic.len());
    assert!(!mcap_summary.chunk_indexes.is_empty());
    for chunk in &mcap_summary.chunk_indexes {
        assert_eq!(chunk.compression, "zstd");
        assert!(!chunk.message_index_offsets.is_empty(), "message indexes");
        let indexes = mcap_summary.read_message_indexes(&bytes, chunk).unwrap();
        assert!(indexes.values().map(Vec::len).sum::<usize>() > 0);
    }
    let mut indexed = mcap::sans_io::IndexedReader::new_with_options(
        &mcap_summary,
        mcap::sans_io::IndexedReaderOptions::new().include_topics([keys_joint_state()]),
    )
    .unwrap();
    let mut joint_states = 0;
    while let Some(ev) = indexed.next_event() {
        match ev.unwrap() {
            mcap::sans_io::IndexedReadEvent::ReadChunkRequest { offset, length } => indexed
                .insert_chunk_record_data(offset, &bytes[offset as usize..][..length])
                .unwrap(),
            mcap::sans_io::IndexedReadEvent::Message { .. } => joint_states += 1,
        }
    }
    assert_eq!(joint_states, 3, "indexed read of one topic");

    // Session metadata: options, then what the messages said.
    let session = &metadata[metadata_names::SESSION];
    assert_eq!(session["robot"], ROBOT);
    assert_eq!(session["config"], "test");
    assert!(session["start_time_ns"].parse::<u64>().unwrap() <= before);
    let robot = &metadata[metadata_names::ROBOT];
    assert_eq!(robot["embodiment"], "agilex_aloha");
    let policy = &metadata[&format!("{}{SERVICE}", metadata_names::POLICY_PREFIX)];
    assert_eq!(policy["model_id"], "rdt-170m");
    assert_eq!(policy["trained"], "false");
    let instructions = &metadata[metadata_names::INSTRUCTIONS];
    assert_eq!(instructions["2"], "pour water, take 2");
    let recording = &metadata[metadata_names::RECORDING];
    assert_eq!(recording["messages"], expected.to_string());
    assert_eq!(recording["dropped"], "0");
    assert_eq!(recording["rejected.wrong_encoding"], "1");
}

fn keys_joint_state() -> String {
    schemas::keys::joint_state(ROBOT).unwrap()
}

#[test]
fn a_full_queue_drops_and_counts_instead_of_blocking() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("tiny-queue.mcap");
    let mut options = RecordOptions::new(ROBOT, &file);
    // A queue of 4 messages / 1 MB cannot keep up with thousands of camera frames offered in a
    // tight loop: offering is a copy, writing is compression and a file write, so the queue
    // overflows however the two threads are scheduled (42 frames alone could all drain in time).
    options.queue_messages = 4;
    options.queue_bytes = 1 << 20;
    let recorder = Recorder::start_detached(options).unwrap();
    let one_round: Vec<WireSample> = session_messages(14)
        .into_iter()
        .filter(|s| s.type_name == "foxglove.CompressedImage")
        .collect();
    let frames: Vec<&WireSample> = (0..100).flat_map(|_| one_round.iter()).collect();
    let mut refused = 0;
    for s in &frames {
        if recorder
            .record_sent(&s.key, &s.payload, s.attachment.as_deref())
            .is_err()
        {
            refused += 1;
        }
    }
    let summary = recorder.stop().unwrap();
    let s = summary.stats;
    assert_eq!(s.received, frames.len() as u64);
    assert_eq!(s.messages + s.dropped, frames.len() as u64, "{s:?}");
    assert_eq!(s.dropped, refused);
    // Had offering waited for the disk, nothing would have been dropped.
    assert!(s.dropped > 0, "a 4-message queue must overflow: {s:?}");
    let (records, end) = read_all(&file).unwrap();
    assert_eq!(end, End::Complete);
    let messages = records
        .iter()
        .filter(|r| matches!(r, FileRecord::Message(_)))
        .count() as u64;
    assert_eq!(messages, s.messages);
}
