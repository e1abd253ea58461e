//! Every Zenoh key expression of the system (ARCHITECTURE.md, "Key expressions"), built and parsed here.
//!
//! Robot, camera and service ids are single key chunks of `[A-Za-z0-9_-]`; `policy` is not a
//! valid robot id because `rdt/policy/...` is the policy services' namespace.

use std::fmt;

/// First chunk of every key.
pub const ROOT: &str = "rdt";
/// Second chunk of every policy-service key.
pub const POLICY: &str = "policy";

/// A key that could not be built or parsed.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum KeyError {
    /// An id is empty, reserved, or holds characters outside `[A-Za-z0-9_-]`.
    #[error("invalid {what} id {value:?}: use 1-64 characters of [A-Za-z0-9_-] (and not \"policy\" for robots)")]
    InvalidId { what: &'static str, value: String },
    /// The key does not match any key of the system.
    #[error("malformed key {key:?}: {reason}")]
    Malformed { key: String, reason: &'static str },
}

/// A parsed key of the system.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub enum Key {
    Camera { robot: String, camera: String },
    JointState { robot: String },
    Command { robot: String },
    Chunk { robot: String },
    Request { robot: String },
    Status { robot: String },
    Events { robot: String },
    Instruction { robot: String },
    Control { robot: String },
    RobotAlive { robot: String },
    PolicyInfer { service: String },
    PolicyStatus { service: String },
    PolicyAlive { service: String },
}

fn check_id(what: &'static str, value: &str) -> Result<(), KeyError> {
    let ok = !value.is_empty()
        && value.len() <= 64
        && value
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-')
        && !(what == "robot" && value == POLICY);
    if ok {
        Ok(())
    } else {
        Err(KeyError::InvalidId {
            what,
            value: value.to_string(),
        })
    }
}

fn robot_key(robot: &str, topic: &str) -> Result<String, KeyError> {
    check_id("robot", robot)?;
    Ok(format!("{ROOT}/{robot}/{topic}"))
}

fn policy_key(service: &str, topic: &str) -> Result<String, KeyError> {
    check_id("service", service)?;
    Ok(format!("{ROOT}/{POLICY}/{service}/{topic}"))
}

/// `rdt/<robot>/cam/<camera>`: foxglove.CompressedImage.
pub fn camera(robot: &str, camera: &str) -> Result<String, KeyError> {
    check_id("camera", camera)?;
    robot_key(robot, &format!("cam/{camera}"))
}
/// `rdt/<robot>/joint_state`: JointState.
pub fn joint_state(robot: &str) -> Result<String, KeyError> {
    robot_key(robot, "joint_state")
}
/// `rdt/<robot>/command`: JointCommand actually sent each tick.
pub fn command(robot: &str) -> Result<String, KeyError> {
    robot_key(robot, "command")
}
/// `rdt/<robot>/chunk`: ActionChunk as accepted by the agent.
pub fn chunk(robot: &str) -> Result<String, KeyError> {
    robot_key(robot, "chunk")
}
/// `rdt/<robot>/request`: each InferenceRequest the agent sent, with the image bytes left out
/// (the frames are on the camera keys, found by camera and capture stamp), so a recording
/// holds what every chunk was asked for.
pub fn request(robot: &str) -> Result<String, KeyError> {
    robot_key(robot, "request")
}
/// `rdt/<robot>/status`: AgentStatus.
pub fn status(robot: &str) -> Result<String, KeyError> {
    robot_key(robot, "status")
}
/// `rdt/<robot>/events`: Event.
pub fn events(robot: &str) -> Result<String, KeyError> {
    robot_key(robot, "events")
}
/// `rdt/<robot>/instruction`: Instruction (console -> agent).
pub fn instruction(robot: &str) -> Result<String, KeyError> {
    robot_key(robot, "instruction")
}
/// `rdt/<robot>/control`: Control (console -> agent).
pub fn control(robot: &str) -> Result<String, KeyError> {
    robot_key(robot, "control")
}
/// `rdt/<robot>/alive`: liveliness token of an agent.
pub fn robot_alive(robot: &str) -> Result<String, KeyError> {
    robot_key(robot, "alive")
}
/// `rdt/policy/<service>/infer`: queryable, InferenceRequest -> ActionChunk or ErrorReply.
pub fn policy_infer(service: &str) -> Result<String, KeyError> {
    policy_key(service, "infer")
}
/// `rdt/policy/<service>/status`: PolicyStatus.
pub fn policy_status(service: &str) -> Result<String, KeyError> {
    policy_key(service, "status")
}
/// `rdt/policy/<service>/alive`: liveliness token of a policy service.
pub fn policy_alive(service: &str) -> Result<String, KeyError> {
    policy_key(service, "alive")
}

