"""The error kinds a policy service answers with (``rdt.ErrorKind``), as Python exceptions."""

from __future__ import annotations

from . import rdt_pb2 as pb
from .codec import error_kind_name


class PolicyError(Exception):
    """A request refused with an ``rdt.ErrorKind``.

    Raised by a :class:`~rdt_schemas.PolicyServer` user function to choose the kind of the
    ErrorReply (``raise PolicyError(ErrorKind.BAD_INSTRUCTION, "...")``), and by
    :class:`~rdt_schemas.PolicyClient` when a service answers with an ErrorReply.
    """

    def __init__(self, kind: int, message: str, *, request_id: int = 0, service_id: str = ""):
        super().__init__(f"{error_kind_name(kind)}: {message}")
        self.kind = kind
        self.message = message
        self.request_id = request_id
        self.service_id = service_id

    @property
    def kind_name(self) -> str:
        """``bad_image`` for ``ERROR_KIND_BAD_IMAGE`` (the counter names the Rust side uses)."""
        return error_kind_name(self.kind)


class ErrorKind:
    """Short aliases of ``rdt.ErrorKind`` values."""

    DECODE = pb.ERROR_KIND_DECODE
    PROTOCOL_VERSION = pb.ERROR_KIND_PROTOCOL_VERSION
    UNKNOWN_EMBODIMENT = pb.ERROR_KIND_UNKNOWN_EMBODIMENT
    BAD_STATE = pb.ERROR_KIND_BAD_STATE
    BAD_IMAGE = pb.ERROR_KIND_BAD_IMAGE
    MISSING_CAMERA = pb.ERROR_KIND_MISSING_CAMERA
    TOO_LARGE = pb.ERROR_KIND_TOO_LARGE
    OVERLOADED = pb.ERROR_KIND_OVERLOADED
    INTERNAL = pb.ERROR_KIND_INTERNAL
    BAD_INSTRUCTION = pb.ERROR_KIND_BAD_INSTRUCTION
    BAD_PREFIX = pb.ERROR_KIND_BAD_PREFIX
    DEADLINE = pb.ERROR_KIND_DEADLINE


class NoReply(Exception):
    """No policy service answered the query (none reachable, or the query timed out)."""
