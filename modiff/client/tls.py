"""Trusted roots for TLS: PEM bytes, text or a file's path, for both transports."""

from __future__ import annotations

import os
import ssl


def pem(value) -> bytes | None:
    """PEM certificates as bytes from bytes, PEM text or the path of a PEM file; None stays None."""
    if value is None or isinstance(value, bytes):
        return value
    text = os.fspath(value)
    if "-----BEGIN" in text:
        return text.encode()
    with open(text, "rb") as f:
        return f.read()


def ssl_context(root_certificates=None) -> ssl.SSLContext | None:
    """A client context trusting ``root_certificates`` (None: the system's roots, Python's default)."""
    data = pem(root_certificates)
    return None if data is None else ssl.create_default_context(cadata=data.decode())
