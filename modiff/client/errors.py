"""Typed errors: what the server answered, the same class over HTTP, the WebSocket and gRPC.

Every error is a ``ModiffError`` carrying the server's ``message`` (it names the field, e.g.
``history.poses[3]: expected 63 numbers, got 60``), all its ``errors``, the HTTP ``status`` or
gRPC ``grpc_code`` it came with, and ``retry_after_s`` when the server said when to retry. The
class says what happened: 422 and ``INVALID_ARGUMENT`` are both ``InvalidArgument``, 429 and
``RESOURCE_EXHAUSTED`` both ``ResourceExhausted``, and so on. A server that cannot be reached is
``Unavailable`` on both transports, a call past its timeout ``DeadlineExceeded``.
"""

from __future__ import annotations

import re


class ModiffError(Exception):
    """Base class. ``str(error)`` is the server's message.

    Attributes:
        message: the server's message (or the client's, for what it refused to send).
        status: the HTTP status seen (WebSocket: the error message's ``status``), else None.
        grpc_code: the gRPC status code's name seen (``"INVALID_ARGUMENT"``), else None.
        code: the error body's stable code (``"invalid_argument"``), or the gRPC code in lower case.
        errors: every problem the server listed (422: one line per field), at least ``[message]``.
        retry_after_s: seconds to wait before retrying (Retry-After, ``retry-after``), else None.
    """

    http_status: int | None = None  # the status this kind of error has over HTTP
    grpc_status: str | None = None  # ... and its gRPC code

    def __init__(self, message: str, *, status: int | None = None, grpc_code: str | None = None,
                 code: str | None = None, errors: list[str] | None = None,
                 retry_after_s: float | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.status = status
        self.grpc_code = grpc_code
        self.code = code or (grpc_code or self.grpc_status or "unknown").lower()
        self.errors = list(errors) if errors else [message]
        self.retry_after_s = retry_after_s

    def __repr__(self) -> str:
        seen = ", ".join(f"{k}={v!r}" for k, v in (("status", self.status), ("grpc_code", self.grpc_code),
                                                    ("retry_after_s", self.retry_after_s)) if v is not None)
        return f"{type(self).__name__}({self.message!r}{', ' + seen if seen else ''})"


class InvalidArgument(ModiffError, ValueError):
    """A malformed or inconsistent request (HTTP 422 / 400, INVALID_ARGUMENT); also raised by the
    client, with no status, for what it cannot encode (a gRPC control that is not 3 numbers)."""

    http_status, grpc_status = 422, "INVALID_ARGUMENT"


class UnsupportedMediaType(InvalidArgument):
    """A body the server would not read as JSON (HTTP 415)."""

    http_status = 415


class PayloadTooLarge(ModiffError):
    """A body or message over the server's limit (HTTP 413, WebSocket 4413, gRPC's message-size limit)."""

    http_status, grpc_status = 413, "RESOURCE_EXHAUSTED"


class Unauthenticated(ModiffError):
    """The API key is missing or wrong (HTTP 401, UNAUTHENTICATED)."""

    http_status, grpc_status = 401, "UNAUTHENTICATED"


class PermissionDenied(ModiffError):
    """The key is known but may not do this (HTTP 403, PERMISSION_DENIED)."""

    http_status, grpc_status = 403, "PERMISSION_DENIED"


class NotFound(ModiffError):
    """No such resource, e.g. a model the server does not serve (HTTP 404, NOT_FOUND)."""

    http_status, grpc_status = 404, "NOT_FOUND"


class ResourceExhausted(ModiffError):
    """The server is at capacity (HTTP 429, RESOURCE_EXHAUSTED); retry after ``retry_after_s``."""

    http_status, grpc_status = 429, "RESOURCE_EXHAUSTED"


class Unavailable(ModiffError):
    """The server is loading, draining or cannot be reached (HTTP 503, UNAVAILABLE)."""

    http_status, grpc_status = 503, "UNAVAILABLE"


class DeadlineExceeded(ModiffError):
    """The call ran past its deadline, the server's or this client's ``timeout_s`` (HTTP 504, DEADLINE_EXCEEDED)."""

    http_status, grpc_status = 504, "DEADLINE_EXCEEDED"


class Cancelled(ModiffError):
    """The call was cancelled (gRPC CANCELLED; the server's 499)."""

    http_status, grpc_status = 499, "CANCELLED"


class Unimplemented(ModiffError):
    """The server (or this client's stubs) does not know the call or field (HTTP 501, UNIMPLEMENTED)."""

    http_status, grpc_status = 501, "UNIMPLEMENTED"


class Internal(ModiffError):
    """A failure inside the server (HTTP 500, INTERNAL / UNKNOWN)."""

    http_status, grpc_status = 500, "INTERNAL"


_BY_STATUS = {400: InvalidArgument, 401: Unauthenticated, 403: PermissionDenied, 404: NotFound,
              413: PayloadTooLarge, 415: UnsupportedMediaType, 422: InvalidArgument, 429: ResourceExhausted,
              499: Cancelled, 500: Internal, 501: Unimplemented, 503: Unavailable, 504: DeadlineExceeded}
_BY_GRPC = {"INVALID_ARGUMENT": InvalidArgument, "FAILED_PRECONDITION": InvalidArgument, "OUT_OF_RANGE": InvalidArgument,
            "UNAUTHENTICATED": Unauthenticated, "PERMISSION_DENIED": PermissionDenied, "NOT_FOUND": NotFound,
            "RESOURCE_EXHAUSTED": ResourceExhausted, "UNAVAILABLE": Unavailable,
            "DEADLINE_EXCEEDED": DeadlineExceeded, "CANCELLED": Cancelled, "UNIMPLEMENTED": Unimplemented,
            "INTERNAL": Internal, "UNKNOWN": Internal, "DATA_LOSS": Internal}
_TOO_LARGE = re.compile(r"message larger than max", re.I)  # grpc's own words for a message over its size limit


def retry_after(value) -> float | None:
    """Seconds from a Retry-After value (``"1"``, ``2``); None when absent or not a number."""
    try:
        return None if value is None else float(value)
    except (TypeError, ValueError):
        return None


def from_http(status: int, body, headers=None) -> ModiffError:
    """The error of an HTTP answer: ``body`` the parsed JSON (``{"code", "message", "errors"}``) or text."""
    if isinstance(body, dict) and isinstance(body.get("message"), str):
        message, code, errors = body["message"], body.get("code"), body.get("errors")
    else:
        message, code, errors = (str(body).strip() or f"HTTP {status}")[:2000], None, None
    cls = _BY_STATUS.get(status, Internal if status >= 500 else ModiffError)
    after = retry_after(headers.get("Retry-After")) if headers is not None else None
    return cls(message, status=status, code=code, errors=errors if isinstance(errors, list) else None,
               retry_after_s=after)


def from_ws(message: dict) -> ModiffError:
    """The error of a WebSocket ``{"type": "error", "code", "status", "message", "errors", "retry_after_s"?}``."""
    status = message.get("status")
    status = status if isinstance(status, int) else None
    cls = _BY_STATUS.get(status, ModiffError) if status is not None else ModiffError
    return cls(str(message.get("message", "stream error")), status=status, code=message.get("code"),
               errors=message.get("errors"), retry_after_s=retry_after(message.get("retry_after_s")))


def from_ws_close(close_code: int | None, reason: str = "") -> ModiffError:
    """The error of a WebSocket closed without an error message: 4000 + HTTP status, else Unavailable."""
    if close_code is not None and 4000 <= close_code < 5000:
        status = close_code - 4000
        return _BY_STATUS.get(status, ModiffError)(reason or f"closed with {close_code}", status=status)
    return Unavailable(f"the stream's connection closed ({close_code}{': ' + reason if reason else ''}) "
                       "before its end")


def from_grpc(code_name: str, details: str | None, trailing=None) -> ModiffError:
    """The error of a gRPC status: its code's name (``"INVALID_ARGUMENT"``), details, trailing metadata."""
    message = details or code_name
    cls = _BY_GRPC.get(code_name, ModiffError)
    if cls is ResourceExhausted and _TOO_LARGE.search(message):
        cls = PayloadTooLarge
    after = retry_after(dict(trailing or ()).get("retry-after"))
    return cls(message, grpc_code=code_name, retry_after_s=after)
