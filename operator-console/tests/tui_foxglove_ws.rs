//! The Foxglove live view (`--foxglove-ws`): Zenoh samples in, Foxglove WebSocket protocol out,
//! checked with a plain WebSocket client speaking `foxglove.sdk.v1`.

use std::net::TcpStream;
use std::time::{Duration, Instant};

use foxglove::messages::CompressedImage;
use operator_console::foxglove_ws::{ForwardError, FoxgloveLive};
use operator_console::zenoh_config;
use prost::Message as _;
use schemas::codec;
use schemas::keys;
use schemas::messages::{AgentStatus, Event, HeaderSource, PolicyStatus};
use schemas::transport::ZenohSettings;
use serde_json::Value;
use tungstenite::client::IntoClientRequest;
use tungstenite::stream::MaybeTlsStream;
use tungstenite::{Message, WebSocket};
use zenoh::bytes::Encoding;
use zenoh::{Session, Wait};

type Client = WebSocket<MaybeTlsStream<TcpStream>>;

fn open(listen: Option<u16>, connect: &[u16]) -> Session {
    zenoh_config::open(&ZenohSettings::loopback(listen, connect)).unwrap()
}

fn put(session: &Session, key: &str, payload: Vec<u8>, encoding: Encoding) {
    session.put(key, payload).encoding(encoding).wait().unwrap();
}

fn connect(port: u16) -> Client {
    let mut request = format!("ws://127.0.0.1:{port}")
        .into_client_request()
        .unwrap();
    request
        .headers_mut()
        .insert("Sec-WebSocket-Protocol", "foxglove.sdk.v1".parse().unwrap());
    let (mut client, response) = tungstenite::connect(request).unwrap();
    assert_eq!(
        response.headers()["sec-websocket-protocol"],
        "foxglove.sdk.v1"
    );
    if let MaybeTlsStream::Plain(stream) = client.get_mut() {
        stream
            .set_read_timeout(Some(Duration::from_millis(200)))
            .unwrap();
    }
    client
}

/// The next message, or None after the read timeout.
fn next(client: &mut Client) -> Option<Message> {
    match client.read() {
        Ok(msg) => Some(msg),
        Err(tungstenite::Error::Io(e))
            if matches!(
                e.kind(),
                std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
            ) =>
        {
            None
        }
        Err(e) => panic!("websocket: {e}"),
    }
}

