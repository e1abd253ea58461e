//! The independent reader: Python's official `mcap` + `mcap-protobuf-support` decode every
//! message of a live recording with nothing but the file.

mod record_common;

use std::collections::BTreeMap;

use operator_console::record::{RecordOptions, Recorder};
use record_common::*;
use schemas::transport::free_local_port;

#[test]
fn python_mcap_reader_decodes_every_message_from_the_file_alone() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("for-python.mcap");
    let port = free_local_port().unwrap();
    let agent = peer(Some(port), &[]);
    let console = peer(None, &[port]);
    let recorder = Recorder::start(&console, RecordOptions::new(ROBOT, &file)).unwrap();
    let samples = session_messages(2);
    let pubs = publishers(&agent, &samples);
    for s in &samples {
        publish(&pubs, s);
    }
    let n = samples.len() as u64;
    assert!(wait_until(10, || recorder.stats().messages >= n));
    recorder.stop().unwrap();

    let Some(report) = python_read(&file) else {
        return;
    };
    let mut expected: BTreeMap<String, (&str, u64)> = BTreeMap::new();
    for s in &samples {
        expected.entry(s.key.clone()).or_insert((s.type_name, 0)).1 += 1;
    }
    assert_eq!(report["messages"], n, "{report}");
    assert_eq!(report["summary_message_count"], n);
    let topics = report["topics"].as_object().unwrap();
    assert_eq!(topics.len(), expected.len());
    for (topic, (type_name, count)) in &expected {
        assert_eq!(topics[topic]["type"], *type_name, "{topic}");
        assert_eq!(topics[topic]["count"], *count, "{topic}");
    }
    assert_eq!(
        report["metadata"]["rdt.robot"]["embodiment"],
        "agilex_aloha"
    );
}
