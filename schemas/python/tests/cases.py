"""Requests a service must refuse, with the ErrorKind the Rust service answers each with."""

from __future__ import annotations

import numpy as np

import rdt_schemas as rdt
from rdt_schemas import ErrorKind, pb

ENC = rdt.codec.encoding(pb.InferenceRequest)


def frame(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.integers(0, 255, size=(48, 64, 3), dtype=np.uint8)


def good_request(client: rdt.PolicyClient, **over) -> pb.InferenceRequest:
    e = rdt.Embodiment.builtin("agilex_aloha")
    images = {c: (frame(i), frame(i + 10)) for i, c in enumerate(e.cameras)}
    args = dict(state=e.home_state(), images=images, instruction="lift the red cube", noise_seed=7)
    args.update(over)
    return client.build_request(**args)


def bad_requests(client: rdt.PolicyClient) -> dict[str, tuple[bytes, str, int]]:
    """name -> (payload, encoding, expected kind)."""
    out: dict[str, tuple[bytes, str, int]] = {}

    def case(name, req, kind, enc=ENC):
        out[name] = (req.SerializeToString() if isinstance(req, pb.InferenceRequest) else req, enc, kind)

    case("garbage", b"\xff\xff\xff\xff", ErrorKind.DECODE)
    case("wrong_encoding", good_request(client), ErrorKind.DECODE, "application/protobuf;rdt.Event")
    r = good_request(client)
    r.header.protocol_version = 9
    case("protocol_version", r, ErrorKind.PROTOCOL_VERSION)
    r = good_request(client)
    r.ClearField("header")
    case("missing_header", r, ErrorKind.DECODE)
    r = good_request(client)
    r.state[2] = float("nan")
    case("nan_state", r, ErrorKind.BAD_STATE)
    r = good_request(client)
    r.ClearField("state")
    case("empty_state", r, ErrorKind.BAD_STATE)
    r = good_request(client)
    del r.state[3:]
    case("short_state", r, ErrorKind.BAD_STATE)
    r = good_request(client)
    r.state[0] = 90.0  # degrees for radians
    case("state_out_of_range", r, ErrorKind.BAD_STATE)
    r = good_request(client)
    r.control_hz = 0
    case("zero_rate", r, ErrorKind.DECODE)
    r = good_request(client)
    r.embodiment = "hexapod"
    case("unknown_embodiment", r, ErrorKind.UNKNOWN_EMBODIMENT)
    r = good_request(client)
    r.images[0].history_index = 2
    case("history_index", r, ErrorKind.BAD_IMAGE)
    r = good_request(client)
    r.images[0].camera = "thermal"
    case("unknown_camera", r, ErrorKind.BAD_IMAGE)
    r = good_request(client)
    del r.images[5]
    case("missing_camera", r, ErrorKind.MISSING_CAMERA)
    r = good_request(client)
    r.images[1].history_index = 0
    case("duplicate_frame", r, ErrorKind.BAD_IMAGE)
    r = good_request(client)
    r.images[2].data = r.images[2].data[: len(r.images[2].data) // 2]
    case("truncated_jpeg", r, ErrorKind.BAD_IMAGE)
    r = good_request(client)
    r.images[3].format = "png"
    case("png", r, ErrorKind.BAD_IMAGE)
    r = good_request(client)
    r.images[4].data = b"\xff\xd8not a jpeg\xff\xd9"
    case("not_jpeg", r, ErrorKind.BAD_IMAGE)
    r = good_request(client, instruction="x" * 5000)
    case("long_instruction", r, ErrorKind.TOO_LARGE)
    # Small JPEGs whose headers declare what decoding would have to allocate.
    r = good_request(client)
    r.images[0].data = declare_size(r.images[0].data, 4000, 4000)
    case("declared_pixels", r, ErrorKind.TOO_LARGE)
    r = good_request(client)
    r.images[0].data = declare_size(r.images[0].data, 4000, 200)
    case("declared_aspect", r, ErrorKind.TOO_LARGE)
    return out


def declare_size(jpeg: bytes, width: int, height: int) -> bytes:
    """The same JPEG with its baseline frame header (SOF0) declaring ``width`` x ``height``."""
    at = jpeg.index(b"\xff\xc0")
    sof = at + 5  # marker (2), length (2), precision (1), then height and width
    return jpeg[:sof] + height.to_bytes(2, "big") + width.to_bytes(2, "big") + jpeg[sof + 4 :]


def send_raw(session, selector: str, payload: bytes, encoding: str, timeout_s: float = 5.0):
    """One query; returns ``("ok", ActionChunk)`` or ``("err", ErrorReply)``."""
    for reply in session.get(selector, payload=payload, encoding=encoding, timeout=timeout_s):
        if reply.ok is not None:
            return "ok", rdt.codec.decode(pb.ActionChunk, reply.ok.payload.to_bytes(), str(reply.ok.encoding))
        return "err", rdt.codec.decode(pb.ErrorReply, reply.err.payload.to_bytes(), str(reply.err.encoding))
    raise rdt.NoReply(f"no reply on {selector}")
