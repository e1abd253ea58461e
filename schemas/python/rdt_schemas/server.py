"""``PolicyServer``: any Python policy behind the inference queryable, as the Rust service
answers it (``policy-service/src/serve/service.rs`` and ``request.rs``).

It declares the queryable (``rdt/policy/*/infer``, complete, with ``anycast``; else its own
key), the liveliness token ``rdt/policy/<service>/alive``, and publishes ``PolicyStatus`` every
``status_period_s`` on ``rdt/policy/<service>/status``. Each query is decoded and validated
with the same checks and the same ``ErrorKind`` answers as the Rust service, turned into an
:class:`Observation` of numpy arrays, handed to the user's function, and answered with an
``ActionChunk`` or an ``ErrorReply``.

Threads: the Zenoh callback only enqueues (a full queue is answered ``overloaded`` at once);
one worker thread decodes, calls the policy and replies; one thread publishes the status.
"""

from __future__ import annotations

import io
import queue
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Callable, Iterable

import numpy as np
import zenoh
from PIL import Image

from . import codec, keys
from . import rdt_pb2 as pb
from .codec import DecodeError
from .embodiment import Embodiment, MappingError
from .errors import ErrorKind, PolicyError


@dataclass(frozen=True)
class Limits:
    """``[limits]`` of the Rust service config, with its defaults."""

    max_request_bytes: int = codec.MAX_REQUEST_BYTES
    max_image_bytes: int = 4 << 20
    max_image_side: int = 4096
    max_image_pixels: int = 3840 * 2160
    max_image_aspect: float = 4.0
    max_instruction_bytes: int = 4096
    state_limit_margin: float = 0.05


@dataclass
class Observation:
    """One validated request, as numpy arrays."""

    request_id: int
    robot_id: str
    embodiment: Embodiment
    #: Native joint positions in state units, ``[dims]`` float32.
    state: np.ndarray
    #: The state in the 128-slot unified space and RDT's mask, ``[128]`` float32 each.
    unified_state: np.ndarray
    mask: np.ndarray
    control_hz: float
    instruction: str
    instruction_id: int
    episode_id: int
    #: Robot clock: step k of the reply is due at ``state_stamp_ns + k / control_hz``.
    state_stamp_ns: int
    #: The request's seed for the initial noise (0 = choose one).
    noise_seed: int
    #: camera -> ``[t-1, t]``, each ``HxWx3`` uint8 RGB or ``None`` (missing camera).
    images: dict[str, list[np.ndarray | None]]
    #: camera -> ``[t-1, t]`` capture stamps (0 when missing).
    image_stamps_ns: dict[str, list[int]]
    #: The request header's stamp (robot clock).
    sent_ns: int


def _decode_error_kind(e: DecodeError) -> int:
    """The wire kind a decode failure is answered with (``decode_error_kind`` in request.rs)."""
    if isinstance(e, codec.Oversize):
        return ErrorKind.TOO_LARGE
    if isinstance(e, codec.ProtocolVersionMismatch):
        return ErrorKind.PROTOCOL_VERSION
    f = e.field or ""
    if isinstance(e, (codec.NonFinite, codec.WrongDims, codec.Invalid)) and f.startswith("state"):
        return ErrorKind.BAD_STATE
    if isinstance(e, codec.Invalid) and f.startswith("images"):
        return ErrorKind.BAD_IMAGE
    return ErrorKind.DECODE


def request_id_of(payload: bytes) -> int:
    """The request id inside bytes that failed validation (0 when not a request at all)."""
    try:
        return pb.InferenceRequest.FromString(payload).request_id
    except Exception:  # noqa: BLE001 - any undecodable payload has no id
        return 0


def _jpeg_to_rgb(data: bytes, limits: Limits) -> np.ndarray:
    end = len(data.rstrip(b"\x00"))
    if end < 2 or data[end - 2 : end] != b"\xff\xd9":
        raise PolicyError(ErrorKind.BAD_IMAGE, "JPEG stream has no end-of-image marker (truncated?)")
    try:
        img = Image.open(io.BytesIO(data), formats=["JPEG"])
    except Exception as e:  # noqa: BLE001 - Pillow raises several types for bad streams
        raise PolicyError(ErrorKind.BAD_IMAGE, f"not a JPEG: {e}") from None
    # Pillow reads the size from the header; nothing is decoded until ``convert``. The bounds
    # are the Rust service's (``check_dimensions`` in request.rs): what decoding would allocate
    # is set by the header, not by the bytes sent.
    w, h = img.size
    if w > limits.max_image_side or h > limits.max_image_side:
        raise PolicyError(
            ErrorKind.TOO_LARGE, f"{w}x{h} exceeds the {limits.max_image_side} pixel side limit"
        )
    if w * h > limits.max_image_pixels:
        raise PolicyError(
            ErrorKind.TOO_LARGE,
            f"{w}x{h} = {w * h} pixels exceeds the {limits.max_image_pixels}-pixel limit",
        )
    if max(w, h) > limits.max_image_aspect * max(min(w, h), 1):
        raise PolicyError(
            ErrorKind.TOO_LARGE,
            f"{w}x{h} exceeds the aspect ratio limit {limits.max_image_aspect}:1",
        )
    try:
        return np.asarray(img.convert("RGB"))
    except Exception as e:  # noqa: BLE001
        raise PolicyError(ErrorKind.BAD_IMAGE, f"JPEG decode: {e}") from None