/// `rdt/policy/*/infer`: any policy service's inference queryable.
pub const ANY_POLICY_INFER: &str = "rdt/policy/*/infer";
/// `rdt/policy/*/alive`: liveliness of every policy service.
pub const ANY_POLICY_ALIVE: &str = "rdt/policy/*/alive";
/// `rdt/*/alive`: liveliness of every robot (and, since `*` matches `policy`, nothing else:
/// policy tokens have one more chunk).
pub const ANY_ROBOT_ALIVE: &str = "rdt/*/alive";
/// `rdt/policy/**`: everything the policy services publish.
pub const ALL_POLICY: &str = "rdt/policy/**";

/// `rdt/<robot>/**`: everything about one robot.
pub fn robot_all(robot: &str) -> Result<String, KeyError> {
    robot_key(robot, "**")
}

impl Key {
    /// Parses a concrete key (no wildcards) back into its parts.
    pub fn parse(key: &str) -> Result<Key, KeyError> {
        let malformed = |reason| KeyError::Malformed {
            key: key.to_string(),
            reason,
        };
        let parts: Vec<&str> = key.split('/').collect();
        if parts.first() != Some(&ROOT) {
            return Err(malformed("keys start with \"rdt/\""));
        }
        let key = match parts[1..] {
            [POLICY, service, topic] => {
                check_id("service", service)?;
                let service = service.to_string();
                match topic {
                    "infer" => Key::PolicyInfer { service },
                    "status" => Key::PolicyStatus { service },
                    "alive" => Key::PolicyAlive { service },
                    _ => return Err(malformed("unknown policy topic")),
                }
            }
            [robot, "cam", camera] => {
                check_id("robot", robot)?;
                check_id("camera", camera)?;
                Key::Camera {
                    robot: robot.to_string(),
                    camera: camera.to_string(),
                }
            }
            [robot, topic] => {
                check_id("robot", robot)?;
                let robot = robot.to_string();
                match topic {
                    "joint_state" => Key::JointState { robot },
                    "command" => Key::Command { robot },
                    "chunk" => Key::Chunk { robot },
                    "request" => Key::Request { robot },
                    "status" => Key::Status { robot },
                    "events" => Key::Events { robot },
                    "instruction" => Key::Instruction { robot },
                    "control" => Key::Control { robot },
                    "alive" => Key::RobotAlive { robot },
                    _ => return Err(malformed("unknown robot topic")),
                }
            }
            _ => return Err(malformed("wrong number of chunks")),
        };
        Ok(key)
    }

    /// The robot this key is about, if any.
    pub fn robot(&self) -> Option<&str> {
        match self {
            Key::Camera { robot, .. }
            | Key::JointState { robot }
            | Key::Command { robot }
            | Key::Chunk { robot }
            | Key::Request { robot }
            | Key::Status { robot }
            | Key::Events { robot }
            | Key::Instruction { robot }
            | Key::Control { robot }
            | Key::RobotAlive { robot } => Some(robot),
            _ => None,
        }
    }

    /// The fully qualified message type carried on this key (`None` for liveliness tokens).
    pub fn message_type(&self) -> Option<&'static str> {
        Some(match self {
            Key::Camera { .. } => "foxglove.CompressedImage",
            Key::JointState { .. } => "rdt.JointState",
            Key::Command { .. } => "rdt.JointCommand",
            Key::Chunk { .. } => "rdt.ActionChunk",
            Key::Request { .. } => "rdt.InferenceRequest",
            Key::Status { .. } => "rdt.AgentStatus",
            Key::Events { .. } => "rdt.Event",
            Key::Instruction { .. } => "rdt.Instruction",
            Key::Control { .. } => "rdt.Control",
            Key::PolicyInfer { .. } => "rdt.InferenceRequest",
            Key::PolicyStatus { .. } => "rdt.PolicyStatus",
            Key::RobotAlive { .. } | Key::PolicyAlive { .. } => return None,
        })
    }
}

