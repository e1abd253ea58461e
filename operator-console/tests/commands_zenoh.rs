//! Instructions and controls over real Zenoh sessions (loopback, scouting off): the library's
//! Commander and the `send` / `control` subcommands of the binary.

use std::process::Command;
use std::time::{Duration, Instant};

use operator_console::commands::{CommandError, Commander, ControlVerb};
use operator_console::zenoh_config;
use schemas::codec;
use schemas::keys;
use schemas::messages::{Control, ControlCommand, Instruction};
use schemas::transport::ZenohSettings;
use zenoh::handlers::FifoChannelHandler;
use zenoh::pubsub::Subscriber;
use zenoh::sample::Sample;
use zenoh::{Session, Wait};

fn open(listen: Option<u16>, connect: &[u16]) -> Session {
    zenoh_config::open(&ZenohSettings::loopback(listen, connect)).unwrap()
}

fn subscribe(session: &Session, key: String) -> Subscriber<FifoChannelHandler<Sample>> {
    session.declare_subscriber(key).wait().unwrap()
}

fn no_more(sub: &Subscriber<FifoChannelHandler<Sample>>) {
    let extra = sub.recv_timeout(Duration::from_millis(300)).unwrap();
    assert!(extra.is_none(), "unexpected extra sample");
}

#[test]
fn an_agent_receives_exactly_the_instruction_sent() {
    let agent = open(Some(27611), &[]);
    let sub = subscribe(&agent, keys::instruction("r1").unwrap());
    let console = open(None, &[27611]);
    let mut commander = Commander::new(&console);

    let sent = commander
        .deliver_instruction("r1", "  pour water into the cup ", Duration::from_secs(5))
        .unwrap();
    assert!(sent.matched);
    assert_eq!(sent.key, "rdt/r1/instruction");
    let sample = sub.recv_timeout(Duration::from_secs(5)).unwrap().unwrap();
    let got: Instruction = codec::decode(&sample.payload().to_bytes(), sample.encoding()).unwrap();
    assert_eq!(got.text, "pour water into the cup");
    let header = got.header.clone().unwrap();
    assert_eq!(header.robot_id, "r1");
    assert_eq!(header.seq, 1);
    // What the commander reports is byte for byte what went on the wire.
    assert_eq!(sent.payload, sample.payload().to_bytes().to_vec());
    assert_eq!(&sent.encoding, sample.encoding());
    no_more(&sub);

    // Ids strictly increase even when sent back to back.
    let second = commander.instruction("r1", "wipe the table").unwrap();
    let sample = sub.recv_timeout(Duration::from_secs(5)).unwrap().unwrap();
    let got2: Instruction = codec::decode(&sample.payload().to_bytes(), sample.encoding()).unwrap();
    assert!(got2.instruction_id > got.instruction_id);
    assert_eq!(got2.header.unwrap().seq, 2);
    assert!(second.description.contains("wipe the table"));
}

#[test]
fn every_control_verb_arrives_decoded_in_order() {
    let agent = open(Some(27612), &[]);
    let sub = subscribe(&agent, keys::control("arm-2").unwrap());
    let console = open(None, &[27612]);
    let mut commander = Commander::new(&console);
    let verbs = [
        (ControlVerb::Start, ControlCommand::Start),
        (ControlVerb::Pause, ControlCommand::Pause),
        (ControlVerb::Resume, ControlCommand::Resume),
        (ControlVerb::Stop, ControlCommand::Stop),
        (ControlVerb::Estop, ControlCommand::Estop),
        (ControlVerb::Reset, ControlCommand::Reset),
        (ControlVerb::Home, ControlCommand::Home),
    ];
    commander
        .deliver_control("arm-2", ControlVerb::Start, Duration::from_secs(5))
        .unwrap();
    for (verb, _) in &verbs[1..] {
        commander.control("arm-2", *verb).unwrap();
    }
    for (seq, (_, command)) in verbs.iter().enumerate() {
        let sample = sub.recv_timeout(Duration::from_secs(5)).unwrap().unwrap();
        let got: Control = codec::decode(&sample.payload().to_bytes(), sample.encoding()).unwrap();
        assert_eq!(got.command(), *command);
        assert_eq!(got.header.unwrap().seq, seq as u64 + 1);
    }
    no_more(&sub);
}

#[test]
fn nobody_listening_is_a_clear_error_after_the_timeout() {
    let console = open(Some(27613), &[]);
    let mut commander = Commander::new(&console);
    let started = Instant::now();
    let err = commander
        .deliver_control("ghost", ControlVerb::Stop, Duration::from_millis(300))
        .unwrap_err();
    assert!(started.elapsed() >= Duration::from_millis(300));
    assert!(matches!(err, CommandError::NoListener { .. }), "{err}");
    assert!(err.to_string().contains("rdt/ghost/control"), "{err}");
    // A publish without waiting still goes out, but says nobody matched.
    assert!(
        !commander
            .control("ghost", ControlVerb::Stop)
            .unwrap()
            .matched
    );

    assert!(matches!(
        commander.instruction("ghost", "   "),
        Err(CommandError::EmptyInstruction)
    ));
    assert!(matches!(
        commander.instruction("bad/robot", "go"),
        Err(CommandError::Key(_))
    ));
}

fn console_bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_operator-console"))
}

#[test]
fn send_and_control_subcommands_deliver_and_exit_zero() {
    let agent = open(Some(27614), &[]);
    let instructions = subscribe(&agent, keys::instruction("r7").unwrap());
    let controls = subscribe(&agent, keys::control("r7").unwrap());

    let out = console_bin()
        .args(["send", "--robot", "r7", "--connect", "tcp/127.0.0.1:27614"])
        .args(["pick", "up", "the", "red", "block"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(String::from_utf8_lossy(&out.stdout).contains("rdt/r7/instruction"));
    let sample = instructions
        .recv_timeout(Duration::from_secs(5))
        .unwrap()
        .expect("instruction delivered before exit");
    let got: Instruction = codec::decode(&sample.payload().to_bytes(), sample.encoding()).unwrap();
    assert_eq!(got.text, "pick up the red block");

    let out = console_bin()
        .args([
            "control",
            "--robot",
            "r7",
            "--connect",
            "tcp/127.0.0.1:27614",
            "estop",
        ])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let sample = controls
        .recv_timeout(Duration::from_secs(5))
        .unwrap()
        .expect("control delivered before exit");
    let got: Control = codec::decode(&sample.payload().to_bytes(), sample.encoding()).unwrap();
    assert_eq!(got.command(), ControlCommand::Estop);
    no_more(&instructions);
    no_more(&controls);
}

#[test]
fn subcommands_fail_loudly_without_an_agent_or_with_bad_input() {
    let _peer = open(Some(27615), &[]);
    let out = console_bin()
        .args([
            "control",
            "--robot",
            "nobody",
            "--connect",
            "tcp/127.0.0.1:27615",
        ])
        .args(["--timeout", "0.3", "stop"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("no agent is listening on rdt/nobody/control"),
        "{stderr}"
    );

    let out = console_bin()
        .args([
            "control",
            "--robot",
            "r1",
            "--connect",
            "tcp/127.0.0.1:27615",
            "explode",
        ])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("invalid value 'explode'"));

    let out = console_bin()
        .args(["send", "--robot", "r1", "--connect", "tcp/127.0.0.1:27615"])
        .args(["--timeout", "0.2", " "])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("the instruction is empty"));
}