def prepare(
    payload: bytes,
    encoding: str,
    embodiments: dict[str, Embodiment],
    limits: Limits = Limits(),
) -> Observation:
    """Decodes and validates one request exactly as the Rust service's ``request.rs`` does.

    Raises :class:`PolicyError` with the kind the Rust service answers for the same bytes.
    """
    if len(payload) > limits.max_request_bytes:
        raise PolicyError(
            ErrorKind.TOO_LARGE,
            f"request of {len(payload)} bytes exceeds the {limits.max_request_bytes}-byte limit",
        )
    try:
        req = codec.decode(pb.InferenceRequest, payload, encoding)
    except DecodeError as e:
        kind = _decode_error_kind(e)
        rid = 0 if kind == ErrorKind.TOO_LARGE else request_id_of(payload)
        raise PolicyError(kind, str(e), request_id=rid) from None
    rid = req.request_id
    emb = embodiments.get(req.embodiment)
    if emb is None:
        raise PolicyError(
            ErrorKind.UNKNOWN_EMBODIMENT,
            f"embodiment {req.embodiment!r} is not served here; known: {', '.join(sorted(embodiments))}",
            request_id=rid,
        )
    state = np.array(req.state, dtype=np.float32)
    try:
        unified, mask = emb.state_to_unified(state)
    except MappingError as e:
        raise PolicyError(ErrorKind.BAD_STATE, f"state for {emb.name}: {e}", request_id=rid) from None
    m = limits.state_limit_margin
    for j, v in zip(emb.joints, state):
        slack = np.float32(m) * (np.float32(j.position_max) - np.float32(j.position_min))
        if v < j.position_min - slack or v > j.position_max + slack:
            raise PolicyError(
                ErrorKind.BAD_STATE,
                f"{j.name} = {v} is outside its limits [{j.position_min}, {j.position_max}] "
                f"(state units; margin {m} of the range)",
                request_id=rid,
            )
    if len(req.instruction.encode()) > limits.max_instruction_bytes:
        raise PolicyError(
            ErrorKind.TOO_LARGE,
            f"instruction of {len(req.instruction.encode())} bytes exceeds the "
            f"{limits.max_instruction_bytes}-byte limit",
            request_id=rid,
        )
    images, stamps = _prepare_frames(req, emb, limits)
    return Observation(
        request_id=rid,
        robot_id=req.header.robot_id,
        embodiment=emb,
        state=state,
        unified_state=unified,
        mask=mask,
        control_hz=req.control_hz,
        instruction=req.instruction,
        instruction_id=req.instruction_id,
        episode_id=req.episode_id,
        state_stamp_ns=req.state_stamp_ns,
        noise_seed=req.noise_seed,
        images=images,
        image_stamps_ns=stamps,
        sent_ns=req.header.stamp_ns,
    )


def _prepare_frames(req: pb.InferenceRequest, emb: Embodiment, limits: Limits):
    cams = list(emb.cameras)
    slots: list[int | None] = [None] * (2 * len(cams))
    for i, img in enumerate(req.images):
        if img.camera not in cams:
            raise PolicyError(
                ErrorKind.BAD_IMAGE,
                f"images[{i}]: camera {img.camera!r} is not one of {emb.name}'s cameras {cams}",
                request_id=req.request_id,
            )
        s = img.history_index * len(cams) + cams.index(img.camera)
        if slots[s] is not None:
            raise PolicyError(
                ErrorKind.BAD_IMAGE,
                f"images[{i}]: a second entry for camera {img.camera!r} at history index {img.history_index}",
                request_id=req.request_id,
            )
        slots[s] = i
    images: dict[str, list[np.ndarray | None]] = {c: [None, None] for c in cams}
    stamps: dict[str, list[int]] = {c: [0, 0] for c in cams}
    for s, entry in enumerate(slots):
        camera, hist = cams[s % len(cams)], s // len(cams)
        when = "t-1 (history_index 0)" if hist == 0 else "t (history_index 1)"
        if entry is None:
            raise PolicyError(
                ErrorKind.MISSING_CAMERA,
                f"camera {camera!r} frame {when} is neither sent nor marked missing",
                request_id=req.request_id,
            )
        img = req.images[entry]
        if img.missing:
            continue
        at = f"images[{entry}] ({camera} at {when})"
        try:
            if img.format.lower() != "jpeg":
                raise PolicyError(ErrorKind.BAD_IMAGE, f'format {img.format!r}; only "jpeg" is accepted')
            if not img.data:
                raise PolicyError(ErrorKind.BAD_IMAGE, "no image bytes and not marked missing")
            if len(img.data) > limits.max_image_bytes:
                raise PolicyError(
                    ErrorKind.TOO_LARGE,
                    f"{len(img.data)} bytes exceed the {limits.max_image_bytes}-byte image limit",
                )
            images[camera][hist] = _jpeg_to_rgb(img.data, limits)
        except PolicyError as e:
            raise PolicyError(e.kind, f"{at}: {e.message}", request_id=req.request_id) from None
        stamps[camera][hist] = img.stamp_ns
    return images, stamps


