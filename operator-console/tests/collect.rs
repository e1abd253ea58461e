//! `collect` end to end: the sim agent in expert mode through its real control loop and real
//! Zenoh, recorded by the real recorder, read back with the `mcap` crate's own reader.
#![cfg(feature = "demo")]

use std::collections::{BTreeMap, HashMap};
use std::time::Duration;

use operator_console::collect::{self, CollectOptions, EpisodeOutcome, EPISODE_METADATA};
use prost::Message as _;
use robot_agent::sim::tasks::Task;
use schemas::messages::{AgentStatus, CommandSource, JointCommand};

#[test]
fn collect_records_expert_episodes_that_read_back_as_sessions() {
    let dir = tempfile::tempdir().unwrap();
    let options = CollectOptions {
        driver: collect::Driver::Expert,
        pregrasp_jitter_m: 0.0,
        tasks: collect::parse_tasks("lift_green_right,lift_blue_left").unwrap(),
        episodes_per_task: 1,
        seed_base: 3,
        out: dir.path().to_path_buf(),
        width: 160,
        height: 120,
        time_limit: Duration::from_secs(15),
        hold: Duration::from_millis(500),
    };
    let mut seen = Vec::new();
    let records = collect::run(&options, |r| seen.push(r.file.clone())).unwrap();
    assert_eq!(seen, ["lift_green_right_s3.mcap", "lift_blue_left_s3.mcap"]);

    for r in &records {
        assert_eq!(r.outcome, EpisodeOutcome::Success, "{r:?}");
        let bytes = std::fs::read(dir.path().join(&r.file)).unwrap();

        // Topics: what `operator-console record` writes for a live robot.
        let mut by_topic: HashMap<String, Vec<Vec<u8>>> = HashMap::new();
        for m in mcap::MessageStream::new(&bytes).unwrap() {
            let m = m.unwrap();
            by_topic
                .entry(m.channel.topic.clone())
                .or_default()
                .push(m.data.to_vec());
        }
        for topic in [
            "rdt/aloha_sim/cam/exterior",
            "rdt/aloha_sim/cam/left_wrist",
            "rdt/aloha_sim/cam/right_wrist",
            "rdt/aloha_sim/joint_state",
            "rdt/aloha_sim/command",
            "rdt/aloha_sim/status",
            "rdt/aloha_sim/events",
            "rdt/aloha_sim/instruction",
            "rdt/aloha_sim/control",
        ] {
            assert!(by_topic.contains_key(topic), "{}: no {topic}", r.file);
        }
        assert!(
            !by_topic.keys().any(|t| t.ends_with("/chunk")),
            "expert mode asks no policy"
        );
        // Cameras at about their rate over the episode (25 Hz; allow for start-up).
        let frames = by_topic["rdt/aloha_sim/cam/exterior"].len() as f64;
        assert!(
            frames > 15.0 * r.duration_s,
            "{frames} frames in {} s",
            r.duration_s
        );
        // The commands are the expert's, and the last status says success.
        let commands: Vec<JointCommand> = by_topic["rdt/aloha_sim/command"]
            .iter()
            .map(|b| JointCommand::decode(b.as_slice()).unwrap())
            .collect();
        let expert = commands
            .iter()
            .filter(|c| c.source == CommandSource::Expert as i32)
            .count();
        assert!(expert > 25, "{expert} expert commands");
        let last = AgentStatus::decode(
            by_topic["rdt/aloha_sim/status"]
                .iter()
                .rev()
                .find(|b| AgentStatus::decode(b.as_slice()).unwrap().episode_id == 1)
                .unwrap()
                .as_slice(),
        )
        .unwrap();
        assert_eq!(last.outcome, "success");
        assert_eq!(last.instruction, r.instruction);

        // The episode metadata, through the summary's metadata index.
        let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
        let mut metadata: BTreeMap<String, BTreeMap<String, String>> = BTreeMap::new();
        for index in &summary.metadata_indexes {
            let m = mcap::read::metadata(&bytes, index).unwrap();
            metadata.insert(m.name, m.metadata);
        }
        let episode = &metadata[EPISODE_METADATA];
        let task: Task = r.task.parse().unwrap();
        assert_eq!(episode["task"], task.name());
        assert_eq!(episode["instruction"], task.instruction());
        assert_eq!(episode["seed"], "3");
        assert_eq!(episode["outcome"], "success");
        assert_eq!(episode["success"], "true");
        assert_eq!(episode["expert"], "scripted");
        assert_eq!(
            (episode["width"].as_str(), episode["height"].as_str()),
            ("160", "120")
        );
        assert!(metadata.contains_key("rdt.session"));
    }

    let index: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("index.json")).unwrap()).unwrap();
    let episodes = index["episodes"].as_array().unwrap();
    assert_eq!(episodes.len(), 2);
    assert_eq!(episodes[0]["outcome"], "success");
    assert_eq!(episodes[1]["file"], "lift_blue_left_s3.mcap");

    // A second run never overwrites an episode.
    let err = collect::run(&options, |_| {}).unwrap_err().to_string();
    assert!(err.contains("exists"), "{err}");
    assert!(collect::parse_tasks("lift_purple").is_err());
}