impl fmt::Display for Key {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Key::Camera { robot, camera } => write!(f, "{ROOT}/{robot}/cam/{camera}"),
            Key::JointState { robot } => write!(f, "{ROOT}/{robot}/joint_state"),
            Key::Command { robot } => write!(f, "{ROOT}/{robot}/command"),
            Key::Chunk { robot } => write!(f, "{ROOT}/{robot}/chunk"),
            Key::Request { robot } => write!(f, "{ROOT}/{robot}/request"),
            Key::Status { robot } => write!(f, "{ROOT}/{robot}/status"),
            Key::Events { robot } => write!(f, "{ROOT}/{robot}/events"),
            Key::Instruction { robot } => write!(f, "{ROOT}/{robot}/instruction"),
            Key::Control { robot } => write!(f, "{ROOT}/{robot}/control"),
            Key::RobotAlive { robot } => write!(f, "{ROOT}/{robot}/alive"),
            Key::PolicyInfer { service } => write!(f, "{ROOT}/{POLICY}/{service}/infer"),
            Key::PolicyStatus { service } => write!(f, "{ROOT}/{POLICY}/{service}/status"),
            Key::PolicyAlive { service } => write!(f, "{ROOT}/{POLICY}/{service}/alive"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_builder_parses_back() {
        let cases = [
            (
                camera("r1", "exterior").unwrap(),
                Key::Camera {
                    robot: "r1".into(),
                    camera: "exterior".into(),
                },
            ),
            (
                joint_state("r1").unwrap(),
                Key::JointState { robot: "r1".into() },
            ),
            (command("r1").unwrap(), Key::Command { robot: "r1".into() }),
            (chunk("r1").unwrap(), Key::Chunk { robot: "r1".into() }),
            (request("r1").unwrap(), Key::Request { robot: "r1".into() }),
            (status("r1").unwrap(), Key::Status { robot: "r1".into() }),
            (events("r1").unwrap(), Key::Events { robot: "r1".into() }),
            (
                instruction("r1").unwrap(),
                Key::Instruction { robot: "r1".into() },
            ),
            (control("r1").unwrap(), Key::Control { robot: "r1".into() }),
            (
                robot_alive("r1").unwrap(),
                Key::RobotAlive { robot: "r1".into() },
            ),
            (
                policy_infer("gpu-0").unwrap(),
                Key::PolicyInfer {
                    service: "gpu-0".into(),
                },
            ),
            (
                policy_status("gpu-0").unwrap(),
                Key::PolicyStatus {
                    service: "gpu-0".into(),
                },
            ),
            (
                policy_alive("gpu-0").unwrap(),
                Key::PolicyAlive {
                    service: "gpu-0".into(),
                },
            ),
        ];
        for (text, key) in cases {
            assert_eq!(Key::parse(&text).unwrap(), key, "{text}");
            assert_eq!(key.to_string(), text);
        }
        assert_eq!(
            camera("aloha_1", "left_wrist").unwrap(),
            "rdt/aloha_1/cam/left_wrist"
        );
        assert_eq!(policy_infer("a").unwrap(), "rdt/policy/a/infer");
    }

    #[test]
    fn bad_ids_and_keys_are_typed_errors() {
        for bad in ["", "a/b", "a*", "policy", "sp ace", "ü"] {
            assert!(
                matches!(joint_state(bad), Err(KeyError::InvalidId { .. })),
                "{bad:?}"
            );
        }
        assert!(
            policy_infer("policy").is_ok(),
            "policy is reserved for robots only"
        );
        for bad in [
            "",
            "rdt",
            "rdt/r1",
            "ros/r1/status",
            "rdt/r1/unknown",
            "rdt/r1/cam",
            "rdt/r1/cam/a/b",
            "rdt/policy/s/unknown",
            "rdt/policy/status",
            "rdt/r 1/status",
            "rdt//status",
            "rdt/r1/cam/",
        ] {
            assert!(Key::parse(bad).is_err(), "{bad:?} should not parse");
        }
    }

    #[test]
    fn message_types_have_schemas() {
        for key in [
            Key::Camera {
                robot: "r".into(),
                camera: "c".into(),
            },
            Key::Chunk { robot: "r".into() },
        ] {
            let name = key.message_type().unwrap();
            assert_eq!(crate::schema_for(name).unwrap().name, name);
        }
        assert_eq!(Key::RobotAlive { robot: "r".into() }.message_type(), None);
    }
}
