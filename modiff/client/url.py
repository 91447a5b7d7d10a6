"""``connect(url)``: the client for an address, chosen by its scheme."""

from __future__ import annotations

from modiff.client.grpc import GrpcClient
from modiff.client.rest import RestClient


def connect(url: str, **kwargs) -> RestClient | GrpcClient:
    """A ``RestClient`` for ``http://`` and ``https://``, a ``GrpcClient`` for ``grpc://host:port``,
    ``grpcs://host:port`` (TLS) or a bare ``host:port``; ``kwargs`` go to the client
    (``api_key``, ``timeout_s``, ``root_certificates``, ...)."""
    scheme, sep, rest = url.partition("://")
    if not sep:
        return GrpcClient(url, **kwargs)
    scheme = scheme.lower()
    if scheme in ("http", "https"):
        return RestClient(url, **kwargs)
    if scheme in ("grpc", "grpcs"):
        if scheme == "grpcs":
            kwargs.setdefault("tls", True)
        return GrpcClient(rest.rstrip("/"), **kwargs)
    raise ValueError(f"url: expected http://, https://, grpc://, grpcs:// or host:port, got {url!r}")
