"""A Python client of the modiff service: the same calls over REST (``RestClient``: HTTP and the
``/v1/stream`` WebSocket) and gRPC (``GrpcClient``), typed errors, numpy results.

    from modiff.client import connect
    with connect("http://localhost:8000") as client:          # or "localhost:50051" for gRPC
        out = client.generate(controls, history, seed=7)      # out.frames (N, P) float32

Imports neither torch nor the service; nothing happens at import (``docs/SERVICE.md``, "Python client").
"""

from modiff.client.errors import (
    Cancelled, DeadlineExceeded, Internal, InvalidArgument, ModiffError, NotFound, PayloadTooLarge, PermissionDenied,
    ResourceExhausted, Unauthenticated, Unavailable, Unimplemented, UnsupportedMediaType,
)
from modiff.client.grpc import GrpcClient, GrpcStream
from modiff.client.inputs import DEFAULT_SESSION_ID
from modiff.client.rest import RestClient
from modiff.client.stream import Stream
from modiff.client.types import (
    Command, Frame, Generation, History, ModelInfo, ModelRef, Reconstruction, Root, Sampler, Skeleton,
)
from modiff.client.url import connect
from modiff.client.ws import WebSocketStream

__all__ = [
    "connect", "RestClient", "GrpcClient", "Stream", "WebSocketStream", "GrpcStream",
    "Command", "History", "Sampler", "ModelInfo", "ModelRef", "Skeleton", "Generation", "Reconstruction", "Frame",
    "Root", "DEFAULT_SESSION_ID",
    "ModiffError", "InvalidArgument", "UnsupportedMediaType", "PayloadTooLarge", "Unauthenticated", "PermissionDenied",
    "NotFound", "ResourceExhausted", "Unavailable", "DeadlineExceeded", "Cancelled", "Unimplemented", "Internal",
]
