"""Service errors, shared by both transports.

The engine and the schemas raise these; ``service.app`` maps them to HTTP responses and
``service.grpc_interceptors`` to gRPC status codes, so one failure reads the same on both.
Messages are meant for clients: they name the field and never carry paths or stack traces.
"""

from __future__ import annotations


def error_body(code: str, message: str, errors: list[str] | None = None) -> dict:
    """The JSON body of every HTTP error: a stable ``code``, a ``message``, all ``errors``."""
    return {"code": code, "message": message, "errors": errors or [message]}


class ServiceError(Exception):
    """Base class: ``message`` is safe to show to a client; ``code`` is the error body's code."""

    http_status = 500
    grpc_code = "INTERNAL"

    @property
    def code(self) -> str:
        return self.grpc_code.lower()

    def __init__(self, message: str) -> None:
        super().__init__(message)
        self.message = message


class InvalidRequest(ServiceError):
    """Malformed or inconsistent input (HTTP 422, INVALID_ARGUMENT)."""

    http_status = 422
    grpc_code = "INVALID_ARGUMENT"

    def __init__(self, message: str, errors: list[str] | None = None) -> None:
        super().__init__(message)
        self.errors = errors or [message]


class UnsupportedMediaType(InvalidRequest):
    """A body sent with a content type other than JSON (HTTP 415; INVALID_ARGUMENT on gRPC)."""

    http_status = 415

    @property
    def code(self) -> str:
        return "unsupported_media_type"


class CapacityExceeded(ServiceError):
    """Too many jobs running or waiting (HTTP 429, RESOURCE_EXHAUSTED)."""

    http_status = 429
    grpc_code = "RESOURCE_EXHAUSTED"

    def __init__(self, message: str, retry_after_s: int = 1) -> None:
        super().__init__(message)
        self.retry_after_s = retry_after_s


class NotReady(ServiceError):
    """The model is not loaded yet or the service is draining (HTTP 503, UNAVAILABLE)."""

    http_status = 503
    grpc_code = "UNAVAILABLE"

    def __init__(self, message: str, retry_after_s: int = 1) -> None:
        super().__init__(message)
        self.retry_after_s = retry_after_s


class NotFound(ServiceError):
    """No such resource: a page file, a model this server does not serve (HTTP 404, NOT_FOUND)."""

    http_status = 404
    grpc_code = "NOT_FOUND"


class DeadlineExceeded(ServiceError):
    """The request ran past its deadline (HTTP 504, DEADLINE_EXCEEDED); its slot is freed."""

    http_status = 504
    grpc_code = "DEADLINE_EXCEEDED"


class Cancelled(ServiceError):
    """The client went away; nobody reads the answer (gRPC CANCELLED)."""

    http_status = 499
    grpc_code = "CANCELLED"


class Unauthenticated(ServiceError):
    """Missing or wrong API key (HTTP 401, UNAUTHENTICATED)."""

    http_status = 401
    grpc_code = "UNAUTHENTICATED"


class InternalError(ServiceError):
    """A failure inside the model run; the client sees only this generic message."""

    http_status = 500
    grpc_code = "INTERNAL"