#[test]
fn advertises_one_channel_per_key_and_streams_the_bytes() {
    let console = open(Some(27621), &[]);
    let agent = open(None, &[27621]);
    let live = FoxgloveLive::start(&console, Some("r1"), "127.0.0.1:0".parse().unwrap()).unwrap();
    let robot_headers = HeaderSource::new("r1");
    let status_key = keys::status("r1").unwrap();
    let camera_key = keys::camera("r1", "exterior").unwrap();
    let policy_key = keys::policy_status("gpu-0").unwrap();
    let status_bytes = |seq_source: &HeaderSource| {
        codec::encode(&AgentStatus {
            header: Some(seq_source.next()),
            loop_hz: 25.0,
            ..Default::default()
        })
    };
    let image = CompressedImage {
        frame_id: "exterior".into(),
        data: vec![0xff, 0xd8, 0xff, 0xd9].into(),
        format: "jpeg".into(),
        ..Default::default()
    };

    // Publish until the view's subscriptions have propagated and all three channels exist.
    let deadline = Instant::now() + Duration::from_secs(10);
    while live.stats().channels < 3 {
        assert!(Instant::now() < deadline, "channels: {:?}", live.stats());
        put(
            &agent,
            &status_key,
            status_bytes(&robot_headers),
            codec::encoding::<AgentStatus>(),
        );
        put(
            &agent,
            &camera_key,
            image.encode_to_vec(),
            codec::encoding::<CompressedImage>(),
        );
        put(
            &agent,
            &policy_key,
            codec::encode(&PolicyStatus {
                header: Some(HeaderSource::new("").next()),
                ..Default::default()
            }),
            codec::encoding::<PolicyStatus>(),
        );
        // Another robot's status and a mislabeled event must not become channels.
        put(
            &agent,
            &keys::status("r2").unwrap(),
            status_bytes(&robot_headers),
            codec::encoding::<AgentStatus>(),
        );
        put(
            &agent,
            &keys::events("r1").unwrap(),
            vec![1, 2, 3],
            codec::encoding::<Event>().with_schema("rdt.Bogus"),
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    let deadline = Instant::now() + Duration::from_secs(5);
    while live.stats().rejected == 0 {
        assert!(Instant::now() < deadline, "the bad event was never counted");
        put(
            &agent,
            &keys::events("r1").unwrap(),
            vec![1, 2, 3],
            Encoding::TEXT_PLAIN,
        );
        std::thread::sleep(Duration::from_millis(50));
    }

    let mut client = connect(live.port());
    let mut channels: Vec<Value> = Vec::new();
    let mut server_info = false;
    let deadline = Instant::now() + Duration::from_secs(5);
    while channels.len() < 3 && Instant::now() < deadline {
        if let Some(Message::Text(text)) = next(&mut client) {
            let json: Value = serde_json::from_str(&text).unwrap();
            match json["op"].as_str() {
                Some("serverInfo") => server_info = true,
                Some("advertise") => channels.extend(json["channels"].as_array().unwrap().clone()),
                _ => {}
            }
        }
    }
    assert!(server_info, "no serverInfo");
    let by_topic = |topic: &str| {
        channels
            .iter()
            .find(|c| c["topic"] == topic)
            .unwrap_or_else(|| panic!("{topic} not advertised in {channels:?}"))
            .clone()
    };
    let status_channel = by_topic(&status_key);
    assert_eq!(status_channel["encoding"], "protobuf");
    assert_eq!(status_channel["schemaName"], "rdt.AgentStatus");
    assert_eq!(status_channel["schemaEncoding"], "protobuf");
    assert!(!status_channel["schema"].as_str().unwrap().is_empty());
    let camera_channel = by_topic(&camera_key);
    assert_eq!(camera_channel["schemaName"], "foxglove.CompressedImage");
    assert_eq!(camera_channel["encoding"], "protobuf");
    assert_eq!(by_topic(&policy_key)["schemaName"], "rdt.PolicyStatus");
    assert_eq!(
        channels.len(),
        3,
        "only r1's keys and the policy's: {channels:?}"
    );
    assert_eq!(live.stats().clients, 1);

    // Subscribe to the status channel and receive a status byte for byte.
    let subscribe = serde_json::json!({
        "op": "subscribe",
        "subscriptions": [{"id": 7, "channelId": status_channel["id"]}],
    });
    client
        .send(Message::Text(subscribe.to_string().into()))
        .unwrap();
    let deadline = Instant::now() + Duration::from_secs(5);
    let received = loop {
        assert!(Instant::now() < deadline, "no message data");
        let sent = status_bytes(&robot_headers);
        put(
            &agent,
            &status_key,
            sent.clone(),
            codec::encoding::<AgentStatus>(),
        );
        if let Some(Message::Binary(frame)) = next(&mut client) {
            assert_eq!(frame[0], 0x01, "message data opcode");
            assert_eq!(u32::from_le_bytes(frame[1..5].try_into().unwrap()), 7);
            break frame[13..].to_vec();
        }
    };
    let status = AgentStatus::decode(&received[..]).unwrap();
    assert_eq!(status.loop_hz, 25.0);
    assert_eq!(status.header.unwrap().robot_id, "r1");
}

#[test]
fn forward_checks_key_and_encoding() {
    let live = FoxgloveLive::serve("127.0.0.1:0".parse().unwrap()).unwrap();
    assert!(live.stats().url.starts_with("ws://127.0.0.1:"));
    let bytes = codec::encode(&AgentStatus::default());
    assert!(matches!(
        live.forward("rdt/r1/bogus", &codec::encoding::<AgentStatus>(), &bytes),
        Err(ForwardError::UnknownKey { .. })
    ));
    assert!(matches!(
        live.forward("rdt/r1/alive", &codec::encoding::<AgentStatus>(), &bytes),
        Err(ForwardError::UnknownKey { .. })
    ));
    assert!(matches!(
        live.forward("rdt/r1/status", &codec::encoding::<Event>(), &bytes),
        Err(ForwardError::WrongEncoding { .. })
    ));
    live.forward("rdt/r1/status", &codec::encoding::<AgentStatus>(), &bytes)
        .unwrap();
    // Once the channel exists, a later sample with another type is still refused.
    assert!(matches!(
        live.forward("rdt/r1/status", &Encoding::TEXT_PLAIN, &bytes),
        Err(ForwardError::WrongEncoding { .. })
    ));
    let stats = live.stats();
    assert_eq!((stats.channels, stats.forwarded, stats.rejected), (1, 1, 4));
}