#: A policy: an observation in, a ``[steps, dims]`` native chunk (or ``[steps, 128]`` unified
#: with ``action_space="unified"``) out.
Policy = Callable[[Observation], np.ndarray]


@dataclass
class ServerStats:
    served: int = 0
    errors: dict[str, int] = field(default_factory=dict)
    latency_ms: deque = field(default_factory=lambda: deque(maxlen=256))


class PolicyServer:
    """Serves ``policy`` on ``rdt/policy/<service_id>/infer``; see the module doc.

    Use as a context manager, or ``start()`` / ``close()``; ``serve_forever()`` blocks.
    """

    def __init__(
        self,
        policy: Policy,
        *,
        service_id: str,
        session: zenoh.Session,
        model_id: str = "python",
        action_space: str = "native",
        trained: bool = True,
        device: str = "cpu",
        dtype: str = "f32",
        anycast: bool = True,
        queue_capacity: int = 16,
        status_period_s: float = 1.0,
        embodiments: Iterable[Embodiment] = (),
        limits: Limits = Limits(),
    ):
        keys.check_id("service", service_id)
        if action_space not in ("native", "unified"):
            raise ValueError(f"action_space must be 'native' or 'unified', not {action_space!r}")
        self.policy = policy
        self.service_id = service_id
        self.model_id = model_id
        self.action_space = action_space
        self.trained = trained
        self.device = device
        self.dtype = dtype
        self.anycast = anycast
        self.status_period_s = status_period_s
        self.limits = limits
        self.session = session
        self.embodiments = {n: Embodiment.builtin(n) for n in Embodiment.builtin_names()}
        self.embodiments.update({e.name: e for e in embodiments})
        self.infer_key = keys.policy_infer(service_id)
        self._infer_ke = zenoh.KeyExpr(self.infer_key)
        self._queue: queue.Queue = queue.Queue(maxsize=queue_capacity)
        self._stats = ServerStats()
        self._lock = threading.Lock()
        self._seq = {"reply": 0, "status": 0}
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._queryable = None
        self._token = None
        self._started_ns = 0

    # ---- lifecycle -----------------------------------------------------------------------

    def start(self) -> "PolicyServer":
        self._started_ns = time.time_ns()
        self._threads = [
            threading.Thread(target=self._worker, name="policy-worker", daemon=True),
            threading.Thread(target=self._status_loop, name="policy-status", daemon=True),
        ]
        for t in self._threads:
            t.start()
        key = keys.ANY_POLICY_INFER if self.anycast else self.infer_key
        self._queryable = self.session.declare_queryable(key, self._accept, complete=True)
        self._token = self.session.liveliness().declare_token(keys.policy_alive(self.service_id))
        return self

    def close(self) -> None:
        """Undeclares the token and queryable first (a replica takes over), answers the
        requests already queued, then stops."""
        if self._token is not None:
            self._token.undeclare()
            self._token = None
        if self._queryable is not None:
            self._queryable.undeclare()
            self._queryable = None
        self._stop.set()
        for t in self._threads:
            t.join()

    def serve_forever(self) -> None:
        try:
            while not self._stop.wait(0.5):
                pass
        except KeyboardInterrupt:
            pass

    def __enter__(self) -> "PolicyServer":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    # ---- requests ------------------------------------------------------------------------

    def _header(self, topic: str) -> pb.Header:
        with self._lock:
            self._seq[topic] += 1
            seq = self._seq[topic]
        return codec.header("", seq, time.time_ns())

    def _accept(self, query: zenoh.Query) -> None:
        arrived = time.perf_counter_ns()
        try:
            self._queue.put_nowait((query, arrived))
        except queue.Full:
            self._reply_error(
                query,
                0,
                PolicyError(
                    ErrorKind.OVERLOADED,
                    f"{self._queue.qsize()} requests are already waiting; retry later or add a replica",
                ),
            )

    def _reply_error(self, query: zenoh.Query, request_id: int, err: PolicyError) -> None:
        with self._lock:
            name = err.kind_name
            self._stats.errors[name] = self._stats.errors.get(name, 0) + 1
        reply = pb.ErrorReply(
            header=self._header("reply"),
            request_id=request_id,
            service_id=self.service_id,
            kind=err.kind,
            message=err.message,
        )
        query.reply_err(reply.SerializeToString(), encoding=codec.encoding(pb.ErrorReply))

    def _worker(self) -> None:
        while True:
            try:
                query, arrived = self._queue.get(timeout=0.1)
            except queue.Empty:
                if self._stop.is_set():
                    return
                continue
            self._handle(query, arrived)

    def _handle(self, query: zenoh.Query, arrived: int) -> None:
        started = time.perf_counter_ns()
        payload = query.payload.to_bytes() if query.payload is not None else b""
        enc = str(query.encoding) if query.encoding is not None else ""
        request_id = 0
        try:
            t0 = time.perf_counter_ns()
            obs = prepare(payload, enc, self.embodiments, self.limits)
            request_id = obs.request_id
            prepared = time.perf_counter_ns()
            out = self.policy(obs)
            sampled = time.perf_counter_ns()
            native = self._to_native(obs, out)
        except PolicyError as e:
            return self._reply_error(query, e.request_id or request_id, e)
        except Exception as e:  # noqa: BLE001 - a failing policy answers internal, never crashes
            return self._reply_error(
                query, request_id, PolicyError(ErrorKind.INTERNAL, f"policy raised {type(e).__name__}: {e}")
            )
        steps, dims = native.shape
        chunk = pb.ActionChunk(
            header=self._header("reply"),
            request_id=obs.request_id,
            model_id=self.model_id,
            service_id=self.service_id,
            trained=self.trained,
            steps=steps,
            dims=dims,
            values=native.reshape(-1).tolist(),
            state_stamp_ns=obs.state_stamp_ns,
            control_hz=obs.control_hz,
            instruction_id=obs.instruction_id,
            episode_id=obs.episode_id,
            batch_size=1,
        )
        t = chunk.timings
        t.preprocess_ns = prepared - t0
        t.sample_ns = sampled - prepared
        t.queue_ns = started - arrived
        t.total_ns = time.perf_counter_ns() - arrived
        reply_key = self._infer_ke if query.key_expr.intersects(self._infer_ke) else query.key_expr
        query.reply(reply_key, chunk.SerializeToString(), encoding=codec.encoding(pb.ActionChunk))
        with self._lock:
            self._stats.served += 1
            self._stats.latency_ms.append(t.total_ns / 1e6)

    def _to_native(self, obs: Observation, out) -> np.ndarray:
        arr = np.asarray(out, dtype=np.float32)
        emb = obs.embodiment
        try:
            native = emb.unified_to_native_chunk(arr) if self.action_space == "unified" else arr
        except MappingError as e:
            raise PolicyError(ErrorKind.INTERNAL, f"policy output for {emb.name}: {e}") from None
        if native.ndim != 2 or native.shape[0] == 0 or native.shape[1] != emb.dims:
            raise PolicyError(
                ErrorKind.INTERNAL,
                f"policy output has shape {arr.shape}; expected [steps, {emb.dims}] for {emb.name}"
                + (f" (or [steps, 128] with action_space='unified')" if self.action_space == "native" else ""),
            )
        if not np.isfinite(native).all():
            raise PolicyError(ErrorKind.INTERNAL, "policy output holds a non-finite value")
        return native

    # ---- status --------------------------------------------------------------------------

    def status(self) -> pb.PolicyStatus:
        with self._lock:
            lat = sorted(self._stats.latency_ms)
            served = self._stats.served
            errors = dict(self._stats.errors)

        def q(p: float) -> float:
            return lat[min(len(lat) - 1, int(p * len(lat)))] if lat else 0.0

        return pb.PolicyStatus(
            header=self._header("status"),
            service_id=self.service_id,
            model_id=self.model_id,
            device=self.device,
            dtype=self.dtype,
            trained=self.trained,
            queue_depth=self._queue.qsize(),
            max_batch=1,
            latency_p50_ms=q(0.5),
            latency_p95_ms=q(0.95),
            requests_served=served,
            errors=[pb.Counter(name=k, value=v) for k, v in sorted(errors.items())],
            uptime_ns=time.time_ns() - self._started_ns,
        )

    def _status_loop(self) -> None:
        pub = self.session.declare_publisher(
            keys.policy_status(self.service_id), encoding=codec.encoding(pb.PolicyStatus)
        )
        try:
            while True:
                pub.put(self.status().SerializeToString())
                if self._stop.wait(self.status_period_s):
                    return
        finally:
            pub.undeclare()
